"""Decode, crop, resize and colour-augment frames on the host, in numpy / PIL, uint8 out.

Augmentation runs **on the host** in the grain workers (not on device): the pipeline must yield
uint8 (the model normalises on device), and decode + crop + resize is one PIL call per frame, so
the crop costs nothing extra. Parameters are drawn **once per sample** and applied to all T
frames of the window (temporal consistency) — except the CALVIN recipe's shift offsets, drawn per
frame as RoboVLMs does; the crop box is drawn per view, the colour jitter is shared across views.

Two named recipes: :meth:`AugmentConfig.oxe` (OpenVLA / RoboVLMs' OXE recipe: random-resized-crop
with area scale 0.9 (aspect 1), brightness ±0.2, contrast and saturation ×[0.8, 1.2], hue ±0.05)
and :meth:`AugmentConfig.calvin` (RoboVLMs' CALVIN ``RandomShiftsAug``: edge-replicate pad of
10 px (static view) / 4 px (wrist view) at the model resolution, cropped back at a random integer
offset per frame, no crop and no colour jitter).

:func:`esm_square_pad` is the ESM input of the official SimplerEnv path (black pad to a centred
square, bicubic resize), selected by ``DataConfig.esm_preprocess="pad_square"``.
"""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Sequence
from typing import Any

import numpy as np
from PIL import Image

from falcon_jax.data.errors import DataValidationError

