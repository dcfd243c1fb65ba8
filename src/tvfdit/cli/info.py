"""``tvfdit info``: parameters per component and weight memory of a preset, beside the paper's Table I."""

from __future__ import annotations

import argparse
import json

from tvfdit.cli.options import preset_help


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="parameters per component and weight memory of a preset")
    p.add_argument("--preset", default="paper", help=preset_help("preset"))
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _paper_rows(info: dict) -> list[tuple[str, float, int]]:
    p = {k: v["total"] / 1e6 for k, v in info["parameters"].items()}
    ours = {
        "dinov3": p["dinov3"],
        "siglip2": p.get("siglip2_vision", 0.0) + p.get("siglip2_text", 0.0),
        "adapter": p["adapter"],
        "action_expert": p["action_expert"],
    }
    return [(k, ours[k], v) for k, v in info["paper_table_i_millions"].items()]


def run(args: argparse.Namespace) -> int:
    from tvfdit.models.info import preset_info

    info = preset_info(args.preset)
    if args.json:
        print(json.dumps(info))
        return 0
    print(f"preset {info['preset']}")
    print(f"{'component':<16}{'total':>12}{'trainable':>12}{'frozen':>12}")
    for name, c in info["parameters"].items():
        print(
            f"{name:<16}{c['total'] / 1e6:>11.2f}M{c['trainable'] / 1e6:>11.2f}M{c['frozen'] / 1e6:>11.2f}M"
        )
    mem = info["weight_memory_bytes"]
    print(f"weight memory: fp32 {mem['fp32'] / 2**30:.2f} GiB, bf16 {mem['bf16'] / 2**30:.2f} GiB")
    if "paper_table_i_millions" in info:
        print(f"\n{'paper Table I':<16}{'ours':>12}{'paper':>10}")
        for name, ours, paper in _paper_rows(info):
            print(f"{name:<16}{ours:>11.2f}M{paper:>9}M")
    for part, groups in info["breakdown"].items():
        text = ", ".join(f"{g} {n / 1e6:.2f}M" for g, n in groups.items() if n)
        print(f"{part}: {text}")
    if "paper_table_i_millions" in info:
        print("(docs/model.md explains each difference from the paper's figures)")
    return 0
