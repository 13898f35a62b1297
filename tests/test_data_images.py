"""Host-side image ops: colour jitter (C path vs numpy reference, semantics), crop/resize,
depth and intrinsics under a crop."""

from __future__ import annotations

import numpy as np
from PIL import Image

from falcon_jax.data import images as I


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
