"""Finding pretrained weights: a local directory, the Hugging Face cache, or the hub.

Never falls back to random weights: when the weights cannot be had the error says how to get them.
``HF_HUB_OFFLINE=1`` (read at call time) restricts the lookup to the local cache.
"""

from __future__ import annotations

import os
from pathlib import Path


class PretrainedWeightsError(RuntimeError):
    """Pretrained weights were asked for and cannot be had."""


def hub_offline() -> bool:
    value = os.environ.get("HF_HUB_OFFLINE") or os.environ.get("TRANSFORMERS_OFFLINE") or ""
    return value.strip().lower() in {"1", "true", "yes", "on"}


def resolve_pretrained(source: str, *, component: str, allow_patterns: list[str] | None = None) -> Path:
    """Local directory holding the files of ``source`` (a hub repo id or a local directory).

    Raises :class:`PretrainedWeightsError` that names ``component``, the source, the reason and the fix.
    """
    path = Path(source).expanduser()
    if path.is_dir():
        return path
    if source.startswith((".", "/", "~")) or source.count("/") > 1:
        raise PretrainedWeightsError(
            f"{component}: local weights directory {source!r} does not exist. Point the config's hub_id at "
            "a directory holding the model files, or pass weights='random' for random weights."
        )
    from huggingface_hub import snapshot_download

    offline = hub_offline()
    try:
        local = snapshot_download(source, allow_patterns=allow_patterns, local_files_only=offline)
    except Exception as err:  # the hub client raises many types (HTTP, connection, cache miss)
        where = "it is not in the local Hugging Face cache and HF_HUB_OFFLINE is set" if offline else str(err)
        raise PretrainedWeightsError(
            f"{component}: cannot get pretrained weights {source!r}: {where}.\n"
            f"  To get them: on a machine with network access run `hf download {source}` (fills the HF cache; "
            "copy ~/.cache/huggingface/hub to this machine if needed), or download the repo into a local "
            "directory and set the encoder config's hub_id to that directory.\n"
            "  Or pass weights='random' (CLI: --weights random) to build the same architecture with random "
            "weights (tests, offline demos; not for real robots)."
        ) from err
    return Path(local)
