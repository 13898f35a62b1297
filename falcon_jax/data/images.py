"""Decode, crop, resize and colour-augment frames on the host, in numpy / PIL, uint8 out.

Augmentation runs **on the host** in the grain workers (not on device): the pipeline must yield
uint8 (the model normalises on device), and decode + crop + resize is one PIL call per frame, so
the crop costs nothing extra. Parameters are drawn **once per sample** and applied to all T
frames of the window (temporal consistency); the crop box is drawn per view, the colour jitter is
shared across views. Defaults follow OpenVLA / RoboVLMs' OXE recipe: random-resized-crop with
area scale 0.9 (aspect 1), brightness ±0.2, contrast and saturation ×[0.8, 1.2], hue ±0.05.
"""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Sequence
from typing import Any

import numpy as np
from PIL import Image


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Host-side augmentation; ``enabled=False`` gives a plain resize."""

    enabled: bool = False
    crop_scale: tuple[float, float] = (0.9, 0.9)
    crop_ratio: tuple[float, float] = (1.0, 1.0)
    brightness: float = 0.2
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: float = 0.05
    wrist_crop: bool = False  # OpenVLA/Octo crop only third-person views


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
        return (self.brightness == 0.0 and self.contrast == 1.0 and self.saturation == 1.0
                and self.hue == 0.0)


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


def sample_jitter(rng: np.random.Generator, cfg: AugmentConfig) -> ColorJitter:
    return ColorJitter(
        brightness=float(rng.uniform(-cfg.brightness, cfg.brightness)),
        contrast=float(rng.uniform(*cfg.contrast)),
        saturation=float(rng.uniform(*cfg.saturation)),
        hue=float(rng.uniform(-cfg.hue, cfg.hue)),
    )


def to_pil(fmt: str, payload: Any, shape: Sequence[int] | None) -> Image.Image:
    if fmt == "raw":
        return Image.fromarray(np.frombuffer(payload, np.uint8).reshape(shape))
    im = Image.open(io.BytesIO(bytes(payload)))
    return im if im.mode == "RGB" else im.convert("RGB")


def resize_frame(im: Image.Image, size: tuple[int, int], box: CropBox | None = None,
                 resample: int = Image.BICUBIC) -> np.ndarray:
    """(Optionally crop and) resize one frame to ``size`` = (H, W) → uint8 (H, W, 3)."""
    h, w = size
    if box is None and im.size == (w, h):
        return np.asarray(im)
    pil_box = None if box is None else (box.left, box.top, box.right, box.bottom)
    return np.asarray(im.resize((w, h), resample, box=pil_box))


def resize_depth(depth: np.ndarray, size: tuple[int, int], box: CropBox | None = None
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


def adjust_intrinsics(k: np.ndarray, src_hw: tuple[int, int], size: tuple[int, int],
                      box: CropBox | None = None) -> np.ndarray:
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


_GRAY = np.array([0.299, 0.587, 0.114], np.float32)
# RGB ↔ YIQ: hue is a rotation of the (I, Q) chroma plane.
_RGB2YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]],
                    np.float32)
_YIQ2RGB = np.linalg.inv(_RGB2YIQ).astype(np.float32)


def color_jitter(frames: np.ndarray, jitter: ColorJitter) -> np.ndarray:
    """Applies the same brightness → contrast → saturation → hue change to (…, H, W, 3) uint8.

    Contrast blends with the per-frame mean grey level, saturation with the per-pixel grey
    level (as torchvision / tf.image); hue rotates the YIQ chroma plane by ``hue`` turns
    (a linear approximation of an HSV hue shift, exact for grey-preserving rotations).
    """
    if jitter.identity:
        return frames
    x = frames.astype(np.float32) * (1.0 / 255.0)
    if jitter.brightness:
        x = x + jitter.brightness
    if jitter.contrast != 1.0:
        mean = (x @ _GRAY).mean(axis=(-1, -2), keepdims=True)[..., None]
        x = (x - mean) * jitter.contrast + mean
    if jitter.saturation != 1.0:
        gray = (x @ _GRAY)[..., None]
        x = (x - gray) * jitter.saturation + gray
    if jitter.hue:
        theta = 2.0 * np.pi * jitter.hue
        c, s = np.cos(theta), np.sin(theta)
        rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]], np.float32)
        m = (_YIQ2RGB @ rot @ _RGB2YIQ).T
        x = x @ m
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
