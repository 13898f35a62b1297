"""``config.data``: the data-pipeline configuration (frozen dataclass ↔ ml_collections dict).

Every field is documented in docs/data.md. ``DataConfig.from_dict`` accepts a plain dict or an
``ml_collections.ConfigDict`` and rejects unknown keys with a message naming them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from falcon_jax.batch_keys import ESM_IMAGE_KEY, VIEW_KEYS  # noqa: F401 (re-exported)
from falcon_jax.data.errors import DataValidationError
from falcon_jax.data.images import AugmentConfig
from falcon_jax.data.stats import NORMALIZATIONS

# The one prompt builder (re-exported here for the data pipeline and ``falcon_jax.data``).
from falcon_jax.models.vlm.tokenizer import FALCON_PROMPT, falcon_prompt  # noqa: F401
from falcon_jax.tree import check_keys, checked_mapping, plain

# How the ESM's image is made: "stretch" = the VLM's image (resized to image_size, aspect not
# kept); "pad_square" = the official SimplerEnv ESM input (images.esm_square_pad: black pad to a
# centred square, then resize), yielded as a separate batch key ESM_IMAGE_KEY.
ESM_PREPROCESS = ("stretch", "pad_square")


@dataclasses.dataclass(frozen=True)
class DatasetEntry:
    """One member of the mixture.

    ``spec`` declares a custom RLDS dataset (the :class:`~falcon_jax.data.registry.DatasetSpec`
    fields; used when converting) — at training time only ``name``/``weight``/splits matter.
    """

    name: str
    weight: float = 1.0
    train_split: str = ""  # "" → DataConfig.train_split
    eval_split: str = ""  # "" → DataConfig.eval_split
    spec: Mapping[str, Any] | None = None
    normalization: str = ""  # "" → DataConfig.normalization

    @classmethod
    def from_any(cls, d: Any) -> DatasetEntry:
        if isinstance(d, DatasetEntry):
            return d
        if isinstance(d, str):
            return cls(name=d)
        if isinstance(d, (tuple, list)):
            return cls(name=d[0], weight=float(d[1]))
        d = _plain(d)
        check_keys(
            d, cls, f"config.data.datasets entry {d.get('name', '?')!r}", error=DataValidationError
        )
        if "name" not in d:
            raise DataValidationError(f"config.data.datasets entry {d}: missing key 'name'")
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The data pipeline's configuration (see docs/data.md for every field)."""

    data_dir: str = ""  # root of the converted store (python -m falcon_jax.data.ingest)
    mix: str = ""  # a named mix (falcon_jax.data.mixes.NAMED_MIXES) ...
    datasets: tuple[DatasetEntry, ...] = ()  # ... and/or explicit entries
    balance_weights: bool = True  # weight × number of samples (OpenVLA default)
    train_split: str = "train"
    eval_split: str = "val"  # when a dataset has no such split, a tail of train is held out
    val_fraction: float = 0.05  # that tail (episodes), excluded from training
    batch_size: int = 16  # per process
    window: int = 1  # T history frames
    chunk: int = 5  # C future actions per history frame
    pad_history: bool = True  # False → only anchors with a full history (official CALVIN)
    image_size: tuple[int, int] = (224, 224)
    views: tuple[str, ...] = ("primary",)  # of primary / secondary / wrist
    missing_view: str = "error"  # or "zeros": a dataset without a requested view
    load_depth: bool = False  # depth_primary + depth_mask_primary
    load_camera: bool = False  # intrinsics_primary / extrinsics_primary
    load_proprio: bool = True
    proprio_dim: int = 0  # 0 → the largest in the mixture (others zero-padded)
    goal_image: bool = False  # goal_image_primary: the episode's last frame
    text_length: int = 64  # L
    prompt_template: str = FALCON_PROMPT  # must contain "{instruction}"
    skip_unlabeled: bool = False  # drop episodes with empty instructions (reported)
    # datasets whose anchors with an all-zero arm-action chunk are dropped (OpenVLA's DROID
    # zero-action filter; counted in the report)
    skip_idle: tuple[str, ...] = ("droid",)
    normalization: str = "bounds_q99"  # bounds_q99 | bounds | normal | fixed | none
    fixed_bounds: tuple[float, float] = (-0.65, 0.65)  # for "fixed" (CALVIN / RoboVLMs)
    normalize_proprio: bool = True
    binarize_gripper: bool = True  # gripper label {0, 1} with threshold 0.5
    augment: AugmentConfig = AugmentConfig()
    esm_preprocess: str = "stretch"  # one of ESM_PREPROCESS
    num_workers: int = 0  # grain worker processes (0 = in-process)
    worker_buffer_size: int = 2  # batches buffered per worker
    read_threads: int = 4  # threads reading + decoding inside each process
    prefetch_batches: int = 2
    stats_exact_limit: int = 1_000_000
    stats_bins: int = 16384
    stats_cache_dir: str = ""
    eval_num_batches: int = 0  # 0 → the whole held-out split (drop_remainder)
    verbose: bool = True  # print the per-dataset report

    def __post_init__(self):
        object.__setattr__(self, "datasets", tuple(DatasetEntry.from_any(d) for d in self.datasets))
        object.__setattr__(self, "views", tuple(self.views))
        object.__setattr__(self, "skip_idle", tuple(self.skip_idle))
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))
        object.__setattr__(self, "fixed_bounds", tuple(float(s) for s in self.fixed_bounds))
        if isinstance(self.augment, Mapping):
            object.__setattr__(
                self, "augment", _from_dict(AugmentConfig, self.augment, "config.data.augment")
            )
        self.validate()

    def validate(self) -> None:
        bad_views = [v for v in self.views if v not in VIEW_KEYS]
        if bad_views or not self.views:
            raise DataValidationError(
                f"config.data.views {list(self.views)}: expected a non-empty subset of "
                f"{list(VIEW_KEYS)}"
            )
        if self.normalization not in NORMALIZATIONS + ("fixed",):
            raise DataValidationError(
                f"config.data.normalization {self.normalization!r}: expected one of "
                f"{NORMALIZATIONS + ('fixed',)}"
            )
        for e in self.datasets:
            if e.normalization and e.normalization not in NORMALIZATIONS + ("fixed",):
                raise DataValidationError(
                    f"config.data.datasets[{e.name!r}].normalization {e.normalization!r}: "
                    f"expected one of {NORMALIZATIONS + ('fixed',)}"
                )
        for name in ("batch_size", "window", "chunk", "text_length"):
            if getattr(self, name) < 1:
                raise DataValidationError(
                    f"config.data.{name} must be ≥ 1, got {getattr(self, name)}"
                )
        if any(s < 1 for s in self.image_size) or len(self.image_size) != 2:
            raise DataValidationError(f"config.data.image_size {self.image_size}: expected (H, W)")
        if "{instruction}" not in self.prompt_template:
            raise DataValidationError(
                f"config.data.prompt_template {self.prompt_template!r} lacks '{{instruction}}'"
            )
        if self.missing_view not in ("error", "zeros"):
            raise DataValidationError(
                f"config.data.missing_view {self.missing_view!r}: expected 'error' or 'zeros'"
            )
        if not 0.0 <= self.val_fraction < 1.0:
            raise DataValidationError(
                f"config.data.val_fraction {self.val_fraction}: expected [0, 1)"
            )
        if self.esm_preprocess not in ESM_PREPROCESS:
            raise DataValidationError(
                f"config.data.esm_preprocess {self.esm_preprocess!r}: expected one of "
                f"{ESM_PREPROCESS}"
            )
        if self.esm_preprocess == "pad_square":
            if "primary" not in self.views or self.image_size[0] != self.image_size[1]:
                raise DataValidationError(
                    f"config.data.esm_preprocess 'pad_square' needs the 'primary' view and a "
                    f"square image_size; got views {list(self.views)}, image_size "
                    f"{self.image_size}"
                )
            if self.load_depth or self.load_camera:
                # depth and intrinsics are produced for the stretched frame
                raise DataValidationError(
                    "config.data.esm_preprocess 'pad_square' does not support load_depth / "
                    f"load_camera (got {self.load_depth} / {self.load_camera}): depth and "
                    "intrinsics are made for the stretched frame (the official SimplerEnv ESM "
                    "input is RGB only)"
                )

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_dict(cls, d: Any) -> DataConfig:
        return _from_dict(cls, d, "config.data")

    @classmethod
    def full(cls, **kw) -> DataConfig:
        """Full-size training: 224² images, window 1, chunk 5, the OXE augmentation (SimplerEnv)."""
        return cls(**{"augment": AugmentConfig.oxe(), **kw})

    @classmethod
    def tiny(cls, **kw) -> DataConfig:
        """CPU tests: 28² images, batch 2, window 2, chunk 3, 16 text tokens."""
        return cls(
            **{
                "image_size": (28, 28),
                "batch_size": 2,
                "window": 2,
                "chunk": 3,
                "text_length": 16,
                "verbose": False,
                **kw,
            }
        )

    def to_dict(self) -> dict[str, Any]:
        return _plain(dataclasses.asdict(self))


def _plain(d: Any) -> Any:
    return plain(d, keep_tuples=True)  # tuples stay tuples: views, image_size, datasets


def _from_dict(cls, d: Any, where_: str):
    if isinstance(d, cls):
        return d
    kw = checked_mapping(_plain(d), cls, where_, error=DataValidationError)
    for k in (
        "crop_scale",
        "crop_ratio",
        "contrast",
        "saturation",
        "image_size",
        "views",
        "fixed_bounds",
        "datasets",
        "skip_idle",
    ):
        if k in kw and isinstance(kw[k], list):
            kw[k] = tuple(kw[k])
    return cls(**kw)
