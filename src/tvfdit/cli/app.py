"""``tvfdit`` command line: a thin layer over the library.

Each module listed in ``_COMMAND_MODULES`` is one command: it exposes ``register(subparsers)``, and each
parser it adds sets ``func(args) -> int``. The modules keep heavy imports (torch, mujoco) inside the
command functions, so ``tvfdit --help`` stays fast.

A mistake a user can make (a bad option, a dataset that does not fit, a damaged checkpoint, weights
that cannot be fetched; :data:`USER_ERRORS`) prints as one line naming the fix and exits with code 2;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys

_COMMAND_MODULES: tuple[str, ...] = (
    "tvfdit.cli.info",
    "tvfdit.cli.convert",
    "tvfdit.cli.cache",
    "tvfdit.cli.run",
    "tvfdit.cli.serve",
    "tvfdit.cli.train",
    "tvfdit.cli.eval",
    "tvfdit.cli.explain",
    "tvfdit.cli.demo",
    "tvfdit.cli.experiment",
    "tvfdit.cli.sim",
    "tvfdit.cli.pretrain",
    "tvfdit.cli.record",
    "tvfdit.cli.bench",
)
# (module, class): the project's errors whose message names the problem and its fix
USER_ERRORS: tuple[tuple[str, str], ...] = (
    ("tvfdit.config", "ConfigError"),
    ("tvfdit.data.errors", "DatasetError"),
    ("tvfdit.data.feature_cache", "CacheMismatchError"),
    ("tvfdit.data.feature_cache", "CacheIncompleteError"),
    ("tvfdit.data.feature_cache", "CacheDamagedError"),
    ("tvfdit.train.checkpoint", "CheckpointError"),
    ("tvfdit.models.checkpoint_meta", "CheckpointMetaError"),
    ("tvfdit.encoders.hub", "PretrainedWeightsError"),
    ("tvfdit.normalize", "MissingStatisticError"),
    ("tvfdit.errors", "ObservationError"),
    ("tvfdit.runtime.wire", "WireError"),
    ("tvfdit.client", "ServerError"),
    ("tvfdit.robots.cameras", "CameraError"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tvfdit", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    _add_debug(sub)
    return parser


def _add_debug(sub: argparse._SubParsersAction) -> None:
    """``--debug`` after the command too (``tvfdit train ... --debug``), in every (nested) command."""
    for p in sub.choices.values():
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                _add_debug(action)


def user_error(err: BaseException) -> bool:
    """Whether ``err`` is one of :data:`USER_ERRORS` (only modules already imported are looked in: an
    error of a module nobody imported cannot have been raised)."""
    for module, name in USER_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if isinstance(cls, type) and isinstance(err, cls):
            return True
    return False


def error_message(err: BaseException) -> str:
    """The message on one line (a ``KeyError`` subclass's without the quotes ``KeyError`` adds)."""
    text = str(err.args[0]) if isinstance(err, KeyError) and len(err.args) == 1 else str(err)
    return " ".join(text.split()) or type(err).__name__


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
    try:
        return int(args.func(args) or 0)
    except Exception as err:
        if args.debug or not user_error(err):
            raise
        print(f"tvfdit {args.command}: error: {error_message(err)}", file=sys.stderr)
        return 2
