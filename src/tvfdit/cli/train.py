"""``tvfdit train``: train a policy on a LeRobotDataset v3, or one policy on several (``--dataset``
repeated: multi-task, see :mod:`tvfdit.train.datasets`); one process, or ``accelerate launch``."""

from __future__ import annotations

import argparse
import math
from typing import Any

from tvfdit.cli.cameras import add_camera_option
from tvfdit.cli.options import add_policy_overrides, add_prompt_variant, preset_help
from tvfdit.cli.run_options import resolve, save_options, track_defaults

_REQUIRED = ("dataset", "out")  # on the command line or in --config
# CLI flag -> TrainConfig field (all default to None: "take the recipe's value")
_OVERRIDES: dict[str, tuple[str, type]] = {
    "--steps": ("steps", int),
    "--batch-size": ("batch_size", int),
    "--grad-accum": ("grad_accum", int),
    "--lr": ("lr", float),
    "--weight-decay": ("weight_decay", float),
    "--grad-clip": ("grad_clip", float),
    "--ema-decay": ("ema_decay", float),
    "--warmup": ("warmup", int),
    "--schedule": ("schedule", str),
    "--precision": ("precision", str),
    "--seed": ("seed", int),
    "--val-fraction": ("val_fraction", float),
    "--val-every": ("val_every", int),
    "--val-samples": ("val_samples", int),
    "--log-every": ("log_every", int),
    "--checkpoint-every": ("checkpoint_every", int),
    "--keep-checkpoints": ("keep_checkpoints", int),
    "--num-workers": ("num_workers", int),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train a policy (AdamW, grad accumulation, EMA, checkpoints, resume; multi-GPU via accelerate)",
        description="Train a TVF-DiT policy. Multi-GPU / multi-node: accelerate launch -m tvfdit train ...",
    )
    p.add_argument("--dataset", required=True, action="append",
                   help="LeRobotDataset v3 directory or hub repo id; repeat it to train one policy on several "
                        "datasets (multi-task: each keeps its tasks' prompts, cache and validation episodes)")  # fmt: skip
    p.add_argument("--out", required=True, help="run directory (checkpoints, tensorboard, policy/)")
    p.add_argument("--preset", default="paper", help=preset_help())
    p.add_argument("--recipe", default=None, help="training recipe: paper | tiny (default: the preset's)")
    p.add_argument("--weights", default=None, metavar="random|pretrained|FOLDER",
                   help="random | pretrained | a weights folder (tvfdit pretrain writes one); default: random for the small presets, pretrained otherwise")  # fmt: skip
    p.add_argument("--prompt", default=None,
                   help="replace every task (of every dataset: the prompt then cannot tell them apart) by this "
                        "prompt")  # fmt: skip
    add_prompt_variant(p, "train on")
    p.add_argument("--state-dim", type=int, default=None,
                   help="add a state token over observation.state, N = its width (14 for ALOHA); default: "
                        "the preset's, 0 = images and prompt only, as in the paper")  # fmt: skip
    p.add_argument("--cache", default=None, action="append",
                   help="feature cache root (default: next to the dataset, if there); with several --dataset, "
                        "one --cache per --dataset in the same order")  # fmt: skip
    p.add_argument("--no-cache", action="store_true", help="encode images online even if a cache exists")
    p.add_argument("--config", default=None, metavar="RUN_TOML",
                   help="read the run's options from this TOML file (keys: the long options with underscores, "
                        "e.g. batch_size = 8, dataset = [\"data/a\"]); options given here override it")  # fmt: skip
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its newest intact checkpoint, with the options it saved "
                        "(--out/options.toml; only --steps may change)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true",
                   help="delete the run in --out (checkpoints, metrics, tensorboard, policy) and start afresh")  # fmt: skip
    add_camera_option(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--cpu", action="store_true", help="train on the CPU even if a GPU is there")
    add_policy_overrides(p)
    p.add_argument("--compile", action="store_const", const=True, default=None, dest="compile",
                   help="torch.compile the training step (about 1.5x faster steps; the first ones compile)")  # fmt: skip
    for flag, (field, tp) in _OVERRIDES.items():
        p.add_argument(flag, type=tp, default=None, dest=field, help=f"TrainConfig.{field}")
    track_defaults(p, _REQUIRED)
    p.set_defaults(func=run, parser=p)


def _configs(args: argparse.Namespace):
    """The recipe and policy config the options name. A resume resolves them the same way and the
    trainer refuses any difference from the run's (naming it): nothing given is silently replaced."""
    from tvfdit.cli.cameras import parse_cameras, with_cameras
    from tvfdit.config import default_weights, preset_with_weights
    from tvfdit.train.config import get_train_preset

    overrides = {f: getattr(args, f) for f, _ in _OVERRIDES.values() if getattr(args, f) is not None}
    if getattr(args, "compile", None):
        overrides["compile"] = True
    weights = args.weights or default_weights(args.preset)
    cfg = get_train_preset(args.recipe or args.preset).replace(**overrides)
    policy_config = preset_with_weights(args.preset, weights, args.policy_overrides)
    if args.state_dim is not None:
        policy_config = policy_config.replace(state_dim=args.state_dim)
    policy_config = with_cameras(policy_config, parse_cameras(args.cameras), args.policy_overrides)
    return cfg, policy_config, args.prompt


def _caches(args: argparse.Namespace) -> list[str | None]:
    """Each ``--dataset``'s cache: None (``--no-cache``), its ``--cache``, or "auto" (next to it)."""
    from tvfdit.config import ConfigError

    n = len(args.dataset)
    if args.no_cache:
        return [None] * n
    if not args.cache:
        return ["auto"] * n
    if len(args.cache) != n:
        raise ConfigError(
            f"--cache is given {len(args.cache)} times for {n} --dataset: give one --cache per --dataset, in "
            "the same order, or none (each dataset's cache next to it)"
        )
    return list(args.cache)


def _dataset_specs(args: argparse.Namespace, policy_config: Any, prompt: str | None):
    """The run's datasets, each with its prompt and cache, and the camera mapping they share."""
    from tvfdit.cli.cameras import dataset_cameras, parse_cameras
    from tvfdit.cli.options import variant_prompts
    from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
    from tvfdit.train.datasets import DatasetSpec

    mapping = parse_cameras(args.cameras)
    specs, cameras = [], []
    for root, cache in zip(args.dataset, _caches(args), strict=True):
        dataset = LeRobotV3Dataset(root)
        _check_widths(args, policy_config, dataset)
        cameras.append(dataset_cameras(policy_config, dataset, mapping))  # every dataset has the cameras
        own = variant_prompts(args, dataset) if args.prompt_variant is not None else prompt
        specs.append(DatasetSpec(dataset, own, cache))
    return specs, cameras[0]


def _check_widths(args: argparse.Namespace, policy_config: Any, dataset: Any) -> None:
    """:class:`ConfigError` naming the option and the fix when the policy's state token or action
    width does not fit ``dataset``'s ``observation.state`` / ``action`` (before anything is built)."""
    from tvfdit.config import ConfigError

    option = (f"--state-dim {args.state_dim}" if args.state_dim is not None
              else f"--preset {args.preset}'s state_dim={policy_config.state_dim}")  # fmt: skip
    feature = dataset.features.get("observation.state")
    width = int(math.prod(feature.get("shape") or (1,))) if feature is not None else None
    if policy_config.state_dim > 0 and width is None:
        raise ConfigError(
            f"{option} adds a state token, but {dataset.root} has no observation.state; give --state-dim 0 "
            "(images and prompt only) or a dataset that records the joints"
        )
    if policy_config.state_dim > 0 and width != policy_config.state_dim:
        raise ConfigError(
            f"{option} does not fit {dataset.root}: its observation.state has {width} dimensions; give "
            f"--state-dim {width} (a state token over all of them) or --state-dim 0 (none)"
        )
    action = dataset.features.get("action")
    a_width = int(math.prod(action.get("shape") or (1,))) if action is not None else None
    if a_width is not None and a_width != policy_config.action_dim:
        set_here = any(item.partition("=")[0].strip() == "action_dim" for item in args.policy_overrides)
        who = f"--set action_dim={policy_config.action_dim}" if set_here else f"--preset {args.preset}"
        raise ConfigError(
            f"{who} predicts {policy_config.action_dim}-dim actions, but the action of "
            f"{dataset.root} has {a_width} dimensions; give --set action_dim={a_width}"
        )


def run(args: argparse.Namespace) -> int:
    from accelerate import Accelerator

    from tvfdit.train.trainer import Trainer

    resolve(args, args.parser, _REQUIRED)
    cfg, policy_config, prompt = _configs(args)
    specs, cameras = _dataset_specs(args, policy_config, prompt)
    accelerator = Accelerator(cpu=True) if args.cpu else None
    trainer = Trainer(
        cfg, policy_config, specs, args.out, resume=args.resume, overwrite=args.overwrite, cameras=cameras,
        accelerator=accelerator, progress=not args.no_progress,
    )  # fmt: skip
    if trainer.acc.is_main_process:
        save_options(args.out, args, args.parser)  # what --resume reads back
    history = trainer.fit()
    if trainer.acc.is_main_process:
        _print_summary(history)
    return 0


def _print_summary(history: list[dict]) -> None:
    for kind in ("train", "val"):
        recs = [r for r in history if r["kind"] == kind]
        if len(recs) >= 1:
            a, b = recs[0], recs[-1]
            extra = f" (EMA {a['loss_ema']:.4f} -> {b['loss_ema']:.4f})" if kind == "val" else ""
            print(f"{kind} loss: step {a['step']} {a['loss']:.4f} -> step {b['step']} {b['loss']:.4f}{extra}")
