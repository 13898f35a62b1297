"""Reading RLDS datasets (TFDS format) from a local data dir — the only module that imports TF.

TensorFlow runs on the CPU only (``tf.config.set_visible_devices([], "GPU")`` before any op) and
is used only at conversion time: the training pipeline reads the converted store and never
imports this module.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from falcon_jax.data.errors import DataCorruptionError, DataValidationError, where
from falcon_jax.data.registry import DatasetSpec, required_keys
from falcon_jax.tree import plain

_TF = None


def _tf():
    """Imports TensorFlow hidden from every GPU (idempotent)."""
    global _TF
    if _TF is None:
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
        _patch_importlib_resources()
        import tensorflow as tf

        try:
            tf.config.set_visible_devices([], "GPU")
        except RuntimeError:  # already initialised: devices can no longer change
            pass
        _TF = tf
    return _TF


def _patch_importlib_resources() -> None:
    """TFDS 4.9 lazily imports the ``importlib_resources`` backport inside
    ``DatasetBuilder.code_path`` but only declares it for Python < 3.9; on newer Pythons the
    standard library module has the same ``abc.Traversable`` API, so alias it when the backport
    is absent."""
    import importlib.util
    import sys

    if (
        "importlib_resources" not in sys.modules
        and importlib.util.find_spec("importlib_resources") is None
    ):
        import importlib.resources
        import importlib.resources.abc

        sys.modules["importlib_resources"] = importlib.resources


def find_builder_dir(data_dir: str | os.PathLike, name: str, version: str | None = None) -> str:
    """``<data_dir>/<name>/<version>`` (the newest version when none is given)."""
    data_dir = os.fspath(data_dir)
    if not os.path.isdir(data_dir):
        raise DataValidationError(f"{where(name)}: data dir {data_dir!r} does not exist")
    base = os.path.join(data_dir, name)
    if not os.path.isdir(base):
        have = sorted(os.listdir(data_dir))
        raise DataValidationError(
            f"{where(name)}: no directory {base!r}; the data dir holds {have}"
        )
    if version is None:
        versions = [
            v
            for v in os.listdir(base)
            if os.path.exists(os.path.join(base, v, "dataset_info.json"))
        ]
        if not versions:
            raise DataValidationError(
                f"{where(name)}: {base!r} has no version directory with a dataset_info.json"
            )
        version = max(
            versions, key=lambda v: tuple(int(p) if p.isdigit() else 0 for p in v.split("."))
        )
    path = os.path.join(base, version)
    if not os.path.exists(os.path.join(path, "dataset_info.json")):
        raise DataValidationError(
            f"{where(name)}: {path!r} is not a TFDS builder directory (no dataset_info.json)"
        )
    return path


def open_builder(data_dir: str | os.PathLike, name: str, version: str | None = None):
    _tf()
    import tensorflow_datasets as tfds

    return tfds.builder_from_directory(find_builder_dir(data_dir, name, version))


def _feature_at(features, path: list[str]):
    import tensorflow_datasets as tfds

    node = features
    for part in path:
        if isinstance(node, tfds.features.Dataset):
            node = node.feature
        if not isinstance(node, tfds.features.FeaturesDict) or part not in node:
            return None
        node = node[part]
    return node


def validate_features(builder, spec: DatasetSpec) -> None:
    """Checks, before reading anything, that every key the spec uses is declared by the builder
    with a usable type (images uint8 with 3 channels, actions numeric)."""
    import tensorflow_datasets as tfds

    steps = builder.info.features["steps"] if "steps" in builder.info.features else None
    if steps is None:
        raise DataValidationError(
            f"{where(spec.name, key='steps')}: not an RLDS dataset (no 'steps' feature)"
        )
    for key in required_keys(spec):
        feat = _feature_at(steps, key.split("/"))
        if feat is None:
            raise DataValidationError(
                f"{where(spec.name, key=key)}: the builder declares no such step feature "
                f"(spec {spec.name!r} needs it)"
            )
        if key.startswith("observation/") and key.split("/", 1)[1] in spec.images.values():
            shape, dtype = tuple(feat.shape), np.dtype(feat.np_dtype)
            if dtype != np.uint8 or len(shape) != 3 or shape[-1] != 3:
                raise DataValidationError(
                    f"{where(spec.name, key=key)}: expected a uint8 image (H, W, 3), declared "
                    f"{type(feat).__name__} {shape} {dtype}"
                )
        elif isinstance(feat, (tfds.features.Tensor,)) and not isinstance(
            feat, (tfds.features.Image, tfds.features.Text)
        ):
            dtype = np.dtype(feat.np_dtype)
            is_lang = key == spec.language and spec.language_encoding == "text"
            if not is_lang and dtype.kind not in "biuf":
                raise DataValidationError(
                    f"{where(spec.name, key=key)}: expected a numeric tensor, declared {dtype}"
                )


def _decoders(builder, spec: DatasetSpec) -> dict:
    """Skip image decoding for image features (we keep the source JPEG/PNG bytes)."""
    import tensorflow_datasets as tfds

    obs = _feature_at(builder.info.features["steps"], ["observation"])
    dec: dict[str, Any] = {}
    keys = list(spec.images.values()) + list(spec.depth.values())
    for k in keys:
        feat = obs[k] if obs is not None and k in obs else None
        if isinstance(feat, tfds.features.Image):
            dec[k] = tfds.decode.SkipDecoding()
    return {"steps": {"observation": dec}} if dec else {}


def image_formats(builder, spec: DatasetSpec) -> dict[str, str]:
    import tensorflow_datasets as tfds

    obs = _feature_at(builder.info.features["steps"], ["observation"])
    out = {}
    for view, k in spec.images.items():
        feat = obs[k]
        if isinstance(feat, tfds.features.Image):
            out[view] = feat.encoding_format or "png"
        else:
            out[view] = "raw"
    return out


def iter_episodes(
    builder, split: str, spec: DatasetSpec, max_episodes: int | None = None
) -> Iterator[tuple[int, dict, dict]]:
    """Yields ``(episode_index, batched_steps, episode_metadata)`` as numpy, in file order.

    A TensorFlow read error (a truncated or corrupt shard, a missing file) is raised as
    :class:`DataCorruptionError` naming the dataset, split, episode, shard file and the record
    index / byte offset TF reports (see :func:`_corrupt_shard_error`).
    """
    tf = _tf()
    import tensorflow_datasets as tfds

    if split not in builder.info.splits:
        raise DataValidationError(
            f"{where(spec.name, split=split)}: split unknown; the builder has "
            f"{sorted(builder.info.splits)}"
        )
    from tensorflow.python.util import deprecation

    with deprecation.silence():  # TFDS's add_tfds_id uses the deprecated CounterV2
        ds = builder.as_dataset(
            split=split,
            shuffle_files=False,
            decoders=_decoders(builder, spec),
            # one shard at a time, in shard order: the episode order is the file order, and
            # the tfds_id ('<shard>__<record>') of the last episode read locates a failing
            # record
            read_config=tfds.ReadConfig(add_tfds_id=True, interleave_cycle_length=1),
        )
    episodes = iter(ds)
    i, last_id = 0, None
    while max_episodes is None or i < max_episodes:
        try:
            ep = next(episodes)
        except StopIteration:
            return
        except tf.errors.OpError as e:
            raise _corrupt_shard_error(builder, split, spec.name, i, last_id, e) from e
        last_id = ep.pop("tfds_id").numpy().decode()
        try:
            # TFDS decodes an episode's steps as one sequence and slices it, so the cardinality
            # is known and batching them all is one cheap op (tf.data preallocates a batch:
            # never batch by a huge constant); count only as a fallback
            steps_ds = ep["steps"]
            n = int(steps_ds.cardinality().numpy())
            if n < 0:  # unknown / infinite cardinality
                n = int(steps_ds.reduce(0, lambda c, _: c + 1).numpy())
            if n == 0:
                raise DataValidationError(
                    f"{where(spec.name, i, split=split)}: empty episode (0 steps)"
                )
            steps = next(iter(tfds.as_numpy(steps_ds.batch(n))))
            meta = tfds.as_numpy(ep["episode_metadata"]) if "episode_metadata" in ep else {}
        except tf.errors.OpError as e:  # the record was read but does not decode
            raise _corrupt_shard_error(
                builder, split, spec.name, i, last_id, e, current=True
            ) from e
        yield i, plain(steps, keep_tuples=True), plain(meta, keep_tuples=True)
        i += 1


def _tf_message(err: Exception) -> str:
    """TF's error text without the ``{{function_node …}}`` prefix and ``[Op:…]`` suffix."""
    msg = getattr(err, "message", None) or str(err)
    msg = re.sub(r"^\{\{function_node [^}]*\}\}\s*", "", msg)
    msg = re.sub(r"\s*\[Op:[^\]]*\].*$", "", msg, flags=re.S)
    return msg.strip()