# How RandomShiftsAug offsets are drawn: "per_sample" = one (dy, dx) in [0, 2·pad]² per sample,
# shared by its T frames; "robovlms_per_frame" = RoboVLMs' CALVIN dataset (traj_cons=True →
# RandomShiftsAug.forward_traj): an independent (dy, dx) per frame, each in [1, 2·pad].
SHIFT_DRAWS = ("per_sample", "robovlms_per_frame")


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Host-side augmentation; ``enabled=False`` gives a plain resize."""

    enabled: bool = False
    crop: bool = True  # random-resized crop (third-person views; the wrist too with wrist_crop)
    crop_scale: tuple[float, float] = (0.9, 0.9)
    crop_ratio: tuple[float, float] = (1.0, 1.0)
    jitter: bool = True  # colour jitter (brightness / contrast / saturation / hue below)
    brightness: float = 0.2
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: float = 0.05
    wrist_crop: bool = False  # OpenVLA/Octo crop only third-person views
    # RoboVLMs' CALVIN RandomShiftsAug: pad by this many pixels (edge replicate) at the model
    # resolution and crop back at a random integer offset; 0 = off. Static / third-person views
    # use shift_pad (official cfg `rgb_pad`), the wrist view wrist_shift_pad (`gripper_pad`).
    shift_pad: int = 0
    wrist_shift_pad: int = 0
    shift_draw: str = "per_sample"  # one of SHIFT_DRAWS

    def __post_init__(self):
        if self.shift_draw not in SHIFT_DRAWS:
            raise DataValidationError(
                f"config.data.augment.shift_draw {self.shift_draw!r}: expected one of {SHIFT_DRAWS}"
            )
        for name in ("shift_pad", "wrist_shift_pad"):
            if getattr(self, name) < 0:
                raise DataValidationError(
                    f"config.data.augment.{name} must be >= 0 (0 = off), got {getattr(self, name)}"
                )

    @classmethod
    def oxe(cls) -> AugmentConfig:
        """OpenVLA / RoboVLMs' OXE recipe: random-resized crop (area 0.9, aspect 1) of the
        third-person view + colour jitter (brightness ±0.2, contrast / saturation ×[0.8, 1.2],
        hue ±0.05)."""
        return cls(enabled=True)

    @classmethod
    def calvin(cls) -> AugmentConfig:
        """RoboVLMs' CALVIN recipe (configs `rgb_pad` 10, `gripper_pad` 4, `traj_cons` default
        True): random shifts only — static view padded by 10 px, wrist view by 4 px (edge
        replicate, at the model resolution), a fresh offset in [1, 2·pad]² per frame; no crop, no
        colour jitter."""
        return cls(
            enabled=True,
            crop=False,
            jitter=False,
            shift_pad=10,
            wrist_shift_pad=4,
            shift_draw="robovlms_per_frame",
        )

    def pad_for(self, view: str) -> int:
        """The RandomShiftsAug pad of ``view`` (``"wrist"`` or a third-person view)."""
        return self.wrist_shift_pad if view == "wrist" else self.shift_pad


@dataclasses.dataclass(frozen=True)
class CropBox:
    """Crop in source pixels: (left, top, right, bottom), floats (PIL ``box``)."""

    left: float
    top: float
    right: float
    bottom: float


@dataclasses.dataclass(frozen=True)
class ColorJitter:
    brightness: float = 0.0  # additive, on [0, 1]
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0  # fraction of a turn

    @property
    def identity(self) -> bool:
        return (
            self.brightness == 0.0
            and self.contrast == 1.0
            and self.saturation == 1.0
            and self.hue == 0.0
        )


def sample_crop(rng: np.random.Generator, height: int, width: int, cfg: AugmentConfig) -> CropBox:
    """A random-resized-crop box (area fraction in ``crop_scale``, aspect in ``crop_ratio``)."""
    area = height * width * rng.uniform(*cfg.crop_scale)
    log_r = np.log(cfg.crop_ratio)
    ratio = float(np.exp(rng.uniform(log_r[0], log_r[1])))
    w = min(np.sqrt(area * ratio), width)
    h = min(np.sqrt(area / ratio), height)
    left = rng.uniform(0, width - w)
    top = rng.uniform(0, height - h)
    return CropBox(float(left), float(top), float(left + w), float(top + h))


def sample_shift(rng: np.random.Generator, pad: int) -> tuple[int, int]:
    """(dy, dx) in [0, 2·pad] for :func:`shift_frames`."""
    if pad <= 0:
        return (pad, pad)
    dy, dx = rng.integers(0, 2 * pad + 1, size=2)
    return int(dy), int(dx)


def sample_frame_shifts(
    rng: np.random.Generator, pad: int, num_frames: int, draw: str = "per_sample"
) -> np.ndarray:
    """(T, 2) int64 offsets (dy, dx) of the T frames of one sample for :func:`shift_frames`.

    ``draw`` (one of ``SHIFT_DRAWS``): ``"per_sample"`` repeats one :func:`sample_shift` over the
    T frames; ``"robovlms_per_frame"`` draws each frame's (dy, dx) independently from
    [1, 2·pad] (RoboVLMs' ``RandomShiftsAug.forward_traj``: ``randint(1, 2·pad + 1)`` per frame).
    """
    if draw not in SHIFT_DRAWS:
        raise DataValidationError(f"shift draw {draw!r}: expected one of {SHIFT_DRAWS}")
    if pad <= 0:
        return np.full((num_frames, 2), pad, np.int64)
    if draw == "per_sample":
        return np.tile(np.asarray(sample_shift(rng, pad), np.int64), (num_frames, 1))
    return rng.integers(1, 2 * pad + 1, size=(num_frames, 2)).astype(np.int64)


def shift_frames(frames: np.ndarray, pad: int, shift) -> np.ndarray:
    """Translates (…, H, W, C) frames by (dy − pad, dx − pad) with edge replication.

    Output pixel (y, x) is input pixel (clip(y + dy − pad), clip(x + dx − pad)), i.e. the frame
    is padded by ``pad`` pixels on every side with ``mode="edge"`` (PyTorch ``F.pad(...,
    "replicate")``, what RoboVLMs' ``RandomShiftsAug`` does) and cropped back at (dy, dx).
    ``shift``: (2,) one offset for every frame, or (T, 2) one per frame of (…, T, H, W, C) frames.
    """
    if pad <= 0:
        return frames
    shift = np.asarray(shift, np.int64)
    h, w = frames.shape[-3:-1]
    if shift.ndim == 2:
        if frames.ndim < 4 or shift.shape != (frames.shape[-4], 2):
            raise ValueError(
                f"shift: expected (T, 2) for frames (…, T, H, W, C) = {frames.shape}, "
                f"got {shift.shape}"
            )
        return np.stack(
            [shift_frames(frames[..., t, :, :, :], pad, shift[t]) for t in range(len(shift))],
            axis=-4,
        )
    if shift.shape != (2,) or shift.min() < 0 or shift.max() > 2 * pad:
        raise ValueError(f"shift: expected (dy, dx) in [0, {2 * pad}], got {shift.tolist()}")
    widths = [(0, 0)] * (frames.ndim - 3) + [(pad, pad), (pad, pad), (0, 0)]
    padded = np.pad(frames, widths, mode="edge")
    dy, dx = (int(v) for v in shift)
    return np.ascontiguousarray(padded[..., dy : dy + h, dx : dx + w, :])


def sample_jitter(rng: np.random.Generator, cfg: AugmentConfig) -> ColorJitter:
    return ColorJitter(
        brightness=float(rng.uniform(-cfg.brightness, cfg.brightness)),
        contrast=float(rng.uniform(*cfg.contrast)),
        saturation=float(rng.uniform(*cfg.saturation)),
        hue=float(rng.uniform(-cfg.hue, cfg.hue)),
    )


def esm_square_pad(
    image: Image.Image | np.ndarray, size: int, resample: int = Image.BICUBIC
) -> np.ndarray:
    """The ESM input of the official SimplerEnv path → (size, size, 3) uint8.

    As ``load_and_preprocess_images_square_new`` (official ``vggt/utils/load_fn.py``, called by
    ``eval/simpler/model_wrapper_base.py:preprocess`` with ``target_size=224``): an (H, W, 3)
    frame is pasted onto a black (0, 0, 0) square of side ``max(H, W)`` at
    (left, top) = ((max − W) // 2, (max − H) // 2) — centred, an odd remainder going to the
    right / bottom — then the square is resized to ``size`` × ``size`` with PIL bicubic. The
    official ``ToTensor`` (÷ 255 → [0, 1]) is the model's ``esm_pixels``; the pipeline stays uint8.
    """
    im = image if isinstance(image, Image.Image) else Image.fromarray(np.asarray(image, np.uint8))
    if im.mode != "RGB":
        raise ValueError(f"esm_square_pad: expected an RGB image, got mode {im.mode!r}")
    width, height = im.size
    side = max(width, height)
    square = Image.new("RGB", (side, side), (0, 0, 0))
    square.paste(im, ((side - width) // 2, (side - height) // 2))
    if side != size:
        square = square.resize((size, size), resample)
    return np.asarray(square)


def esm_square_frame(
    im: Image.Image, size: int, box: CropBox | None = None, jitter: ColorJitter | None = None
) -> np.ndarray:
    """:func:`esm_square_pad` of a training frame under the VLM frame's augmentation: the crop
    ``box`` (rounded to whole source pixels) and the colour ``jitter`` are applied before the
    black pad, so the pad stays black as in the official input. → (size, size, 3) uint8."""
    if box is not None:
        im = im.crop(tuple(int(round(v)) for v in (box.left, box.top, box.right, box.bottom)))
    if jitter is not None and not jitter.identity:
        im = Image.fromarray(jitter_pil(im, jitter))
    return esm_square_pad(im, size)


def to_pil(fmt: str, payload: Any, shape: Sequence[int] | None) -> Image.Image:
    if fmt == "raw":
        return Image.fromarray(np.frombuffer(payload, np.uint8).reshape(shape))
    im = Image.open(io.BytesIO(bytes(payload)))
    return im if im.mode == "RGB" else im.convert("RGB")


def resize_frame(
    im: Image.Image,
    size: tuple[int, int],
    box: CropBox | None = None,
    resample: int = Image.BICUBIC,
    jitter: ColorJitter | None = None,
) -> np.ndarray:
    """(Optionally crop,) resize (and colour-jitter) one frame to ``size`` = (H, W) → uint8."""
    h, w = size
    if not (box is None and im.size == (w, h)):
        pil_box = None if box is None else (box.left, box.top, box.right, box.bottom)
        im = im.resize((w, h), resample, box=pil_box)
    if jitter is not None and not jitter.identity:
        return jitter_pil(im, jitter)
    return np.asarray(im)


def resize_depth(
    depth: np.ndarray, size: tuple[int, int], box: CropBox | None = None
) -> np.ndarray:
    """Nearest-neighbour crop/resize of (H, W) depth or mask (no interpolation across edges)."""
    h0, w0 = depth.shape
    h, w = size
    if box is None:
        box = CropBox(0.0, 0.0, float(w0), float(h0))
    ys = box.top + (np.arange(h) + 0.5) * (box.bottom - box.top) / h
    xs = box.left + (np.arange(w) + 0.5) * (box.right - box.left) / w
    yi = np.clip(np.floor(ys).astype(np.int64), 0, h0 - 1)
    xi = np.clip(np.floor(xs).astype(np.int64), 0, w0 - 1)
    return depth[yi[:, None], xi[None, :]]


def adjust_intrinsics(
    k: np.ndarray, src_hw: tuple[int, int], size: tuple[int, int], box: CropBox | None = None
) -> np.ndarray:
    """Pixel intrinsics (…, 3, 3) of the source image → of the cropped + resized image.

    Uses the pixel-centre convention: u' = (u + 0.5 − left)·sx − 0.5.
    """
    h0, w0 = src_hw
    if box is None:
        box = CropBox(0.0, 0.0, float(w0), float(h0))
    sx = size[1] / (box.right - box.left)
    sy = size[0] / (box.bottom - box.top)
    out = np.array(k, np.float32, copy=True)
    out[..., 0, 0] *= sx
    out[..., 0, 1] *= sx
    out[..., 1, 1] *= sy
    out[..., 0, 2] = (k[..., 0, 2] + 0.5 - box.left) * sx - 0.5
    out[..., 1, 2] = (k[..., 1, 2] + 0.5 - box.top) * sy - 0.5
    return out


_GRAY = np.array([0.299, 0.587, 0.114], np.float64)
# RGB ↔ YIQ: hue is a rotation of the (I, Q) chroma plane.
_RGB2YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ2RGB = np.linalg.inv(_RGB2YIQ)


def jitter_affine(jitter: ColorJitter, mean_gray: float) -> tuple[np.ndarray, float]:
    """The colour jitter of one frame as ``y = A·x + b`` on [0, 255] RGB (A (3, 3), b scalar).

    brightness → contrast → saturation → hue, all linear: brightness adds ``255·δ``; contrast
    blends with the frame's mean grey level (after brightness; as ``tf.image.adjust_contrast``);
    saturation blends each pixel with its grey level; hue rotates the YIQ chroma plane by
    ``hue`` turns (a linear stand-in for an HSV hue shift). Saturation and hue keep grey grey,
    so the offset stays a scalar. One clip at the end (no intermediate clipping).
    """
    c, s = jitter.contrast, jitter.saturation
    sat = s * np.eye(3) + (1.0 - s) * np.outer(np.ones(3), _GRAY)
    theta = 2.0 * np.pi * jitter.hue
    rot = np.array(
        [[1, 0, 0], [0, np.cos(theta), -np.sin(theta)], [0, np.sin(theta), np.cos(theta)]]
    )
    hue = _YIQ2RGB @ rot @ _RGB2YIQ
    a = c * (hue @ sat)
    b = 255.0 * jitter.brightness + (1.0 - c) * mean_gray
    return a, float(b)


_LEVELS = np.arange(256, dtype=np.float64)


def mean_gray(frame: np.ndarray | Image.Image) -> float:
    """Mean grey level of an (H, W, 3) uint8 frame, in [0, 255] (exact, from the histogram —
    10× cheaper than a float mean over the pixels)."""
    im = frame if isinstance(frame, Image.Image) else Image.fromarray(frame)
    hist = np.asarray(im.histogram(), np.float64).reshape(3, 256)
    return float((hist @ _LEVELS) @ _GRAY / hist[0].sum())


def jitter_pil(im: Image.Image, jitter: ColorJitter) -> np.ndarray:
    """Colour jitter of one PIL frame in C (``Image.convert`` with an affine colour matrix)."""
    if jitter.identity:
        return np.asarray(im)
    a, b = jitter_affine(jitter, mean_gray(im))
    matrix = tuple(float(v) for row in np.concatenate([a, np.full((3, 1), b)], 1) for v in row)
    return np.asarray(im.convert("RGB", matrix))


def color_jitter(frames: np.ndarray, jitter: ColorJitter) -> np.ndarray:
    """Numpy reference of the same jitter on (…, H, W, 3) uint8 (per-frame contrast mean)."""
    if jitter.identity:
        return frames
    flat = frames.reshape(-1, *frames.shape[-3:])
    out = np.empty_like(flat)
    for i, f in enumerate(flat):
        a, b = jitter_affine(jitter, mean_gray(f))
        y = f.reshape(-1, 3).astype(np.float64) @ a.T + b
        out[i] = np.clip(np.floor(y + 0.5), 0, 255).astype(np.uint8).reshape(f.shape)
    return out.reshape(frames.shape)
