"""The house reads downward: no module imports from a floor above its own (imports inside functions
included), and the runtime below the policy stays free of torch.

A floor may import its own floor and every floor below. Rooms on one floor do not depend on each other
today (train and sim, say), but nothing here forbids it. A new module must be given a floor here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

# bottom first: (floor, module prefixes); a module is on the floor of its longest matching prefix
FLOORS: list[tuple[str, tuple[str, ...]]] = [
    (
        "foundation",
        (
            "tvfdit",
            "tvfdit._lazy",
            "tvfdit.config",
            "tvfdit.errors",
            "tvfdit.fsio",
            "tvfdit.hardware",
            "tvfdit.utils",
        ),
    ),
    # the robot and wire contract, numpy only: the torch-free client and the simulator build on it
    ("runtime", ("tvfdit.runtime", "tvfdit.client")),
    ("math", ("tvfdit.layers", "tvfdit.flow", "tvfdit.normalize")),
    ("encoders", ("tvfdit.encoders",)),
    ("models", ("tvfdit.models",)),
    ("data", ("tvfdit.data",)),
    # a checkpoint behind the runtime's infer contract (runtime.policy_io) beside training and the sim;
    # the robots (driver, cameras, recorder into a dataset, the sim as a teleop source)
    (
        "train, sim, robots, deployment",
        ("tvfdit.train", "tvfdit.sim", "tvfdit.robots", "tvfdit.runtime.policy_io"),
    ),
    # encoders pretrained on the simulator's renders (sim + encoders below; demo and CLI above)
    ("pretrain", ("tvfdit.pretrain",)),
    ("eval", ("tvfdit.eval",)),
    # the resumable stages (sim weights, record, cache, train, evaluate) that the demo runs once and
    # the experiment harness over a grid
    ("pipeline", ("tvfdit.pipeline",)),
    ("demo", ("tvfdit.demo",)),
    ("experiment", ("tvfdit.experiment",)),
    ("cli", ("tvfdit.cli", "tvfdit.__main__")),
]
# the modules of the runtime floor that may import torch: none
TORCH = ("torch", "transformers", "timm", "accelerate", "safetensors.torch")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def is_module(name: str) -> bool:
    base = SRC.joinpath(*name.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def imports(path: Path) -> set[str]:
    """Every module ``path`` imports, at the top or inside a function (``from a import b``: ``a.b``
    where that is a module, else ``a``)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            for a in node.names:
                full = f"{base}.{a.name}"
                out.add(full if is_module(full) else base)
    return out


def floor(name: str) -> int:
    best, level = -1, None
    for i, (_, prefixes) in enumerate(FLOORS):
        for p in prefixes:
            matches = name == p or (p != "tvfdit" and name.startswith(p + "."))
            if matches and len(p) > best:
                best, level = len(p), i
    if level is None:
        raise AssertionError(f"{name} is on no floor: add it to FLOORS in {Path(__file__).name}")
    return level


MODULES = sorted(SRC.joinpath("tvfdit").rglob("*.py"))


def test_every_module_is_on_a_floor():
    for path in MODULES:
        floor(module_name(path))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: module_name(p))
def test_no_import_runs_up_a_floor(path):
    name = module_name(path)
    own = floor(name)
    up = sorted(
        f"{dep} ({FLOORS[floor(dep)][0]})"
        for dep in imports(path)
        if (dep == "tvfdit" or dep.startswith("tvfdit.")) and floor(dep) > own
    )
    assert not up, f"{name} ({FLOORS[own][0]}) imports from a higher floor: {up}"


def test_the_runtime_floor_imports_no_torch():
    runtime = [name for name, _ in FLOORS].index("runtime")
    for path in MODULES:
        if floor(module_name(path)) == runtime:
            heavy = sorted(d for d in imports(path) if d.split(".")[0] in TORCH or d in TORCH)
            assert not heavy, f"{module_name(path)} imports {heavy}"


def test_the_checker_sees_a_leak_inside_a_function(tmp_path):
    """A lower floor's function importing the CLI is caught (the check cannot pass vacuously)."""
    pkg = tmp_path / "tvfdit" / "data"
    pkg.mkdir(parents=True)
    (tmp_path / "tvfdit" / "cli").mkdir()
    (tmp_path / "tvfdit" / "cli" / "__init__.py").write_text("")
    leak = pkg / "leak.py"
    leak.write_text("def f():\n    from tvfdit.cli import main\n    from . import windows\n")
    globals()["SRC"], saved = tmp_path, SRC
    try:
        assert imports(leak) == {"tvfdit.cli", "tvfdit.data"}
        assert floor("tvfdit.cli") > floor(module_name(leak))
    finally:
        globals()["SRC"] = saved