def _scan_tfrecord(path: str) -> tuple[int, str] | None:
    """Reads one TFRecord file record by record: ``(records read, TF error)`` at the first
    failure, ``None`` if the whole file reads."""
    tf = _tf()
    count = 0
    try:
        for _ in tf.data.TFRecordDataset(path):
            count += 1
    except tf.errors.OpError as e:
        return count, f"{type(e).__name__}: {_tf_message(e)}"
    return None


def _corrupt_shard_error(
    builder,
    split: str,
    dataset: str,
    episode: int,
    last_id: str | None,
    err: Exception,
    *,
    current: bool = False,
) -> DataCorruptionError:
    """The error for a TF read failure at split episode ``episode``.

    Shards are read one at a time in order, so the failing record is the one after ``last_id``
    (the tfds_id ``<shard>__<record>`` of the last episode read; with ``current`` it is that
    episode's own record): in the same shard, or the first record of the next one. A TFRecord
    shard is re-read record by record to confirm it and take the record index and the byte
    offset TF reports; if it reads cleanly, the later shards of the split are scanned.
    """
    instructions: Sequence = list(builder.info.splits[split].file_instructions)
    paths = [os.fspath(fi.filename) for fi in instructions]
    tf_error = f"{type(err).__name__}: {_tf_message(err)}"
    shard, record = 0, None
    if last_id is not None:
        prefix, _, index = last_id.rpartition("__")
        hits = [k for k, p in enumerate(paths) if p == prefix or p.endswith(os.sep + prefix)]
        if hits:
            shard, record = hits[0], int(index) + (0 if current else 1)
            fi = instructions[shard]
            if not current and record >= fi.skip + fi.take and shard + 1 < len(paths):
                shard, record = shard + 1, instructions[shard + 1].skip
    elif instructions:
        record = instructions[0].skip
    is_tfrecord = "tfrecord" in str(getattr(builder.info, "file_format", "tfrecord")).lower()
    if is_tfrecord and not current:
        for k in range(shard, len(paths)):
            found = _scan_tfrecord(paths[k]) if os.path.exists(paths[k]) else None
            if found is not None:
                shard, (record, tf_error) = k, found
                break
    if not paths:
        return DataCorruptionError(
            f"{where(dataset, episode, split=split)}: reading the split failed ({tf_error}); "
            f"the builder lists no shard files"
        )
    offset = re.search(r"record at (?:byte )?(\d+)", tf_error)
    at = f"record {record} of the shard" if record is not None else "an unknown record"
    if offset:
        at += f", byte offset {offset.group(1)}"
    if not os.path.exists(paths[shard]):
        what = "the shard file is missing"
    elif current:
        what = f"{at} was read but does not decode"
    else:
        size = os.path.getsize(paths[shard])
        what = f"the shard ({size} bytes) is truncated or corrupt at {at}"
    return DataCorruptionError(
        f"{where(dataset, episode, split=split, file=paths[shard])}: {what} — {tf_error}; "
        f"re-download or re-generate this shard"
    )


def split_names(builder) -> list[str]:
    return sorted(builder.info.splits)
