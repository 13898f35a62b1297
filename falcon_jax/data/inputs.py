"""The ``inputs`` asset: everything that turns raw observations into a model's inputs.

Every checkpoint (training stages, converted official weights) stores it next to
``model_config``; :meth:`falcon_jax.policy.FalconPolicy.from_checkpoint` builds its
preprocessing from it and from nothing else. A missing field is an error naming it (never a
default), and :meth:`ModelInputs.check_model` rejects an asset that contradicts the model config.

:func:`observation_frame` is the one mapping from raw per-frame observations (the simulator's /
robot's keys, :data:`OBSERVATION_KEYS`) to the model's input keys (:data:`VIEW_KEYS`); the data
pipeline decodes every stored view with :func:`view_pixels`, the same resize it applies here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
from PIL import Image

from falcon_jax.batch_keys import ESM_IMAGE_KEY, VIEW_KEYS
from falcon_jax.data import images as img_lib
from falcon_jax.data.config import ESM_PREPROCESS, FALCON_PROMPT, DataConfig

INPUTS_ASSET = "inputs"
# raw observation key of each view (falcon_jax.envs and the eager policy API)
OBSERVATION_KEYS = {"primary": "image", "secondary": "secondary_image", "wrist": "wrist_image"}


class InputsAssetError(ValueError):
    """A checkpoint's ``inputs`` asset is missing, incomplete or contradicts the model config."""


