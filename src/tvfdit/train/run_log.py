"""A training run's log: every record kept in memory, appended to ``metrics.jsonl`` and written to
TensorBoard (``tensorboard/``) by the main process."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tvfdit.fsio import atomic_write

METRICS_FILE = "metrics.jsonl"


class RunLog:
    """``record(kind, {"step": ..., name: value})``; ``history`` holds every record of this process."""

    def __init__(self, run_dir: Path, main: bool) -> None:
        self.run_dir, self.main = run_dir, main
        self.history: list[dict[str, Any]] = []
        self.writer: Any = None

    @property
    def path(self) -> Path:
        return self.run_dir / METRICS_FILE

    def open(self, step: int) -> None:
        """Start the TensorBoard writer and drop the logged lines past ``step`` (a resume recomputes them)."""
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(self.run_dir / "tensorboard")) if self.main else None
        self._trim(step)

    def record(self, kind: str, rec: dict[str, Any]) -> None:
        rec = {"kind": kind, **rec}
        self.history.append(rec)
        if not self.main:
            return
        for k, v in rec.items():
            if k not in ("kind", "step"):
                self.writer.add_scalar(f"{kind}/{k}", v, rec["step"])
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def _trim(self, step: int) -> None:
        if not self.main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            lines = [ln for ln in self.path.read_text().splitlines() if ln.strip()]
            keep = [ln for ln in lines if json.loads(ln)["step"] <= step]
            if step == 0:
                keep = [ln for ln in keep if json.loads(ln)["step"] == -1]
            atomic_write(self.path, "".join(ln + "\n" for ln in keep))
