"""Where sim-pretrained weights live and how they are written: the real checkpoints' formats.

A weights folder holds one subfolder per tower, in the format its loader reads for real weights:
``dinov3/`` as timm writes a model for the Hugging Face hub (``config.json`` + ``model.safetensors``,
:func:`timm.models.save_for_hf`), which :class:`~tvfdit.encoders.dinov3.DinoV3Encoder` loads through
``timm.create_model(..., pretrained=True, pretrained_cfg_overlay={"file": ...})``; ``siglip2/`` a
transformers ``SiglipModel`` folder and ``smollm2/`` a ``LlamaForCausalLM`` folder
(``save_pretrained``), each with its tokenizer files (and SigLIP2's ``preprocessor_config.json``),
which :mod:`tvfdit.encoders.siglip2` and :mod:`tvfdit.encoders.smollm2` load with ``from_pretrained``.
Beside them, ``manifest.json``: the command, the configs, the commit, the seed ranges, the wall
times, the probe figures; the towers added after the ViT each have their record under ``stages``. ``--weights FOLDER`` (:meth:`tvfdit.config.PolicyConfig.with_weights_dir`) loads it.

Default place: ``~/.cache/tvfdit/pretrained/<hash of the ViT's pretraining config>/``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

from tvfdit.fsio import replace_dir, write_json

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "tvfdit-pretrained-weights"


def config_hash(config: dict[str, Any]) -> str:
    """16 hex digits of the SHA-256 of ``config`` as canonical JSON."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def default_root() -> Path:
    return Path("~/.cache/tvfdit/pretrained").expanduser()


def git_commit(cwd: Path | None = None) -> str:
    """``git rev-parse HEAD`` of the source tree (with ``+dirty`` when it has changes), else ``unknown``."""
    where = cwd or Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10
        )
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                               capture_output=True, text=True, timeout=10)  # fmt: skip
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save_timm_vit(model, folder: Path) -> Path:
    """Write the timm ViT ``model`` to ``folder`` as timm's hub export does (``config.json`` +
    ``model.safetensors``); returns the folder."""
    from timm.models import save_for_hf

    folder.mkdir(parents=True, exist_ok=True)
    save_for_hf(model, str(folder), safe_serialization=True)
    return folder


def write_weights(out: Path, towers: dict[str, Any], manifest: dict[str, Any]) -> Path:
    """Write the weights folder ``out`` whole or not at all: each tower with its writer
    (``towers``: name -> function(folder)), then ``manifest.json``; an old ``out`` is replaced."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    tmp.chmod(0o755)  # mkdtemp's 0700 would outlive the rename
    try:
        for name, write in towers.items():
            write(tmp / name)
        write_json(tmp / MANIFEST, {"format": MANIFEST_FORMAT, **manifest, "towers": sorted(towers)})
        replace_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def write_tower(folder: Path, name: str, write: Any, record: dict[str, Any]) -> Path:
    """Add (or replace) tower ``name`` in the finished weights folder ``folder``: written whole beside
    it by ``write(subfolder)``, moved in, then the manifest updated (``stages[name] = record``,
    ``towers``: the folder's towers). An interruption leaves the folder as it was or with the tower."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    if manifest is None:
        raise FileNotFoundError(f"{folder}: no finished weights folder to add the {name} tower to")
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=folder))
    tmp.chmod(0o755)
    try:
        write(tmp)
        replace_dir(tmp, folder / name)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    manifest.setdefault("stages", {})[name] = record
    manifest["towers"] = sorted({*manifest.get("towers", []), name})
    write_json(folder / MANIFEST, manifest)
    return folder / name


def read_manifest(folder: Path) -> dict[str, Any] | None:
    """The manifest of a finished weights folder, or None where there is none (not written, or partly)."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return data if data.get("format") == MANIFEST_FORMAT else None
