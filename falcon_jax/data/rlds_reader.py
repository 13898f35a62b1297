"""Reading RLDS datasets (TFDS format) from a local data dir — the only module that imports TF.

TensorFlow runs on the CPU only (``tf.config.set_visible_devices([], "GPU")`` before any op) and
is used only at conversion time: the training pipeline reads the converted store and never
imports this module.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from falcon_jax.data.errors import DataValidationError, where
from falcon_jax.data.registry import DatasetSpec, required_keys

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
    """Yields ``(episode_index, batched_steps, episode_metadata)`` as numpy, in file order."""
    _tf()
    import tensorflow_datasets as tfds

    if split not in builder.info.splits:
        raise DataValidationError(
            f"{where(spec.name, split=split)}: split unknown; the builder has "
            f"{sorted(builder.info.splits)}"
        )
    ds = builder.as_dataset(
        split=split,
        shuffle_files=False,
        decoders=_decoders(builder, spec),
        read_config=tfds.ReadConfig(add_tfds_id=False),
    )
    for i, ep in enumerate(ds):
        if max_episodes is not None and i >= max_episodes:
            break
        # TFDS decodes an episode's steps as one sequence and slices it, so the cardinality is
        # known and batching them all is one cheap op (tf.data preallocates a batch: never
        # batch by a huge constant); count only as a fallback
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
        yield i, _to_plain(steps), _to_plain(meta)


def _to_plain(tree: Any) -> Any:
    if isinstance(tree, Mapping):
        return {k: _to_plain(v) for k, v in tree.items()}
    return tree


def split_names(builder) -> list[str]:
    return sorted(builder.info.splits)
