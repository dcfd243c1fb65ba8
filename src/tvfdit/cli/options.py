"""Options more than one command takes: ``--set`` (policy overrides), ``--token`` / ``--token-file``."""

from __future__ import annotations

import argparse
from pathlib import Path

DTYPES = ("auto", "fp32", "bf16", "fp16")  # inference dtypes (tvfdit.hardware.resolve_dtype)


def add_policy_overrides(p: argparse.ArgumentParser) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.policy_overrides``, for
    :meth:`~tvfdit.config.PolicyConfig.with_overrides`."""
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="policy_overrides",
                   help="change a field of the preset's policy config, nested keys dotted (repeatable): "
                        "--set chunk_size=100 --set readout.tokens=4")  # fmt: skip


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
