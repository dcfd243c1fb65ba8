"""A training run's options from a TOML file (``tvfdit train --config run.toml``) and from the run itself.

The file's keys are the command's long options with underscores (``batch_size = 8``, ``dataset =
["data/a"]``, ``set = ["chunk_size=50"]``); an unknown key is refused with a did-you-mean. Options given
on the command line override the file. A run saves its options as ``options.toml`` in its folder when it
starts; ``--resume`` reads them back, so only ``--out`` (and ``--steps``, the one option that may change)
need be typed again, and an option given with another value than the run's is refused, naming it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import tomllib

from tvfdit.config import ConfigError, did_you_mean

OPTIONS_FILE = "options.toml"
_NOT_OPTIONS = {"help", "config", "resume", "overwrite", "debug"}  # how to run, not what the run is
_NOT_SAVED = ("out",)  # the run's folder: where its options are
MAY_CHANGE = ("steps", "no_progress")  # on --resume


class _Default:
    """A parser default, told apart from the same value given on the command line."""

    def __init__(self, value: Any) -> None:
        self.value = value

    def __repr__(self) -> str:
        return repr(self.value)

    def __str__(self) -> str:
        return str(self.value)


def track_defaults(parser: argparse.ArgumentParser, required: tuple[str, ...]) -> None:
    """Mark ``parser``'s defaults so :func:`resolve` knows what was given; the ``required`` options
    may come from the file instead (checked by :func:`resolve`)."""
    for action in parser._actions:
        if action.dest in required:
            action.required = False
        if isinstance(action, argparse._AppendAction) or action.default is argparse.SUPPRESS:
            continue  # an append option not given stays empty
        action.default = _Default(action.default)


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """``file key -> action``: every long option, dashes as underscores."""
    out = {}
    for action in parser._actions:
        for opt in action.option_strings:
            key = opt.removeprefix("--").replace("-", "_")
            if opt.startswith("--") and action.dest not in _NOT_OPTIONS and action.dest != "help":
                out[key] = action
    return out


def _given(value: Any, action: argparse.Action) -> bool:
    if isinstance(action, argparse._AppendAction):
        return bool(value)
    return not isinstance(value, _Default)


def _coerce(action: argparse.Action, key: str, value: Any, source: str) -> Any:
    """A file's value as the command line would have given it; :class:`ConfigError` naming the key."""
    if isinstance(action, argparse._AppendAction):
        items = value if isinstance(value, list) else [value]
        return [action.type(v) if action.type else str(v) for v in items]
    if action.nargs == 0:  # a flag
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {key} = {value!r} is a flag; write {key} = true or false")
        return action.const if value else action.default.value
    try:
        value = action.type(value) if action.type is not None else str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{source}: {key} = {value!r} is not a {action.type.__name__}") from None
    if action.choices is not None and value not in action.choices:
        raise ConfigError(
            f"{source}: {key} = {value!r} is not one of {list(action.choices)}."
            f"{did_you_mean(str(value), [str(c) for c in action.choices])}"
        )
    return value


def read_options(path: str | Path, parser: argparse.ArgumentParser) -> dict[str, Any]:
    """``{dest: value}`` of a TOML options file."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file; write the run's options there as TOML") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"--config {path} is not valid TOML ({err})") from None
    options = _options(parser)
    out = {}
    for key, value in raw.items():
        if key not in options:
            raise ConfigError(f"{path}: unknown option {key!r}.{did_you_mean(key, list(options))}")
        out[options[key].dest] = _coerce(options[key], key, value, str(path))
    return out


def resolve(args: argparse.Namespace, parser: argparse.ArgumentParser, required: tuple[str, ...]) -> None:
    """Fill ``args`` from ``--config``, then (``--resume``) the run's saved options, then the defaults;
    the command line wins. :class:`ConfigError` for a required option given nowhere, or a resume that
    changes an option other than :data:`MAY_CHANGE`."""
    for name in ("config", "resume", "overwrite"):
        value = getattr(args, name, None)
        setattr(args, name, value.value if isinstance(value, _Default) else value)
    options = _options(parser)
    actions = {a.dest: a for a in options.values()}
    given = {d: getattr(args, d) for d, a in actions.items() if _given(getattr(args, d, None), a)}
    chosen = {**(read_options(args.config, parser) if args.config else {}), **given}
    out = chosen.get("out")
    saved_file = Path(out) / OPTIONS_FILE if out else None
    if args.resume and saved_file is not None and saved_file.is_file():
        saved = read_options(saved_file, parser)
        changed = [
            f"--{k.replace('_', '-')}: run {json.dumps(saved.get(k))}, now {json.dumps(v)}"
            for k, v in chosen.items() if k not in (*MAY_CHANGE, *_NOT_SAVED) and saved.get(k) != v
        ]  # fmt: skip
        if changed:
            raise ConfigError(
                f"--resume: {'; '.join(changed)} (the run's options are in {saved_file}); only --steps may "
                "change: resume without the others, or start a new run with another --out"
            )
        chosen = {**saved, **chosen}
    for dest in actions:
        value = chosen[dest] if dest in chosen else getattr(args, dest, None)
        setattr(args, dest, value.value if isinstance(value, _Default) else value)
    for name in required:
        if getattr(args, name) in (None, []):
            raise ConfigError(f"--{name} is needed: give it, or write {name} = ... in the --config file")


def save_options(run_dir: str | Path, args: argparse.Namespace, parser: argparse.ArgumentParser) -> Path:
    """Write the run's options (those set: not None, not empty, flags that are on) to
    ``run_dir/options.toml``, in the form ``--config`` reads."""
    lines = ["# this run's options (tvfdit train); tvfdit train --out DIR --resume reads them"]
    for key, action in _options(parser).items():
        value = getattr(args, action.dest, None)
        if action.dest in _NOT_SAVED:
            continue
        if action.nargs == 0:
            if value is None or value != action.const:
                continue
            value = True
        if value is None or value == []:
            continue
        lines.append(f"{key} = {json.dumps(value)}")
    path = Path(run_dir) / OPTIONS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path
