"""Streaming statistics (exact and sketch), normalise / unnormalise (numpy and jnp), transforms."""

from __future__ import annotations

import numpy as np
import pytest

from falcon_jax.data import normalize_actions, unnormalize_actions
from falcon_jax.data.stats import RunningStats, fixed_bounds_statistics
from falcon_jax.data.transforms import binarize_gripper, quat_to_euler, rel2abs_gripper


def _stats_of(x):
    s = RunningStats(x.shape[1])
    for chunk in np.array_split(x, 7):
        s.update(chunk)
    return s.result([True] * (x.shape[1] - 1) + [False])


def test_exact_statistics_match_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1000, 4)) * [1, 10, 0.1, 3] + [0, 5, -1, 2]
    r = _stats_of(x)
    np.testing.assert_allclose(r["mean"], x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(r["std"], x.std(0), rtol=1e-10)
    np.testing.assert_allclose(r["q01"], np.quantile(x, 0.01, 0), rtol=1e-12)
    np.testing.assert_allclose(r["q99"], np.quantile(x, 0.99, 0), rtol=1e-12)
    np.testing.assert_array_equal(r["min"], x.min(0))
    assert r["count"] == 1000 and r["exact_quantiles"]


def test_histogram_sketch_quantiles_within_documented_bound():
    rng = np.random.default_rng(1)
    # the range grows over the stream (first chunk narrow) to exercise the bin doubling
    chunks = [rng.normal(size=(2000, 3)) * s for s in (0.1, 1.0, 5.0, 1.0)]
    x = np.concatenate(chunks)
    s = RunningStats(3, exact_limit=1000, bins=1024)
    for c in chunks:
        s.update(c)
    r = s.result()
    assert not r["exact_quantiles"]
    bound = 2 * (x.max(0) - x.min(0)) / 1024
    for q, key in ((0.01, "q01"), (0.99, "q99")):
        err = np.abs(np.asarray(r[key]) - np.quantile(x, q, 0))
        assert np.all(err <= bound), (key, err, bound)
    np.testing.assert_allclose(r["mean"], x.mean(0), rtol=1e-9, atol=1e-12)


def test_normalize_unnormalize_round_trip_with_mask_and_degenerate_dim():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(200, 7)).astype(np.float32)
    x[:, 3] = 0.7  # degenerate
    x[:, 6] = rng.integers(0, 2, 200)
    stats = {"action": _stats_of(x)}
    y = normalize_actions(x, stats)
    assert np.all(np.isfinite(y)) and np.all(np.abs(y[:, :6]) <= 1)
    np.testing.assert_array_equal(y[:, 3], 0.0)
    np.testing.assert_array_equal(y[:, 6], x[:, 6])  # gripper untouched (mask)
    back = unnormalize_actions(y, stats)
    lo, hi = np.asarray(stats["action"]["q01"]), np.asarray(stats["action"]["q99"])
    inside = np.all((x >= lo) & (x <= hi), axis=1)
    np.testing.assert_allclose(back[inside], x[inside], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(back[:, 3], 0.7, rtol=1e-6)
    # an explicit mask overrides the stored one
    y_all = normalize_actions(x, stats, mask=[True] * 7)
    assert not np.array_equal(y_all[:, 6], x[:, 6])


def test_normalisation_is_jnp_friendly_and_jittable():
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(3)
    x = rng.normal(size=(16, 7)).astype(np.float32)
    stats = {"action": _stats_of(x)}
    want = normalize_actions(x, stats)
    got = jax.jit(lambda a: normalize_actions(a, stats))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6, atol=1e-6)
    back = jax.jit(lambda a: unnormalize_actions(a, stats))(got)
    np.testing.assert_allclose(
        np.asarray(back), unnormalize_actions(want, stats), rtol=1e-6, atol=1e-6
    )
    for mode in ("normal", "bounds"):
        y = normalize_actions(x, stats, mode=mode)
        np.testing.assert_allclose(
            unnormalize_actions(y, stats, mode=mode)[:, :6], x[:, :6], rtol=1e-5, atol=1e-5
        )


def test_fixed_bounds_match_robovlms_norm_action():
    stats = fixed_bounds_statistics(-0.65, 0.65)
    a = np.array([[0.65, -0.65, 0.0, 0.325, 1.0, -2.0, 1.0]], np.float32)
    y = normalize_actions(a, stats)
    np.testing.assert_allclose(y, [[1.0, -1.0, 0.0, 0.5, 1.0, -1.0, 1.0]], atol=1e-6)
    # RoboVLMs un-normalisation: a = 0.5 (y + 1)(max − min) + min
    np.testing.assert_allclose(
        unnormalize_actions(y, stats)[0, :4], [0.65, -0.65, 0, 0.325], atol=1e-6
    )


def test_gripper_rules_and_quaternions():
    np.testing.assert_array_equal(rel2abs_gripper(np.array([0, 1, 0, -1, 0.0])), [1, 0, 0, 1, 1])
    np.testing.assert_array_equal(rel2abs_gripper(np.array([0, -1, 0, 0.0])), [0, 1, 1, 1])
    np.testing.assert_array_equal(rel2abs_gripper(np.zeros(3)), [1, 1, 1])
    np.testing.assert_array_equal(
        binarize_gripper(np.array([1, 0.6, 0.3, 0, 0.5, 1.0])), [1, 0, 0, 0, 1, 1]
    )
    # trailing in-between chunk keeps the raw last value (as upstream)
    np.testing.assert_allclose(binarize_gripper(np.array([0.0, 0.4, 0.4])), [0, 0.4, 0.4])
    # quaternion (x, y, z, w) of R = Rz(0.3)·Ry(−0.2)·Rx(0.1) → (0.1, −0.2, 0.3)
    r, p, y = 0.1, -0.2, 0.3
    cr, sr, cp, sp, cy, sy = (
        np.cos(r / 2),
        np.sin(r / 2),
        np.cos(p / 2),
        np.sin(p / 2),
        np.cos(y / 2),
        np.sin(y / 2),
    )
    q = np.array(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ]
    )
    np.testing.assert_allclose(quat_to_euler(q[None]), [[r, p, y]], atol=1e-6)


def test_unknown_normalisation_mode_is_rejected():
    from falcon_jax.data import DataValidationError

    with pytest.raises(DataValidationError, match="normalization 'zscore' unknown"):
        normalize_actions(np.zeros((1, 7)), fixed_bounds_statistics(-1, 1), mode="zscore")
