"""The exception types of the data pipeline.

Every message names where the problem is (dataset, split, episode, key, file) and what was
expected against what was found, so a broken shard of a 60k-episode dataset can be located from
the log.
"""

from __future__ import annotations

import os


class DataValidationError(ValueError):
    """Bad data or configuration found while building the pipeline."""


class DataCorruptionError(DataValidationError):
    """A file on disk is missing, truncated or unreadable (a TFRecord shard of the source, or a
    file of a converted store). The message names the dataset and the file; re-download,
    re-generate or re-convert that file."""


def where(
    dataset: str | None = None,
    episode: int | str | None = None,
    key: str | None = None,
    split: str | None = None,
    file: str | os.PathLike | None = None,
) -> str:
    """A uniform location prefix:
    ``dataset 'bridge_orig' split 'train' episode 12 key 'action' file '/data/x/action.npy'``."""
    parts = []
    if dataset is not None:
        parts.append(f"dataset {dataset!r}")
    if split is not None:
        parts.append(f"split {split!r}")
    if episode is not None:
        parts.append(f"episode {episode}")
    if key is not None:
        parts.append(f"key {key!r}")
    if file is not None:
        parts.append(f"file {os.fspath(file)!r}")
    return " ".join(parts)
