"""``tvfdit serve``: serve a policy over websocket + msgpack for another process (the robot's)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from tvfdit.cli.options import DTYPES, add_device_arg, add_guidance_arg, add_token_args, secret, token

if TYPE_CHECKING:
    from tvfdit.runtime.spec import ActionLimits


def register(sub: argparse._SubParsersAction) -> None:
    serve = sub.add_parser("serve", help="serve a policy over websocket + msgpack for another process")
    serve.add_argument("--checkpoint", type=Path, required=True, help="policy checkpoint directory")
    serve.add_argument(
        "--host", default="127.0.0.1", help="interface to bind (0.0.0.0 exposes it: set a token)"
    )
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--max-message-mb", type=float, default=None,
                       help="largest request accepted (default: twice a full observation of the policy)")  # fmt: skip
    serve.add_argument("--max-connections", type=int, default=8,
                       help="ordinary clients at once; the robot's priority slot comes on top")  # fmt: skip
    serve.add_argument("--priority-token-file", type=Path, default=None,
                       help="file whose first line a client must send to claim the robot's priority slot "
                       "(default: the first client that claims it gets it)")  # fmt: skip
    serve.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                       help="a browser origin allowed to connect, e.g. http://localhost:3000 (repeatable; "
                       "default: browsers are refused)")  # fmt: skip
    serve.add_argument("--control-hz", type=float, default=50.0, help="control rate announced to clients")
    serve.add_argument("--robot", choices=("aloha", "cobotmagic"), default=None,
                       help="refuse actions beyond this robot's joint limits (default: beyond the "
                       "checkpoint's training action range, widened by --action-margin)")  # fmt: skip
    serve.add_argument("--action-margin", type=float, default=None,
                       help="share of each joint's range by which actions may pass the limits before they "
                       "are refused (default: 0.25 of a robot's limits, 0.5 of the data's range)")  # fmt: skip
    add_device_arg(serve)
    serve.add_argument("--dtype", default="auto", choices=DTYPES, help="inference dtype")
    serve.add_argument("--seed", type=int, default=0, help="seed of the sampling noise")
    add_guidance_arg(serve)  # for clients that run --ensemble rtc
    add_token_args(serve)
    serve.set_defaults(func=serve_command)


def action_limits(robot: str | None, margin: float | None, policy: object) -> ActionLimits:
    """The range the server holds the actions to: ``robot``'s joint limits, or the policy's training
    action range (its normalisation bounds)."""
    from tvfdit.runtime.spec import ActionLimits

    if robot == "aloha":
        from tvfdit.runtime.robot import aloha_description

        return ActionLimits.of_robot(aloha_description(), 0.25 if margin is None else margin)
    if robot == "cobotmagic":
        from tvfdit.robots.cobotmagic.piper import piper_description

        return ActionLimits.of_robot(piper_description(), 0.25 if margin is None else margin)
    while not hasattr(policy, "action_bounds") and hasattr(policy, "policy"):  # an inference engine
        policy = policy.policy
    low, high = (t.detach().cpu().numpy() for t in policy.action_bounds())
    return ActionLimits.of_data(low, high, 0.5 if margin is None else margin)


def serve_command(args: argparse.Namespace) -> int:
    from tvfdit.runtime.policy_io import load_inference
    from tvfdit.runtime.server import PolicyServer, ServerConfig

    infer = load_inference(
        args.checkpoint, args.device, args.seed, args.dtype, max_guidance=args.max_guidance
    )
    config = ServerConfig(
        host=args.host,
        port=args.port,
        token=token(args),
        max_message_bytes=None if args.max_message_mb is None else int(args.max_message_mb * 2**20),
        control_hz=args.control_hz,
        max_connections=args.max_connections,
        priority_token=secret(args.priority_token_file),
        allowed_origins=tuple(args.allow_origin),
        action_limits=action_limits(args.robot, args.action_margin, infer.policy),
    )
    if config.host not in ("127.0.0.1", "localhost", "::1") and config.token is None:
        print(
            f"warning: serving on {config.host} without a token; anyone who can reach it can drive the policy"
        )
    lim = config.action_limits
    print(f"refusing actions beyond {lim.source} widened by {lim.margin:g} of each range")
    print(f"policy warmed up in {infer.warm_up():.1f} s")
    # no checkpoint path: clients need not know the disk
    server = PolicyServer(infer, infer.spec, config, rtc={"max_guidance": infer.max_guidance})
    print(f"serving {args.checkpoint} on ws://{config.host}:{config.port} (health: /healthz); Ctrl-C stops")
    server.serve_forever()
    return 0
