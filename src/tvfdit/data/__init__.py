"""Data: LeRobotDataset v3 read/write, ALOHA HDF5 import, training samples, statistics.

Rooms: ``lerobot_v3`` (reader), ``lerobot_v3_write`` (writer), ``video`` (PyAV), ``hdf5`` (import),
``windows`` (training samples), ``stats`` (statistics), ``errors``. The names below are imported
lazily so that ``tvfdit --help`` does not load torch or PyAV.
"""

from __future__ import annotations

from tvfdit._lazy import lazy_getattr

_EXPORTS = {
    "LeRobotV3Dataset": "lerobot_v3",
    "LeRobotV3Writer": "lerobot_v3_write",
    "video_feature": "lerobot_v3_write",
    "vector_feature": "lerobot_v3_write",
    "VideoEncoding": "video",
    "convert_hdf5": "hdf5",
    "SampleConfig": "windows",
    "TrainingSamples": "windows",
    "split_episodes": "windows",
    "dataset_stats": "stats",
    "policy_stats": "stats",
}

__all__ = sorted(_EXPORTS)

__getattr__ = lazy_getattr("tvfdit.data", _EXPORTS)
