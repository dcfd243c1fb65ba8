"""``tvfdit bench BENCH``: one module per benchmark; the measuring is in the domain packages
(``models.bench``, ``train.bench``, ``runtime.bench``, ``runtime.bench_server``, ``sim.bench``,
``robots.bench``)."""

from __future__ import annotations

import argparse
import importlib

BENCHES: tuple[str, ...] = ("inference", "train", "runtime", "server", "sim", "robot")


def register(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="benchmarks: " + ", ".join(BENCHES))
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name in BENCHES:
        importlib.import_module(f"tvfdit.cli.bench.{name}").register(bench_sub)
