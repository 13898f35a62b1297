"""The one exception type of the data pipeline.

Every message names where the problem is (dataset, split, episode, key) and what was expected
against what was found, so a broken shard of a 60k-episode dataset can be located from the log.
"""

from __future__ import annotations


class DataValidationError(ValueError):
    """Bad data or configuration found while building the pipeline."""


def where(
    dataset: str | None = None,
    episode: int | str | None = None,
    key: str | None = None,
    split: str | None = None,
) -> str:
    """A uniform location prefix: ``dataset 'bridge_orig' split 'train' episode 12 key 'action'``."""
    parts = []
    if dataset is not None:
        parts.append(f"dataset {dataset!r}")
    if split is not None:
        parts.append(f"split {split!r}")
    if episode is not None:
        parts.append(f"episode {episode}")
    if key is not None:
        parts.append(f"key {key!r}")
    return " ".join(parts)
