"""ESM losses against hand-computed values on tiny inputs."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax.models.esm import depth_to_world_points
from falcon_jax.models.esm_losses import (
    camera_loss,
    esm_loss,
    fix_inf_nan,
    gradient_loss,
    normal_loss,
    normalize_ground_truth,
    quantile_filtered_mean,
)
from falcon_jax.models.esm_losses import depth_loss as _depth_loss

depth_loss = jax.jit(_depth_loss)  # one compile instead of op-by-op dispatch


def test_fix_inf_nan():
    x = jnp.array([np.nan, np.inf, -np.inf, 150.0, -150.0, 3.0])
    np.testing.assert_array_equal(np.asarray(fix_inf_nan(x)), [0, 0, 0, 100, -100, 3])


def test_quantile_filter_hand_values():
    # ≤ 1000 valid values: plain mean (invalid entries ignored, whatever their value).
    v = jnp.array([1.0, 2.0, 3.0, 1e6])
    assert float(quantile_filtered_mean(v, jnp.array([True, True, True, False]))) == pytest.approx(
        2.0
    )
    # 3000 values 0.00 … 29.99: k = round(0.98 · 2999) = 2939 → keep the 2939 values < 29.39.
    v = jnp.arange(3000.0) / 100
    assert float(quantile_filtered_mean(v, jnp.ones(3000, bool))) == pytest.approx(
        2938 / 2 / 100, rel=1e-6
    )
    # 2000 values 0 … 199.9: clamped at 100, threshold 100, only 1000 survive (not > 1000) → all, clamped.
    v = jnp.arange(2000.0) / 10
    assert float(quantile_filtered_mean(v, jnp.ones(2000, bool))) == pytest.approx(
        (49.95 * 1000 + 100 * 1000) / 2000
    )
    # Banker's rounding of the rank: q·(n−1) = 2.5 → 2 (half-up would give 3 and mean 1.0).
    v = jnp.arange(6.0)
    assert float(
        quantile_filtered_mean(v, jnp.ones(6, bool), 0.5, min_elements=2)
    ) == pytest.approx(2.5)
    assert float(
        quantile_filtered_mean(v, jnp.ones(6, bool), 0.7, min_elements=2)
    ) == pytest.approx(1.5)


def test_gradient_loss_hand_values():
    pred = jnp.array([[0.0, 1.0, 3.0], [2.0, 2.0, 2.0]])[None, :, :, None]
    gt = jnp.zeros_like(pred)
    full = jnp.ones((1, 2, 3), bool)
    # |Δx|: 1 + 2 + 0 + 0, |Δy|: 2 + 1 + 1 → 7 over 6 valid pixels.
    assert float(gradient_loss(pred, gt, full)) == pytest.approx(7 / 6)
    holed = full.at[0, 0, 2].set(False)
    # Masked error [[0, 1, 0], [2, 2, 2]]: Δx pairs touching the hole drop out → 1; Δy: 2 + 1 → 4 / 5.
    assert float(gradient_loss(pred, gt, holed)) == pytest.approx(4 / 5)


def test_normal_loss_tilted_plane():
    u, v = np.meshgrid(np.arange(5.0), np.arange(5.0), indexing="xy")
    flat = np.stack([u, v, np.zeros_like(u)], -1)[None]
    tilted = np.stack([u, v, u], -1)[None]
    mask = jnp.ones((1, 5, 5), bool)
    assert float(normal_loss(jnp.asarray(flat), jnp.asarray(flat), mask)) == pytest.approx(
        0.0, abs=1e-6
    )
    assert float(normal_loss(jnp.asarray(flat), jnp.asarray(tilted), mask)) == pytest.approx(
        1 - 1 / math.sqrt(2), rel=1e-5
    )
    few = jnp.zeros((1, 5, 5), bool).at[0, :2, :2].set(True)  # < 10 valid normals → 0
    assert float(normal_loss(jnp.asarray(flat), jnp.asarray(tilted), few)) == 0.0


def test_camera_loss_hand_values():
    gt = jnp.zeros((2, 3, 9))
    stages = jnp.stack([jnp.ones((2, 3, 9)) * 1.0] * 4)
    stages = stages.at[:, 1].set(1e4)  # sequence 1 is invalid: its error must not count
    out = camera_loss(stages, gt, jnp.array([True, False]))
    w = (0.6**3 + 0.6**2 + 0.6 + 1) / 4  # = 0.544
    assert float(out["loss_T"]) == pytest.approx(w)
    assert float(out["loss_R"]) == pytest.approx(w)
    assert float(out["loss_FL"]) == pytest.approx(w)
    assert float(out["loss_camera"]) == pytest.approx(2.5 * w)
    # Translation errors are clamped at 100; the last stage has weight 1, the first 0.216.
    big = jnp.zeros((4, 1, 1, 9)).at[0, ..., :3].set(500.0)
    assert float(
        camera_loss(big, jnp.zeros((1, 1, 9)), jnp.array([True]))["loss_T"]
    ) == pytest.approx(0.216 * 100 / 4)
    assert float(camera_loss(stages, gt, jnp.array([False, False]))["loss_camera"]) == 0.0


def test_depth_loss_hand_values():
    gt = jnp.full((1, 2, 10, 10), 2.0)
    pred = (gt + 0.5)[..., None]
    conf = jnp.full((1, 2, 10, 10), 2.0)
    mask = jnp.ones((1, 2, 10, 10), bool)
    out = depth_loss(pred, conf, gt, mask)
    assert float(out["loss_reg_depth"]) == pytest.approx(0.5)
    assert float(out["loss_conf_depth"]) == pytest.approx(0.5 * 2 - 0.2 * math.log(2), rel=1e-6)
    assert float(out["loss_grad_depth"]) == pytest.approx(
        0.0, abs=1e-7
    )  # a constant offset has no gradient
    # NaN ground truth outside the mask does not leak in.
    nan_gt = gt.at[0, 1, 0, 0].set(jnp.nan)
    hole = mask.at[0, 1, 0, 0].set(False)
    out = depth_loss(pred, conf, nan_gt, hole)
    assert all(np.isfinite(float(v)) for v in out.values())
    assert float(out["loss_reg_depth"]) == pytest.approx(0.5)
    # Fewer than 100 valid pixels: every term is 0.
    tiny = jnp.zeros_like(mask).at[0, 0, :5, :5].set(True)
    assert all(float(v) == 0.0 for v in depth_loss(pred, conf, gt, tiny).values())


def test_normalize_ground_truth_hand_values():
    ext = np.zeros((1, 2, 3, 4), np.float32)
    ext[0, :, :, :3] = np.eye(3)
    ext[0, 0, :, 3] = [0, 0, 1]
    ext[0, 1, :, 3] = [1, 0, 1]
    points = np.zeros((1, 2, 2, 2, 3), np.float32)
    points[..., 2] = 2.0  # every world point at (0, 0, 2) → (0, 0, 3) in camera 0
    mask = jnp.ones((1, 2, 2, 2), bool)
    depth = jnp.full((1, 2, 2, 2), 3.0)
    gt = normalize_ground_truth(jnp.asarray(ext), depth, mask, world_points=jnp.asarray(points))
    scale = 3 * 8 / (8 + 1e-3)
    assert float(gt["scale"][0]) == pytest.approx(scale)
    np.testing.assert_allclose(np.asarray(gt["world_points"])[..., 2], 3 / scale, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(gt["extrinsics"])[0, 0], np.eye(3, 4), atol=1e-7)
    np.testing.assert_allclose(
        np.asarray(gt["extrinsics"])[0, 1, :, 3], [1 / scale, 0, 0], rtol=1e-6
    )
    np.testing.assert_allclose(np.asarray(gt["depth"]), 3 / scale, rtol=1e-6)


def test_depth_unprojection():
    k = np.array([[[[10.0, 0, 1.0], [0, 20.0, 0.5], [0, 0, 1]]]], np.float32)
    ext = np.zeros((1, 1, 3, 4), np.float32)
    ext[0, 0, :, :3] = np.eye(3)
    ext[0, 0, :, 3] = [0, 0, -1]  # world→camera shifts z by −1, so world z = camera z + 1
    depth = jnp.full((1, 1, 2, 3), 4.0)
    pts = np.asarray(depth_to_world_points(depth, jnp.asarray(k), jnp.asarray(ext)))
    np.testing.assert_allclose(
        pts[0, 0, 1, 2], [(2 - 1.0) / 10 * 4, (1 - 0.5) / 20 * 4, 5.0], rtol=1e-6
    )


def test_esm_loss_total_uses_vggt_weights():
    b, s, h, w = 1, 2, 12, 12
    ext = np.tile(np.eye(3, 4, dtype=np.float32), (b, s, 1, 1))
    ext[0, 1, :, 3] = [0.5, 0, 0]
    intr = np.tile(np.array([[10.0, 0, 6], [0, 10.0, 6], [0, 0, 1]], np.float32), (b, s, 1, 1))
    batch = dict(
        extrinsics=jnp.asarray(ext),
        intrinsics=jnp.asarray(intr),
        depth=jnp.full((b, s, h, w), 2.0),
        point_mask=jnp.ones((b, s, h, w), bool),
    )
    preds = dict(
        pose_enc_iters=jnp.zeros((4, b, s, 9)),
        depth=jnp.ones((b, s, h, w, 1)),
        depth_conf=jnp.full((b, s, h, w), 1.5),
    )
    out = jax.jit(esm_loss)(preds, batch)
    expected = (
        5.0 * out["loss_camera"]
        + out["loss_conf_depth"]
        + out["loss_reg_depth"]
        + out["loss_grad_depth"]
    )
    assert float(out["objective"]) == pytest.approx(float(expected))
    assert float(out["loss_camera"]) > 0 and "loss_conf_point" not in out


def test_dense_loss_gradients_stay_finite_at_zero_error_and_overflow():
    """Masked pixels where prediction == target, and exploding depth logits, must not give NaN
    gradients (sqrt'(0) = inf and exp overflow would, through the NaN guards, as 0 · inf)."""
    import jax

    from falcon_jax.models.esm.dpt_head import safe_exp
    from falcon_jax.models.esm_losses import depth_loss

    gt = jnp.ones((1, 1, 12, 12)) * 2.0
    mask = jnp.ones((1, 1, 12, 12), bool).at[0, 0, :3].set(False)

    def loss(logits):
        pred = safe_exp(logits)[..., None]
        out = depth_loss(pred, 1.0 + safe_exp(logits * 0.0), gt, mask)
        return out["loss_conf_depth"] + out["loss_reg_depth"] + out["loss_grad_depth"]

    logits = jnp.full((1, 1, 12, 12), jnp.log(2.0))  # prediction == target everywhere
    logits = logits.at[0, 0, 0, 0].set(500.0)  # and one exploding logit (masked pixel)
    g = jax.grad(loss)(logits)
    assert bool(jnp.all(jnp.isfinite(g)))
    assert bool(jnp.isfinite(loss(logits)))


# ----------------------------------------------------------------------------- quality metrics
def test_depth_metrics_by_hand():
    from falcon_jax.models import esm_metrics

    gt = jnp.array([[1.0, 2.0, 4.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    pred = jnp.array([[1.2, 1.0, 4.0, 5.0], [-1.0, 1.24, 0.8, 9.0]])
    valid = jnp.array([[True, True, True, True], [True, True, True, False]])
    sums = esm_metrics.depth_error_sums(pred, gt, valid)
    # counted: gt > 0 and valid -> 6 pixels (gt 0 and the invalid one drop out)
    # |p - g| / g: 0.2, 0.5, 0, 2.0, 0.24, 0.2 -> 3.14
    # max(p/g, g/p) < 1.25: 1.2 yes, 2.0 no, 1.0 yes, negative no, 1.24 yes, 1.25 no -> 3
    assert float(sums["pixels"]) == 6
    assert float(sums["abs_rel"]) == pytest.approx(3.14, rel=1e-6)
    assert float(sums["delta"]) == 3
    fov_pose = (
        jnp.zeros((1, 2, 9)).at[..., 7].set(math.radians(60)).at[..., 8].set(math.radians(90))
    )
    f = 10.0 / math.tan(math.radians(30))  # H = 20 -> a true vertical FoV of 60 degrees
    k = jnp.array([[f, 0, 10], [0, f, 10], [0, 0, 1]], jnp.float32)[None, None].repeat(2, 1)
    fov = esm_metrics.fov_error_sums(fov_pose, k, (20, 20), jnp.array([[True, False]]))
    # fov_w is 60 degrees too (W = H, f_x = f_y): errors 0 and 30 degrees -> mean 15, one frame
    assert float(fov["frames"]) == 1 and float(fov["fov_deg"]) == pytest.approx(15.0, rel=1e-5)
    done = esm_metrics.finish(
        {**{k: float(v) for k, v in sums.items()}, "fov_deg": 15.0, "frames": 1}
    )
    assert done["abs_rel"] == pytest.approx(3.14 / 6) and done["delta_1_25"] == 0.5
    with pytest.raises(ValueError, match="no valid depth pixels"):
        esm_metrics.finish(
            {"abs_rel": 0.0, "delta": 0.0, "pixels": 0.0, "fov_deg": 0.0, "frames": 1}
        )