@dataclasses.dataclass(frozen=True)
class ModelInputs:
    """Attributes:
    prompt_template: the text template (``"{instruction}"`` inside) the model was trained with.
    text_length: L, the token budget of the prompt.
    views: the image views the data pipeline loaded (of primary / secondary / wrist).
    image_sizes: view → (H, W) the frames are resized to.
    esm_pixel_range: "unit" ([0, 1]) or "byte" (0–255, official CALVIN B1) ESM pixels.
    esm_preprocess: "stretch" (resize to the square) or "pad_square" (black-pad, then resize).
    window: T history frames per prediction; pad_history: the history rule
      (:func:`falcon_jax.data.windows.history_steps`).
    chunk: C actions per prediction.
    normalization: dataset → the action normalisation mode its statistics were applied with.
    statistics: dataset → the statistics the pipeline normalised with (``{"action": {...}}``).
    use_depth / use_camera: the policy feeds the ESM depth / camera pose (the model must have
      that conditioning; a model with it also runs without, e.g. under the official SimplerEnv
      evaluation, which passes RGB only).
    """

    prompt_template: str
    text_length: int
    views: tuple[str, ...]
    image_sizes: Mapping[str, tuple[int, int]]
    esm_pixel_range: str
    esm_preprocess: str
    window: int
    pad_history: bool
    chunk: int
    normalization: Mapping[str, str]
    statistics: Mapping[str, Any]
    use_depth: bool
    use_camera: bool

    def __post_init__(self):
        object.__setattr__(self, "views", tuple(self.views))
        object.__setattr__(
            self,
            "image_sizes",
            {v: tuple(int(x) for x in hw) for v, hw in dict(self.image_sizes).items()},
        )
        if "{instruction}" not in self.prompt_template:
            raise InputsAssetError(
                f"inputs.prompt_template {self.prompt_template!r} lacks '{{instruction}}'"
            )
        bad = [v for v in self.views if v not in VIEW_KEYS]
        if bad or not self.views or "primary" not in self.views:
            raise InputsAssetError(
                f"inputs.views {list(self.views)}: expected 'primary' and a subset of {list(VIEW_KEYS)}"
            )
        if sorted(self.image_sizes) != sorted(self.views):
            raise InputsAssetError(
                f"inputs.image_sizes has views {sorted(self.image_sizes)}, inputs.views {sorted(self.views)}"
            )
        if self.esm_preprocess not in ESM_PREPROCESS:
            raise InputsAssetError(
                f"inputs.esm_preprocess {self.esm_preprocess!r}: expected one of {ESM_PREPROCESS}"
            )
        if self.esm_preprocess == "pad_square" and (self.use_depth or self.use_camera):
            # depth and intrinsics are made for the stretched frame, not the padded square
            raise InputsAssetError(
                f"inputs.esm_preprocess 'pad_square' is RGB only, but inputs.use_depth / "
                f"use_camera are {self.use_depth} / {self.use_camera}"
            )
        if sorted(self.normalization) != sorted(self.statistics):
            raise InputsAssetError(
                f"inputs.normalization names datasets {sorted(self.normalization)}, "
                f"inputs.statistics {sorted(self.statistics)}"
            )
        for name, mode in self.normalization.items():
            stored = self.statistics[name].get("action", {}).get("normalization")
            if stored != mode:
                raise InputsAssetError(
                    f"inputs.normalization[{name!r}] is {mode!r} but inputs.statistics"
                    f"[{name!r}].action.normalization is {stored!r}"
                )
        for name in ("text_length", "window", "chunk"):
            if int(getattr(self, name)) < 1:
                raise InputsAssetError(f"inputs.{name} must be ≥ 1, got {getattr(self, name)}")

    # ------------------------------------------------------------------ (de)serialisation

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["views"] = list(self.views)
        d["image_sizes"] = {v: list(hw) for v, hw in self.image_sizes.items()}
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, where: str = "checkpoint") -> ModelInputs:
        """The stored asset → ModelInputs; a missing asset, a missing or unknown field is an
        :class:`InputsAssetError` naming it."""
        if d is None:
            raise InputsAssetError(
                f"{where} has no {INPUTS_ASSET!r} asset (prompt template, text length, views, "
                "history rule, normalisation); re-save it with falcon_jax.train or convert it again"
            )
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [n for n in names if n not in d]
        if missing:
            raise InputsAssetError(f"{where}: the {INPUTS_ASSET!r} asset lacks {missing}")
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise InputsAssetError(f"{where}: the {INPUTS_ASSET!r} asset has unknown {unknown}")
        return cls(**{n: d[n] for n in names})

    @classmethod
    def for_model(
        cls,
        mc,
        statistics: Mapping[str, Any],
        *,
        text_length: int,
        prompt_template: str = FALCON_PROMPT,
        pad_history: bool = True,
        esm_preprocess: str = "stretch",
        use_depth: bool | None = None,
        use_camera: bool | None = None,
    ) -> ModelInputs:
        """The asset of a model trained at its own image size with ``statistics`` (dataset →
        statistics) — for benchmarks and models built outside the trainer. ``use_depth`` /
        ``use_camera``: default the model's conditioning."""
        s = (mc.image_size, mc.image_size)
        views = ("primary", "wrist") if mc.use_wrist else ("primary",)
        return cls(
            prompt_template=prompt_template,
            text_length=text_length,
            views=views,
            image_sizes={v: s for v in views},
            esm_pixel_range=mc.esm_pixel_range,
            esm_preprocess=esm_preprocess,
            window=mc.window,
            pad_history=pad_history,
            chunk=mc.head.chunk,
            normalization={n: st["action"]["normalization"] for n, st in statistics.items()},
            statistics=dict(statistics),
            use_depth=(mc.esm is not None and mc.esm_depth) if use_depth is None else use_depth,
            use_camera=(
                (mc.esm is not None and mc.esm_camera) if use_camera is None else use_camera
            ),
        )

    # ------------------------------------------------------------------ consistency

    def check_model(self, mc) -> None:
        """Raises :class:`InputsAssetError` naming the field where ``mc`` (a FalconConfig)
        contradicts this asset."""
        s = mc.image_size
        checks = [
            ("window", self.window, mc.window),
            ("chunk", self.chunk, mc.head.chunk),
            ("image_sizes['primary']", self.image_sizes["primary"], (s, s)),
            ("views has 'wrist'", "wrist" in self.views, bool(mc.use_wrist)),
        ]
        if mc.use_wrist and "wrist" in self.views:
            checks.append(("image_sizes['wrist']", self.image_sizes["wrist"], (s, s)))
        if mc.esm is not None:
            checks.append(("esm_pixel_range", self.esm_pixel_range, mc.esm_pixel_range))
        # the inputs may leave out a conditioning the model has, never feed one it lacks
        has_esm = mc.esm is not None
        if self.use_depth:
            checks.append(("use_depth", True, has_esm and bool(mc.esm_depth)))
        if self.use_camera:
            checks.append(("use_camera", True, has_esm and bool(mc.esm_camera)))
        if self.esm_preprocess == "pad_square":
            checks.append(("esm_preprocess 'pad_square' has an ESM", True, has_esm))
        for field, stored, model in checks:
            if stored != model:
                raise InputsAssetError(
                    f"inputs.{field} is {stored!r} but the model config gives {model!r}"
                )


def inputs_from_data_config(
    data: DataConfig | Mapping[str, Any], model_config, statistics: Mapping[str, Any]
) -> ModelInputs:
    """The asset of a training stage: its data config (after ``stage_data_config``), its model
    config and the statistics the data pipeline returned."""
    data = DataConfig.from_dict(data)
    mc = model_config
    return ModelInputs(
        prompt_template=data.prompt_template,
        text_length=data.text_length,
        views=data.views,
        image_sizes={v: data.image_size for v in data.views},
        esm_pixel_range=mc.esm_pixel_range,
        esm_preprocess=data.esm_preprocess,
        window=data.window,
        pad_history=data.pad_history,
        chunk=data.chunk,
        normalization={n: s["action"]["normalization"] for n, s in statistics.items()},
        statistics=dict(statistics),
        use_depth=mc.esm is not None and mc.esm_depth,
        use_camera=mc.esm is not None and mc.esm_camera,
    )


