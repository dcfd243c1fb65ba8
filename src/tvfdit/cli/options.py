"""Options more than one command takes: ``--set`` (policy overrides), ``--prompt-variant``, ``--token`` /
``--token-file``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

DTYPES = ("auto", "fp32", "bf16", "fp16")  # inference dtypes (tvfdit.hardware.resolve_dtype)
ENSEMBLES = ("temporal", "newest", "rtc")  # tvfdit.runtime.ensemble.EnsembleConfig.mode


def preset_help(prefix: str = "policy preset") -> str:
    """``--preset``'s help: every preset :data:`tvfdit.config.PRESETS` knows."""
    from tvfdit.config import PRESETS

    return f"{prefix}: {' | '.join(PRESETS)} (default: paper)"


def add_device_arg(p: argparse.ArgumentParser, what: str = "the model") -> None:
    """``--device``, default ``auto`` (:func:`tvfdit.hardware.resolve_device`: CUDA when present)."""
    p.add_argument("--device", default="auto",
                   help=f"torch device of {what}: auto (default: CUDA when present, else the CPU), cpu, cuda "
                        "or cuda:N")  # fmt: skip


def add_ensemble_args(p: argparse.ArgumentParser, default: str = "temporal") -> None:
    """``--ensemble`` and ``--m``: how the chunks that cover a tick are combined."""
    p.add_argument("--ensemble", choices=ENSEMBLES, default=default,
                   help="temporal: ACT's exp-weighted average of the covering chunks; newest: the newest "
                        "chunk; rtc: the newest chunk, computed as a guided continuation of the one "
                        f"before (real-time chunking). Default: {default}")  # fmt: skip
    p.add_argument("--m", type=float, default=0.01, help="temporal ensembling exponent, w_i = exp(-m i)")


def add_guidance_arg(p: argparse.ArgumentParser) -> None:
    """``--max-guidance``: the clip of the real-time-chunking guidance weight (the model's side)."""
    p.add_argument("--max-guidance", type=float, default=5.0, metavar="BETA",
                   help="real-time chunking: the clip of the guidance weight (default 5, the paper's)")  # fmt: skip


def add_policy_overrides(p: argparse.ArgumentParser) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.policy_overrides``, for
    :meth:`~tvfdit.config.PolicyConfig.with_overrides`."""
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="policy_overrides",
                   help="change a field of the preset's policy config, nested keys dotted (repeatable): "
                        "--set chunk_size=100 --set readout.tokens=4")  # fmt: skip


def add_prompt_variant(p: argparse.ArgumentParser, what: str) -> None:
    """``--prompt-variant irrelevant|concise|detailed`` (``what``: what the command does with them)."""
    p.add_argument("--prompt-variant", default=None, choices=("irrelevant", "concise", "detailed"),
                   help=f"{what} the prompts of this granularity that 'tvfdit sim record' stored with the "
                        "dataset (each dataset's own meta/prompts.json; per episode where the prompt names an episode's "
                        "choice, as tube_arrangement_hole's target hole)")  # fmt: skip


def variant_prompts(args: argparse.Namespace, dataset: Any) -> dict[str, str]:
    """``episode task -> prompt`` of ``--prompt-variant`` from the dataset's ``meta/prompts.json``."""
    from tvfdit.config import ConfigError
    from tvfdit.sim.prompts import prompt_mapping

    if args.prompt is not None:
        raise ConfigError("--prompt replaces every task and --prompt-variant maps each one: pass one of them")
    try:
        return prompt_mapping(dataset.root, args.prompt_variant)
    except (FileNotFoundError, ValueError) as err:
        raise ConfigError(f"--prompt-variant {args.prompt_variant}: {err}") from err


def add_token_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--token", help="shared secret (visible in the process list; prefer --token-file)")
    g.add_argument("--token-file", type=Path, help="file whose first line is the shared secret")


def token(args: argparse.Namespace) -> str | None:
    if args.token_file is not None:
        return secret(args.token_file)
    return args.token


def secret(path: Path | None) -> str | None:
    return None if path is None else (path.read_text().strip() or None)
