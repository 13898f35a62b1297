"""Host-side image ops: colour jitter (C path vs numpy reference, semantics), crop/resize,
depth and intrinsics under a crop, RandomShiftsAug (hand-computed), the ESM pad-to-square."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from falcon_jax.data import images as I
from falcon_jax.data.errors import DataValidationError


def test_pil_jitter_matches_numpy_reference():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (20, 24, 3), dtype=np.uint8)
    for j in (I.ColorJitter(0.1, 1.1, 0.9, 0.03), I.ColorJitter(-0.2, 0.8, 1.2, -0.05)):
        fast = I.jitter_pil(Image.fromarray(frame), j)
        ref = I.color_jitter(frame[None], j)[0]
        assert np.abs(fast.astype(int) - ref).max() <= 1


def test_jitter_semantics():
    grey = np.full((4, 4, 3), 100, np.uint8)
    out = I.color_jitter(grey[None], I.ColorJitter(brightness=0.2))[0]
    np.testing.assert_array_equal(out, 151)  # +0.2 · 255
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    desat = I.color_jitter(img[None], I.ColorJitter(saturation=0.0))[0].astype(int)
    assert np.abs(desat - desat[..., :1]).max() <= 1  # grey: R = G = B
    flat = I.color_jitter(img[None], I.ColorJitter(contrast=0.0))[0]
    assert np.ptp(flat) <= 1  # every pixel at the mean grey level
    np.testing.assert_array_equal(I.color_jitter(img[None], I.ColorJitter())[0], img)
    hue = I.color_jitter(grey[None], I.ColorJitter(hue=0.25))[0].astype(int)
    assert np.abs(hue - 100).max() <= 1  # hue rotation keeps grey grey


def test_crop_resize_depth_and_intrinsics_agree():
    h, w = 40, 60
    # a pinhole camera: pixel centre (u, v) of ray direction (x, y, 1)
    k = np.array([[50.0, 0, 29.5], [0, 50.0, 19.5], [0, 0, 1]], np.float32)
    box = I.CropBox(10.0, 5.0, 40.0, 35.0)
    k2 = I.adjust_intrinsics(k, (h, w), (15, 15), box)
    # the source pixel centre (25, 20) lands at ((25 + .5 − 10)·0.5 − .5, (20 + .5 − 5)·.5 − .5)
    ray = np.linalg.inv(k) @ np.array([25.0, 20.0, 1.0])
    uv = k2 @ ray
    np.testing.assert_allclose(uv[:2] / uv[2], [7.25, 7.25], atol=1e-5)
    depth = np.arange(h * w, dtype=np.float32).reshape(h, w)
    d2 = I.resize_depth(depth, (15, 15), box)
    assert d2.shape == (15, 15)
    # output pixel centre (0.5, 0.5) ↔ source point (11.0, 6.0): a source value, no blending
    np.testing.assert_array_equal(d2[0, 0], depth[6, 11])
    np.testing.assert_array_equal(d2[14, 14], depth[34, 39])
    img = np.zeros((h, w, 3), np.uint8)
    img[5:35, 10:40] = 200
    out = I.resize_frame(Image.fromarray(img), (15, 15), box)
    # the box selects that region (bicubic support reaches 2 source pixels past the border)
    np.testing.assert_array_equal(out[2:-2, 2:-2], 200)
    assert out[0, 0, 0] < 200


def test_random_shift_translates_with_edge_replication():
    frames = np.arange(2 * 5 * 6 * 1, dtype=np.uint8).reshape(2, 5, 6, 1)
    out = I.shift_frames(frames, 2, (0, 4))  # up 2 rows (replicated), left 2 columns
    assert out.shape == frames.shape
    np.testing.assert_array_equal(out[:, 2:, :4], frames[:, :3, 2:])
    np.testing.assert_array_equal(out[:, 0], out[:, 2])  # replicated top edge
    np.testing.assert_array_equal(I.shift_frames(frames, 2, (2, 2)), frames)  # zero offset
    rng = np.random.default_rng(0)
    shifts = {I.sample_shift(rng, 1) for _ in range(100)}
    assert shifts == {(a, b) for a in range(3) for b in range(3)}


# 4×4 single-channel frame, value 10·row + col.
SHIFT_FRAME = np.array(
    [[0, 1, 2, 3], [10, 11, 12, 13], [20, 21, 22, 23], [30, 31, 32, 33]], np.uint8
)[..., None]


def test_random_shift_hand_computed_with_replicate_padding():
    # pad 2, offset (dy, dx) = (0, 3): output (y, x) = input (clip(y − 2), clip(x + 1))
    np.testing.assert_array_equal(
        I.shift_frames(SHIFT_FRAME, 2, (0, 3))[..., 0],
        [[1, 2, 3, 3], [1, 2, 3, 3], [1, 2, 3, 3], [11, 12, 13, 13]],
    )
    # pad 2, offset (4, 1): output (y, x) = input (clip(y + 2), clip(x − 1))
    np.testing.assert_array_equal(
        I.shift_frames(SHIFT_FRAME, 2, (4, 1))[..., 0],
        [[20, 20, 21, 22], [30, 30, 31, 32], [30, 30, 31, 32], [30, 30, 31, 32]],
    )
    # one offset per frame of a (T, H, W, C) stack
    stack = np.stack([SHIFT_FRAME, SHIFT_FRAME])
    per_frame = I.shift_frames(stack, 2, np.array([[0, 3], [4, 1]]))
    np.testing.assert_array_equal(per_frame[0], I.shift_frames(SHIFT_FRAME, 2, (0, 3)))
    np.testing.assert_array_equal(per_frame[1], I.shift_frames(SHIFT_FRAME, 2, (4, 1)))
    # the pad is PyTorch's "replicate" (what RoboVLMs' RandomShiftsAug uses), not zeros
    import torch
    import torch.nn.functional as F

    replicate = F.pad(
        torch.tensor(SHIFT_FRAME[None, None, ..., 0], dtype=torch.float32),
        (2, 2, 2, 2),
        "replicate",
    )[0, 0].numpy()
    np.testing.assert_array_equal(
        I.shift_frames(SHIFT_FRAME, 2, (0, 3))[..., 0], replicate[0:4, 3:7]
    )
    with pytest.raises(ValueError, match=r"shift: expected \(dy, dx\) in \[0, 4\], got \[5, 0\]"):
        I.shift_frames(SHIFT_FRAME, 2, (5, 0))
    with pytest.raises(ValueError, match=r"shift: expected \(T, 2\)"):
        I.shift_frames(stack, 2, np.zeros((3, 2), int))


def test_shift_draws():
    rng = np.random.default_rng(0)
    per_frame = np.stack(
        [I.sample_frame_shifts(rng, 2, 3, "robovlms_per_frame") for _ in range(300)]
    )
    assert per_frame.shape == (300, 3, 2)
    assert set(per_frame.ravel().tolist()) == {1, 2, 3, 4}  # randint(1, 2·pad + 1): never 0
    assert (per_frame[:, 0] != per_frame[:, 1]).any(axis=-1).mean() > 0.5  # frames independent
    per_sample = np.stack([I.sample_frame_shifts(rng, 2, 3, "per_sample") for _ in range(300)])
    assert (per_sample == per_sample[:, :1]).all()  # one offset for the whole window
    assert set(per_sample.ravel().tolist()) == {0, 1, 2, 3, 4}
    with pytest.raises(DataValidationError, match="shift draw 'sideways'"):
        I.sample_frame_shifts(rng, 2, 3, "sideways")


def test_named_augmentation_recipes():
    calvin = I.AugmentConfig.calvin()
    assert (calvin.enabled, calvin.crop, calvin.jitter) == (True, False, False)
    assert (calvin.pad_for("primary"), calvin.pad_for("wrist")) == (10, 4)
    assert calvin.shift_draw == "robovlms_per_frame"
    oxe = I.AugmentConfig.oxe()
    assert (oxe.enabled, oxe.crop, oxe.jitter, oxe.pad_for("primary")) == (True, True, True, 0)
    assert oxe.crop_scale == (0.9, 0.9) and oxe.brightness == 0.2 and oxe.hue == 0.05
    with pytest.raises(DataValidationError, match=r"augment.shift_draw 'x': expected one of"):
        I.AugmentConfig(shift_draw="x")
    with pytest.raises(DataValidationError, match=r"augment.wrist_shift_pad must be >= 0"):
        I.AugmentConfig(wrist_shift_pad=-1)


def test_esm_square_pad_centres_with_black_and_odd_remainder_right():
    # W 3, H 6 → a 6×6 black square, the frame at left = (6 − 3) // 2 = 1: columns 1..3 image,
    # column 0 and columns 4..5 black; size 6 = no resize.
    frame = (10 * np.arange(6)[:, None] + np.arange(3)[None, :] + 1).astype(np.uint8)
    out = I.esm_square_pad(np.repeat(frame[..., None], 3, -1), 6)
    assert out.shape == (6, 6, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(
        out[..., 0],
        [
            [0, 1, 2, 3, 0, 0],
            [0, 11, 12, 13, 0, 0],
            [0, 21, 22, 23, 0, 0],
            [0, 31, 32, 33, 0, 0],
            [0, 41, 42, 43, 0, 0],
            [0, 51, 52, 53, 0, 0],
        ],
    )


def test_esm_square_pad_of_a_640x512_frame():
    # 640 wide × 512 high, one colour per quadrant (boundaries at x = 320, y = 256).
    h, w = 512, 640
    frame = np.empty((h, w, 3), np.uint8)
    colours = {"tl": (200, 10, 10), "tr": (10, 200, 10), "bl": (10, 10, 200), "br": (120, 90, 60)}
    frame[:256, :320], frame[:256, 320:] = colours["tl"], colours["tr"]
    frame[256:, :320], frame[256:, 320:] = colours["bl"], colours["br"]
    out = I.esm_square_pad(frame, 224)
    # reference: 640×640 black canvas, frame at top = (640 − 512) // 2 = 64, PIL bicubic → 224²
    canvas = np.zeros((640, 640, 3), np.uint8)
    canvas[64:576] = frame
    ref = np.asarray(Image.fromarray(canvas).resize((224, 224), Image.BICUBIC))
    np.testing.assert_array_equal(out, ref)
    # hand-checked pixels: scale 224 / 640 = 0.35, so the frame spans output rows 22.4 .. 201.6;
    # bicubic support is 2 / 0.35 ≈ 5.7 source px, so rows 0..18 and 205..223 are pure pad (0).
    assert (out[:19] == 0).all() and (out[205:] == 0).all()
    # quadrant centres: the split at source y = 320 (square) / x = 320 → output 112
    for (y, x), name in {
        (60, 50): "tl",
        (60, 170): "tr",
        (170, 50): "bl",
        (170, 170): "br",
    }.items():
        assert np.abs(out[y, x].astype(int) - colours[name]).max() <= 1, (y, x, name)
    # the stretched VLM image has no pad: its row 10 is the top-left colour
    stretched = I.resize_frame(Image.fromarray(frame), (224, 224))
    assert np.abs(stretched[10, 50].astype(int) - colours["tl"]).max() <= 1
