"""Errors a user can hit when reading, writing or converting a dataset.

Every message names the file and, where known, the episode and frame, and says how to fix it.
"""

from __future__ import annotations


class DatasetError(Exception):
    """Base class: something is wrong with a dataset on disk or with how it is being read."""


class DatasetFormatError(DatasetError):
    """A file is missing or does not follow the LeRobotDataset v3 layout."""


class MissingFeatureError(DatasetError, KeyError):
    """A feature (column, camera) that was asked for is not in the dataset."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


class MissingInputError(DatasetError, FileNotFoundError):
    """An input file or folder that was named does not exist."""


class LengthMismatchError(DatasetError):
    """Two sources disagree on the length of an episode (metadata, parquet rows, video)."""


class VideoDecodeError(DatasetError):
    """A video file cannot be opened or a wanted frame cannot be decoded from it."""


class NonFiniteValueError(DatasetError):
    """A numeric column holds NaN or inf."""


class UnsafeOutputError(DatasetError, FileExistsError):
    """A writer's output path holds something it must not replace: its own inputs, or a directory that
    is not a dataset it wrote."""
