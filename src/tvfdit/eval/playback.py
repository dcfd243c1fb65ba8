"""The playback baseline: one recorded demonstration's actions replayed open-loop, whatever the scene.

The paper's playback row sends a recorded episode's joint targets to the robot again without looking:
it succeeds only where the objects happen to lie where they lay in the recording. Here the recorded
``action`` column drives :func:`~tvfdit.eval.rollout.rollout` through a stand-in policy that returns,
at tick k, a one-action chunk holding recorded action k (the last one after the recording ends), so
the replay goes through the same safety clamp and rate limit, the same stage bookkeeping, videos,
plots and report as :func:`~tvfdit.eval.evaluate.evaluate`. Episode i starts from seed
``config.seed + i``; from the recorded episode's own seed (``tvfdit.episode_seeds`` in a ``tvfdit sim
record`` dataset's ``meta/info.json``) the replay reproduces the recording exactly.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.data.errors import DatasetError
from tvfdit.eval.evaluate import EvalConfig, evaluate
from tvfdit.eval.rollout import InferFn, RolloutConfig
from tvfdit.runtime.ensemble import EnsembleConfig
from tvfdit.runtime.spec import PolicySpec

ACTION_KEY = "action"
VIDEO_SIZE = 224  # px: the videos' size when the dataset does not say what it was recorded at


class NotRecordedBySimError(DatasetError):
    """The dataset lacks what ``tvfdit sim record`` stores (the ``tvfdit`` block of ``meta/info.json``)."""


@dataclass(frozen=True)
class RecordedEpisode:
    """One episode of a dataset, as the playback needs it.

    ``actions`` float32 (N, 14) joint targets; ``prompt`` the episode's task string; ``task``, ``seed``
    and ``record_config`` come from the ``tvfdit`` block of ``meta/info.json`` (None / ``{}`` for a
    dataset that ``tvfdit sim record`` did not write).
    """

    dataset: Path
    episode: int
    actions: np.ndarray
    prompt: str
    task: str | None
    seed: int | None
    record_config: dict[str, Any]

    def require_seed(self) -> int:
        """The seed the episode was recorded from; :class:`NotRecordedBySimError` if it is unknown."""
        if self.seed is None:
            raise NotRecordedBySimError(
                f"{self.dataset} does not store the seed episode {self.episode} was recorded from "
                "(meta/info.json has no tvfdit.episode_seeds: it was not recorded by 'tvfdit sim "
                "record'); pass the seeds to replay it in (--seed S) instead"
            )
        return self.seed

    def require_task(self) -> str:
        """The sim task it was recorded in; :class:`NotRecordedBySimError` if it is unknown."""
        if self.task is None:
            raise NotRecordedBySimError(
                f"{self.dataset} does not say which sim task it was recorded in (not recorded by "
                "'tvfdit sim record'); name the task (--task T)"
            )
        return self.task


def load_recorded_episode(dataset_root: str | Path, episode: int) -> RecordedEpisode:
    """Read episode ``episode``'s actions and recording facts from the dataset at ``dataset_root``."""
    from tvfdit.data import LeRobotV3Dataset

    ds = LeRobotV3Dataset(dataset_root, check_videos=False)
    try:
        if episode not in ds.episodes:
            raise DatasetError(
                f"episode {episode} is not in {ds.root}: it has {ds.num_episodes} episode(s) "
                f"({_ranges(ds.episode_indices)}); pick one of those (--episode K)"
            )
        actions = np.array(ds.episode_column(ACTION_KEY, episode), dtype=np.float32)  # (N, A)
        prompt = ds.frame_task(episode, 0)
        ours = ds.info.get("tvfdit") or {}
        seeds = ours.get("episode_seeds")
        position = ds.episode_indices.index(episode)
        seed = int(seeds[position]) if seeds is not None and position < len(seeds) else None
        record_config = dict(ours.get("record_config") or {})
        return RecordedEpisode(
            Path(ds.root), episode, actions, prompt, record_config.get("task"), seed, record_config
        )
    finally:
        ds.close()


def _ranges(indices: list[int]) -> str:
    return (
        f"{indices[0]}..{indices[-1]}"
        if indices == list(range(indices[0], indices[-1] + 1))
        else str(indices)
    )


def playback_infer(actions: np.ndarray) -> InferFn:
    """A stand-in policy: at tick k, the chunk (1, A) of ``actions[k]`` (the last action after the end)."""
    actions = np.asarray(actions, dtype=np.float32)
    if actions.ndim != 2 or len(actions) == 0:
        raise ConfigError(f"playback needs a (N, A) action array with N >= 1, got shape {actions.shape}")

    def infer(model_input: dict[str, Any]) -> np.ndarray:
        return actions[min(int(model_input["tick"]), len(actions) - 1)][None]  # (1, A)

    return infer


def playback_spec(recorded: RecordedEpisode) -> PolicySpec:
    """What the sim renders during a playback: the recording's cameras and image size (only the videos
    look at the images), one frame, one-action chunks."""
    from tvfdit.sim.aloha import CAMERAS

    cfg = recorded.record_config
    size = int(cfg.get("image_size") or VIDEO_SIZE)
    return PolicySpec(
        cameras=tuple(cfg.get("cameras") or CAMERAS),
        n_frames=1,
        image_size=(size, size),
        action_dim=recorded.actions.shape[1],
        chunk_size=1,
    )


def playback_episodes(
    dataset_root: str | Path, episode: int, config: EvalConfig, out: Path, progress: bool = True
) -> dict[str, Any]:
    """Replay episode ``episode`` of the dataset at ``dataset_root`` open-loop in ``config.episodes``
    sim episodes of ``config.task`` from seeds ``config.seed + i``; write and return the report of
    :func:`~tvfdit.eval.evaluate.evaluate` (``out/report.json``, ``out/report.md``, plots, videos) with
    ``method: "playback"`` and ``playback: {dataset, episode, seed}`` (``seed``: the recorded
    episode's own, None if the dataset does not store it). The prompt is not used; the report names
    the recorded episode's task string as its prompt."""
    recorded = load_recorded_episode(dataset_root, episode)
    spec = playback_spec(recorded)
    if recorded.actions.shape[1] != 14:
        raise ConfigError(
            f"{recorded.dataset} episode {episode}: its {ACTION_KEY!r} has {recorded.actions.shape[1]} "
            "values per frame; the ALOHA sim takes 14 joint targets"
        )
    rollout_config = RolloutConfig(prompt=recorded.prompt, ensemble=EnsembleConfig(mode="newest"))
    meta = {
        "method": "playback",
        "playback": {"dataset": str(recorded.dataset), "episode": episode, "seed": recorded.seed},
    }
    config = dataclasses.replace(config, prompt_variant=None)  # the replay reads no prompt
    return evaluate(playback_infer(recorded.actions), spec, rollout_config, config, out, meta, progress)
