"""``tvfdit`` command line: a thin layer over the library.

Each room registers its own commands: a module listed in ``_COMMAND_MODULES`` exposes
``register(subparsers)`` and a module in ``_BENCH_MODULES`` exposes ``register_bench(subparsers)``;
each parser sets ``func(args) -> int``. Registration modules keep heavy imports (torch, mujoco)
inside the command functions, so ``tvfdit --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

_COMMAND_MODULES: tuple[str, ...] = (
    "tvfdit.commands.info",
    "tvfdit.data.commands",
    "tvfdit.runtime.commands",
    "tvfdit.train.commands",
    "tvfdit.eval.commands",
    "tvfdit.commands.demo",
    "tvfdit.sim.commands",
)
_BENCH_MODULES: tuple[str, ...] = (
    "tvfdit.runtime.bench",
    "tvfdit.commands.bench_inference",
    "tvfdit.train.bench",
    "tvfdit.sim.bench",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tvfdit", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    if _BENCH_MODULES:
        bench = sub.add_parser(
            "bench", help="benchmarks: " + ", ".join(m.rsplit(".", 1)[-1] for m in _BENCH_MODULES)
        )
        bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
        for name in _BENCH_MODULES:
            importlib.import_module(name).register_bench(bench_sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from tvfdit import __version__

        print(__version__)
        return 0
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from tvfdit.config import ConfigError

    try:
        return int(args.func(args) or 0)
    except ConfigError as err:  # a bad preset or option: the message names it and the fix
        print(f"tvfdit {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