# ----------------------------------------------------------------------------- observations


def view_pixels(
    image: Image.Image | np.ndarray,
    size: tuple[int, int],
    box: img_lib.CropBox | None = None,
    jitter: img_lib.ColorJitter | None = None,
) -> np.ndarray:
    """One frame of a view (PIL or (H, W, 3) uint8) → (H', W', 3) uint8 at ``size`` (PIL
    bicubic; the data pipeline's decoding, with its optional crop / colour jitter)."""
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"expected an (H, W, 3) uint8 frame, got {image.shape} {image.dtype}")
        if box is None and jitter is None and image.shape[:2] == tuple(size):
            return image
        image = Image.fromarray(image)
    return img_lib.resize_frame(image, tuple(size), box, jitter=jitter)


def observation_frame(obs: Mapping[str, Any], inputs: ModelInputs) -> dict[str, np.ndarray]:
    """Raw observations of B environments at one step → the model's per-frame input keys.

    ``obs``: ``image`` (B, H, W, 3) uint8 and the other views' keys of
    :data:`OBSERVATION_KEYS`; with ``inputs.use_depth`` ``depth`` (B, H, W) float32 metres and
    ``depth_mask`` (B, H, W); with ``inputs.use_camera`` ``intrinsics`` (B, 3, 3) and
    ``extrinsics`` (B, 3, 4) world→camera. Returns ``image_<view>`` (B, H', W', 3) uint8 and
    ``depth_primary`` / ``depth_mask_primary`` / ``intrinsics_primary`` / ``extrinsics_primary``
    resized exactly as the data pipeline resizes stored frames (intrinsics rescaled with them),
    and with ``inputs.esm_preprocess == "pad_square"`` the ESM's own ``esm_image_primary``
    (B, S, S, 3) (:func:`~falcon_jax.data.images.esm_square_frame` of the raw frame, as the
    pipeline makes it).
    """
    out: dict[str, Any] = {}
    for view in inputs.views:
        key = OBSERVATION_KEYS[view]
        if key not in obs:
            raise ValueError(
                f"the checkpoint's inputs.views has {view!r}: observations need {key!r}; "
                f"got {sorted(obs)}"
            )
        frames, size = obs[key], inputs.image_sizes[view]
        if tuple(frames.shape[1:3]) == size:  # as is (also jax arrays under jit)
            out[VIEW_KEYS[view]] = frames
        else:
            out[VIEW_KEYS[view]] = np.stack(
                [view_pixels(f, size) for f in _host(frames, key, size)]
            )
    src_hw = tuple(obs["image"].shape[1:3])
    size = inputs.image_sizes["primary"]
    resized = src_hw != size
    if inputs.esm_preprocess == "pad_square":
        if not resized:  # a square frame at the model's size pads to itself
            out[ESM_IMAGE_KEY] = obs["image"]
        else:
            out[ESM_IMAGE_KEY] = np.stack(
                [
                    img_lib.esm_square_frame(Image.fromarray(f), size[0])
                    for f in _host(obs["image"], "image", size)
                ]
            )
    if inputs.use_depth:
        depth, mask = obs["depth"], obs["depth_mask"]
        if resized:
            depth = np.stack([img_lib.resize_depth(d, size) for d in _host(depth, "depth", size)])
            mask = np.stack(
                [img_lib.resize_depth(m, size) for m in _host(mask, "depth_mask", size)]
            )
        out["depth_primary"], out["depth_mask_primary"] = depth, mask
    if inputs.use_camera:
        k = obs["intrinsics"]
        out["intrinsics_primary"] = (
            img_lib.adjust_intrinsics(np.asarray(k), src_hw, size) if resized else k
        )
        out["extrinsics_primary"] = obs["extrinsics"]
    return out


def _host(x: Any, key: str, size: tuple[int, int]) -> np.ndarray:
    """``x`` as a numpy array for a host-side resize (impossible under ``jax.jit``)."""
    try:
        return np.asarray(x)
    except Exception as err:  # noqa: BLE001 — a traced array: the resize runs on the host
        raise ValueError(
            f"observations[{key!r}] has {tuple(x.shape[1:3])} pixels, the model's inputs "
            f"{size}: inside a jitted step frames must have the model's size (resize them "
            "on the host with observation_frame / FalconPolicy.__call__)"
        ) from err
