"""VGGT-style training losses of the ESM (camera, depth, point), as pure ``jnp`` functions.

Follows the VGGT training code (``training/loss.py``, ``train_utils/normalization.py`` at upstream
44b3afb, see ``shared/reference/vggt.md`` §6), which FALCON's ESM pre-training builds on (the FALCON
release ships no ESM losses). Shapes are static: boolean masks select elements instead of gathers,
so everything jits; the results equal the reference's dynamic-shape computation.

Differences, all deliberate: the 98 % quantile is exact also above 10⁸ elements (the reference
then estimates it on a random 10⁶ subsample); masks of padding frames can be passed explicitly.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from falcon_jax.models.esm.geometry import (
    closed_form_inverse_se3,
    depth_to_world_points,
    extrinsics_to_pose_encoding,
    homogeneous,
)

_HI = jax.lax.Precision.HIGHEST
HARD_MAX = 100.0


def fix_inf_nan(x: jax.Array, hard_max: float | None = HARD_MAX) -> jax.Array:
    """NaN / ±Inf → 0, then clamp to [−hard_max, hard_max] (reference ``check_and_fix_inf_nan``)."""
    x = jnp.where(jnp.isfinite(x), x, 0.0)
    return x if hard_max is None else jnp.clip(x, -hard_max, hard_max)


def _safe_norm(x: jax.Array) -> jax.Array:
    """‖x‖ over the last axis with a finite gradient at 0 (sqrt's derivative is infinite there;
    masked-out pixels where prediction == target would otherwise turn 0 · inf into NaN)."""
    sq = jnp.sum(x * x, axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    m = jnp.broadcast_to(mask, x.shape).astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


# ----------------------------------------------------------------------------- ground truth


def normalize_ground_truth(
    extrinsics: jax.Array,
    depth: jax.Array,
    point_mask: jax.Array,
    *,
    intrinsics: jax.Array | None = None,
    world_points: jax.Array | None = None,
) -> dict:
    """Re-expresses the ground truth in the first camera's frame and unit scale (VGGT §6.1).

    Args:
      extrinsics: (B, S, 3, 4) world→camera.
      depth: (B, S, H, W) depth.
      point_mask: (B, S, H, W) bool valid pixels.
      intrinsics: (B, S, 3, 3), needed when ``world_points`` is None (they are unprojected from depth).
      world_points: (B, S, H, W, 3) world points, optional.

    Returns:
      dict with ``extrinsics`` (E·E₀⁻¹, translations / scale), ``depth`` / scale, ``world_points``
      in frame-0 camera coordinates / scale, and ``scale`` (B,) = mean distance of the valid points
      to the first camera centre (Σ‖p'‖·m / (Σm + 1e-3), clamped to [1e-6, 1e6]).
    """
    if world_points is None:
        if intrinsics is None:
            raise ValueError(
                "normalize_ground_truth: pass intrinsics (to unproject depth) or world_points"
            )
        world_points = depth_to_world_points(depth, intrinsics, extrinsics)
    rel = jnp.matmul(
        homogeneous(extrinsics), closed_form_inverse_se3(extrinsics[:, :1]), precision=_HI
    )[:, :, :3]
    r0 = extrinsics[:, 0, :, :3]
    t0 = extrinsics[:, 0, :, 3]
    pts = (
        jnp.einsum("bshwj,bij->bshwi", world_points, r0, precision=_HI) + t0[:, None, None, None, :]
    )
    m = point_mask.astype(pts.dtype)
    dist = jnp.linalg.norm(pts, axis=-1)
    scale = jnp.clip((dist * m).sum(axis=(1, 2, 3)) / (m.sum(axis=(1, 2, 3)) + 1e-3), 1e-6, 1e6)
    rel = rel.at[..., 3].set(rel[..., 3] / scale[:, None, None])
    return {
        "extrinsics": fix_inf_nan(rel, None),
        "depth": fix_inf_nan(depth / scale[:, None, None, None], None),
        "world_points": fix_inf_nan(pts / scale[:, None, None, None, None], None),
        "scale": scale,
    }


# ----------------------------------------------------------------------------- camera


def camera_loss(
    pose_enc_iters: jax.Array,
    gt_pose_encoding: jax.Array,
    sequence_mask: jax.Array,
    *,
    frame_mask: jax.Array | None = None,
    gamma: float = 0.6,
    weight_trans: float = 1.0,
    weight_rot: float = 1.0,
    weight_focal: float = 0.5,
) -> dict:
    """L1 camera loss over the refinement stages (VGGT ``compute_camera_loss``).

    Args:
      pose_enc_iters: (N, B, S, 9) predicted (activated) encodings of the N refinement stages.
      gt_pose_encoding: (B, S, 9) ground-truth encodings (normalised extrinsics, see above).
      sequence_mask: (B,) bool: sequences that take part (reference: > 100 valid pixels in frame 0).
      frame_mask: optional (B, S) bool of real (non-padding) frames.

    Returns:
      dict ``loss_camera`` = L_T·w_T + L_R·w_R + L_FL·w_FL and the three parts; each part is
      Σₙ γ^(N−1−n)·mean|Δ| / N, the mean over valid sequences, frames and components, |ΔT| ≤ 100.
      All zero when no sequence is valid.
    """
    n = pose_enc_iters.shape[0]
    valid = sequence_mask[:, None]
    if frame_mask is not None:
        valid = valid & frame_mask
    valid = valid[..., None]
    totals = {"loss_T": 0.0, "loss_R": 0.0, "loss_FL": 0.0}
    for i in range(n):
        w = gamma ** (n - 1 - i)
        diff = fix_inf_nan(jnp.abs(pose_enc_iters[i] - gt_pose_encoding))
        totals["loss_T"] = totals["loss_T"] + w * _masked_mean(
            jnp.minimum(diff[..., :3], HARD_MAX), valid
        )
        totals["loss_R"] = totals["loss_R"] + w * _masked_mean(diff[..., 3:7], valid)
        totals["loss_FL"] = totals["loss_FL"] + w * _masked_mean(diff[..., 7:], valid)
    out = {k: v / n for k, v in totals.items()}
    out["loss_camera"] = (
        out["loss_T"] * weight_trans + out["loss_R"] * weight_rot + out["loss_FL"] * weight_focal
    )
    return out


# ----------------------------------------------------------------------------- dense terms


def quantile_filtered_mean(
    values: jax.Array,
    valid: jax.Array,
    q: float = 0.98,
    *,
    min_elements: int = 1000,
    hard_max: float = HARD_MAX,
) -> jax.Array:
    """Mean of the valid ``values`` after the reference's outlier filter (``filter_by_quantile``).

    With more than ``min_elements`` valid values: clamp at ``hard_max``, take the nearest-rank
    q-quantile (k = round(q·(n − 1)) + 1, Python / banker's rounding, as ``torch_quantile``), keep
    the values strictly below it if more than ``min_elements`` survive; otherwise use all of them.
    """
    values = values.reshape(-1)
    valid = valid.reshape(-1)
    n = jnp.sum(valid)
    clamped = jnp.minimum(values, hard_max)
    ordered = jnp.sort(jnp.where(valid, jax.lax.stop_gradient(clamped), jnp.inf))
    k = jnp.round(q * (jnp.maximum(n, 1) - 1)).astype(jnp.int32)
    thresh = jnp.minimum(ordered[k], hard_max)
    keep = valid & (clamped < thresh)
    use_keep = (n > min_elements) & (jnp.sum(keep) > min_elements)
    chosen = jnp.where(use_keep, keep, valid)
    base = jnp.where(n > min_elements, clamped, values)
    return _masked_mean(base, chosen)


def gradient_loss(pred: jax.Array, gt: jax.Array, mask: jax.Array) -> jax.Array:
    """L1 of finite differences of the masked error (reference ``gradient_loss``, no confidence).

    pred, gt: (N, H, W, C); mask: (N, H, W). Differences count where both neighbours are valid
    (each clamped at 100); the sum over x and y is divided by the number of valid elements.
    """
    m = jnp.broadcast_to(mask[..., None].astype(pred.dtype), pred.shape)
    diff = m * (pred - gt)
    gx = jnp.minimum(
        jnp.abs(diff[:, :, 1:] - diff[:, :, :-1]) * m[:, :, 1:] * m[:, :, :-1], HARD_MAX
    )
    gy = jnp.minimum(jnp.abs(diff[:, 1:] - diff[:, :-1]) * m[:, 1:] * m[:, :-1], HARD_MAX)
    total = jnp.sum(m)
    return jnp.where(total > 0, (jnp.sum(gx) + jnp.sum(gy)) / jnp.maximum(total, 1.0), 0.0)


def _normals(points: jax.Array, mask: jax.Array, eps: float):
    """4 normals per pixel from cross products of neighbour directions, and their validity."""
    p = jnp.pad(points, ((0, 0), (1, 1), (1, 1), (0, 0)))
    m = jnp.pad(mask, ((0, 0), (1, 1), (1, 1)))
    center = p[:, 1:-1, 1:-1]
    up, left = p[:, :-2, 1:-1] - center, p[:, 1:-1, :-2] - center
    down, right = p[:, 2:, 1:-1] - center, p[:, 1:-1, 2:] - center
    normals = jnp.stack(
        [jnp.cross(up, left), jnp.cross(left, down), jnp.cross(down, right), jnp.cross(right, up)]
    )
    mc = m[:, 1:-1, 1:-1]
    mu, ml, md, mr = m[:, :-2, 1:-1], m[:, 1:-1, :-2], m[:, 2:, 1:-1], m[:, 1:-1, 2:]
    valids = jnp.stack([mu & mc & ml, ml & mc & md, md & mc & mr, mr & mc & mu])
    norm = jnp.linalg.norm(normals, axis=-1, keepdims=True)
    return normals / jnp.maximum(norm, eps), valids


def normal_loss(
    pred: jax.Array, gt: jax.Array, mask: jax.Array, cos_eps: float = 1e-8
) -> jax.Array:
    """1 − cos between surface normals of predicted and GT point maps (reference ``normal_loss``).

    pred, gt: (N, H, W, 3); mask: (N, H, W) bool. Zero when fewer than 10 normals are valid.
    """
    pn, pv = _normals(pred, mask, cos_eps)
    gn, gv = _normals(gt, mask, cos_eps)
    valid = pv & gv
    dot = jnp.clip(jnp.sum(pn * gn, axis=-1), -1 + cos_eps, 1 - cos_eps)
    loss = fix_inf_nan(1.0 - dot)
    return jnp.where(jnp.sum(valid) >= 10, _masked_mean(loss, valid), 0.0)


def _multi_scale(fn, pred, gt, mask, scales):
    total = 0.0
    for i in range(scales):
        step = 2**i
        total = total + fn(pred[:, ::step, ::step], gt[:, ::step, ::step], mask[:, ::step, ::step])
    return total / scales


def regression_loss(
    pred: jax.Array,
    gt: jax.Array,
    mask: jax.Array,
    conf: jax.Array,
    *,
    gradient: str | None = "grad",
    gamma: float = 1.0,
    alpha: float = 0.2,
    valid_range: float = 0.98,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Confidence-weighted regression (reference ``regression_loss``).

    Args:
      pred, gt: (B, S, H, W, C); mask: (B, S, H, W) bool; conf: (B, S, H, W) > 0.
      gradient: "grad" (multi-scale finite differences, 4 scales), "normal" (normals, 3 scales) or None.

    Returns:
      (loss_conf, loss_grad, loss_reg): mean of γ·e·c − α·log c, the gradient term, and the mean of
      e = ‖gt − pred‖ (both means after the quantile filter when ``valid_range`` > 0).
    """
    b, s, h, w, c = pred.shape
    err = fix_inf_nan(_safe_norm(gt - pred))
    conf_term = fix_inf_nan(gamma * err * conf - alpha * jnp.log(conf))
    if valid_range > 0:
        loss_conf = quantile_filtered_mean(conf_term, mask, valid_range)
        loss_reg = quantile_filtered_mean(err, mask, valid_range)
    else:
        loss_conf = _masked_mean(conf_term, mask)
        loss_reg = _masked_mean(err, mask)
    flat = (pred.reshape(b * s, h, w, c), gt.reshape(b * s, h, w, c), mask.reshape(b * s, h, w))
    if gradient == "grad":
        loss_grad = _multi_scale(gradient_loss, *flat, scales=4)
    elif gradient == "normal":
        loss_grad = _multi_scale(normal_loss, *flat, scales=3)
    elif gradient is None:
        loss_grad = jnp.zeros((), pred.dtype)
    else:
        raise ValueError(
            f"regression_loss: gradient must be 'grad', 'normal' or None, got {gradient!r}"
        )
    return loss_conf, loss_grad, loss_reg


def _dense_loss(pred, conf, gt, mask, name, **options) -> dict:
    """The ``loss_{conf,reg,grad}_{name}`` terms of :func:`regression_loss` (``options``)."""
    mask = mask.astype(bool)
    gt = fix_inf_nan(gt)
    loss_conf, loss_grad, loss_reg = regression_loss(pred, gt, mask, conf, **options)
    enough = jnp.sum(mask) >= 100  # the reference skips batches with fewer valid pixels
    zero = jnp.zeros((), pred.dtype)
    return {
        f"loss_conf_{name}": jnp.where(enough, loss_conf, zero),
        f"loss_reg_{name}": jnp.where(enough, loss_reg, zero),
        f"loss_grad_{name}": jnp.where(enough, loss_grad, zero),
    }


def depth_loss(pred_depth, depth_conf, gt_depth, mask, *, gradient="grad", **options) -> dict:
    """Depth terms: pred_depth (B, S, H, W, 1), depth_conf (B, S, H, W), gt_depth (B, S, H, W), mask (B, S, H, W).

    ``gradient`` and ``options`` (``gamma``, ``alpha``, ``valid_range``) as in :func:`regression_loss`.
    """
    gt = gt_depth[..., None]
    return _dense_loss(pred_depth, depth_conf, gt, mask, "depth", gradient=gradient, **options)


def point_loss(pred_points, points_conf, gt_points, mask, *, gradient="normal", **options) -> dict:
    """World-point terms: pred_points / gt_points (B, S, H, W, 3), points_conf and mask (B, S, H, W).

    ``gradient`` and ``options`` (``gamma``, ``alpha``, ``valid_range``) as in :func:`regression_loss`.
    """
    return _dense_loss(
        pred_points, points_conf, gt_points, mask, "point", gradient=gradient, **options
    )


# ----------------------------------------------------------------------------- total


def esm_loss(
    predictions: Mapping[str, jax.Array],
    batch: Mapping[str, jax.Array],
    *,
    camera_weight: float = 5.0,
    depth_weight: float = 1.0,
    point_weight: float = 1.0,
    frame_mask: jax.Array | None = None,
) -> dict:
    """VGGT multitask objective on ESM outputs.

    Args:
      predictions: :class:`EmbodiedSpatialModel` outputs; a term is added for each head present
        (``pose_enc_iters``, ``depth`` / ``depth_conf``, ``world_points`` / ``world_points_conf``).
      batch: raw ground truth: ``extrinsics`` (B, S, 3, 4), ``intrinsics`` (B, S, 3, 3),
        ``depth`` (B, S, H, W), ``point_mask`` (B, S, H, W) bool, optionally ``world_points``.
        It is normalised here (first camera, unit scale); predictions are not.
      frame_mask: optional (B, S) bool of real frames (padding frames drop out of every term).

    Returns:
      dict with every term and ``objective`` = 5·L_camera + 1·(depth terms) + 1·(point terms).
    """
    mask = batch["point_mask"].astype(bool)
    if frame_mask is not None:
        mask = mask & frame_mask[:, :, None, None]
    gt = normalize_ground_truth(
        batch["extrinsics"],
        batch["depth"],
        mask,
        intrinsics=batch["intrinsics"],
        world_points=batch.get("world_points"),
    )
    out: dict = {}
    objective = 0.0
    if "pose_enc_iters" in predictions:
        h, w = batch["depth"].shape[-2:]
        gt_pose = extrinsics_to_pose_encoding(gt["extrinsics"], batch["intrinsics"], (h, w))
        seq_valid = jnp.sum(mask[:, 0], axis=(-1, -2)) > 100
        cam = camera_loss(predictions["pose_enc_iters"], gt_pose, seq_valid, frame_mask=frame_mask)
        out.update(cam)
        objective = objective + camera_weight * cam["loss_camera"]
    if "depth" in predictions:
        d = depth_loss(predictions["depth"], predictions["depth_conf"], gt["depth"], mask)
        out.update(d)
        objective = objective + depth_weight * (
            d["loss_conf_depth"] + d["loss_reg_depth"] + d["loss_grad_depth"]
        )
    if "world_points" in predictions:
        p = point_loss(
            predictions["world_points"], predictions["world_points_conf"], gt["world_points"], mask
        )
        out.update(p)
        objective = objective + point_weight * (
            p["loss_conf_point"] + p["loss_reg_point"] + p["loss_grad_point"]
        )
    out["objective"] = jnp.asarray(objective)
    return out
