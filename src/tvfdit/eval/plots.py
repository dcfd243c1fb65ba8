"""Plots people would rather look at: joint trajectories and 3-D end-effector paths (paper Fig. 4)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

ALOHA_JOINTS = (
    [f"left_{n}" for n in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]
    + [f"right_{n}" for n in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]
)  # fmt: skip


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_joint_trajectories(
    episodes: Sequence[np.ndarray],
    path: str | Path,
    success: Sequence[bool] | None = None,
    names: Sequence[str] = ALOHA_JOINTS,
    fps: float = 50.0,
    title: str = "joint trajectories",
) -> Path:
    """One panel per joint, one line per episode ((T, A) arrays); failures dashed."""
    plt = pyplot()
    a = episodes[0].shape[1]
    cols = 7 if a % 7 == 0 else min(a, 4)
    rows = int(np.ceil(a / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.4 * cols, 1.9 * rows), sharex=True, squeeze=False)
    for j in range(a):
        ax = axes[j // cols][j % cols]
        for e, traj in enumerate(episodes):
            ok = success is None or success[e]
            t = np.arange(len(traj)) / fps
            ax.plot(t, traj[:, j], lw=0.8, ls="-" if ok else "--", alpha=0.8)
        ax.set_title(names[j] if j < len(names) else f"joint {j}", fontsize=7)
        ax.tick_params(labelsize=6)
    for j in range(a, rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.suptitle(title + ("" if success is None else "  (dashed: failed episodes)"), fontsize=9)
    fig.supxlabel("time [s]", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_ee_paths(
    paths: Sequence[Mapping[str, np.ndarray]],
    path: str | Path,
    success: Sequence[bool] | None = None,
    title: str = "end-effector paths",
) -> Path:
    """3-D paths of each arm's end effector ({arm: (T, 3)} per episode); start o, end x."""
    plt = pyplot()
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    colours = {"left": "tab:blue", "right": "tab:red"}
    for e, ep in enumerate(paths):
        ok = success is None or success[e]
        for arm, xyz in ep.items():
            ax.plot(
                xyz[:, 0],
                xyz[:, 1],
                xyz[:, 2],
                color=colours.get(arm, "k"),
                lw=0.8,
                ls="-" if ok else "--",
                alpha=0.7,
            )
            ax.scatter(*xyz[0], color=colours.get(arm, "k"), marker="o", s=8)
            ax.scatter(*xyz[-1], color=colours.get(arm, "k"), marker="x", s=12)
    for arm, c in colours.items():
        ax.plot([], [], color=c, label=f"{arm} arm")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
