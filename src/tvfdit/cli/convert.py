"""``tvfdit convert``: ALOHA/ACT HDF5 episodes into a LeRobotDataset v3."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "convert",
        help="import ALOHA/ACT HDF5 episodes into a LeRobotDataset v3",
        description="Convert ALOHA/ACT HDF5 episode files (or directories of them) into a LeRobotDataset v3.",
    )
    p.add_argument(
        "--hdf5", nargs="+", required=True, metavar="DIR_OR_FILE", help="episode files or directories"
    )
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--fps", type=int, default=50, help="frame rate of the recordings (default 50)")
    p.add_argument("--task", required=True, help="task instruction stored with every episode")
    p.add_argument("--robot-type", default="aloha",
                   help="the robot that recorded the episodes, written to meta/info.json; for aloha and "
                   "cobotmagic the joints and grippers are checked against its limits (default aloha)")  # fmt: skip
    p.add_argument("--gripper-range", default=None, metavar="LO,HI",
                   help="the raw gripper values meaning closed and open, mapped to 0..1 (the policy's units), "
                   "e.g. 0,70000 for a stroke in micrometres")  # fmt: skip
    p.add_argument("--crf", type=int, default=23, help="H.264 quality, lower is better (default 23)")
    p.add_argument("--gop", type=int, default=2, help="keyframe interval; small = fast random access")
    p.add_argument("--lossless", action="store_true", help="bit-exact RGB video (libx264rgb, crf 0; large)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.set_defaults(func=_convert)


def _convert(args: argparse.Namespace) -> int:
    from tvfdit.data.hdf5 import convert_hdf5
    from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
    from tvfdit.data.units import parse_gripper_range
    from tvfdit.data.video import VideoEncoding
    from tvfdit.robots.embodiment import known_robots

    factory = known_robots().get(args.robot_type)
    if factory is None:
        print(f"note: tvfdit does not know the robot {args.robot_type!r}: its units are not checked")
    gripper_range = parse_gripper_range(args.gripper_range) if args.gripper_range is not None else None
    encoding = VideoEncoding(crf=args.crf, gop=args.gop, lossless=args.lossless)
    out = convert_hdf5(
        args.hdf5, args.out, fps=args.fps, task=args.task, robot_type=args.robot_type,
        encoding=encoding, overwrite=args.overwrite, gripper_range=gripper_range,
        description=factory(control_hz=float(args.fps)) if factory is not None else None,
    )  # fmt: skip
    ds = LeRobotV3Dataset(out)
    print(f"wrote {ds.num_episodes} episodes, {ds.num_frames} frames, cameras {ds.camera_keys} to {out}")
    return 0
