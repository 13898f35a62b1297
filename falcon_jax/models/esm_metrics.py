"""Quality metrics of the ESM's geometry heads against exact ground truth (the simulator's depth and
cameras): the depth metrics of the paper's ESM table (AbsRel, δ < 1.25) and the camera head's
field-of-view error.

Every function returns *sums* over the valid pixels / frames of a batch, so a caller accumulates
batches and divides once (no mean of means).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp

DELTA_THRESHOLD = 1.25


def depth_error_sums(pred: jax.Array, gt: jax.Array, valid: jax.Array) -> dict[str, jax.Array]:
    """Depth errors over the valid pixels, as sums.

    Args:
      pred: (..., H, W) predicted depth.
      gt: (..., H, W) ground-truth depth in the same units (pixels with ``gt <= 0`` never count).
      valid: (..., H, W) bool.

    Returns:
      ``abs_rel`` Σ |pred − gt| / gt, ``delta`` the number of pixels with
      max(pred / gt, gt / pred) < 1.25 (a non-positive prediction never does), ``pixels`` the count.
    """
    m = valid.astype(bool) & (gt > 0)
    safe_gt = jnp.where(m, gt, 1.0)
    safe_pred = jnp.where(m & (pred > 0), pred, 1.0)
    ratio = jnp.maximum(safe_pred / safe_gt, safe_gt / safe_pred)
    hit = m & (pred > 0) & (ratio < DELTA_THRESHOLD)
    return {
        "abs_rel": jnp.sum(jnp.where(m, jnp.abs(pred - gt) / safe_gt, 0.0)),
        "delta": jnp.sum(hit.astype(jnp.float32)),
        "pixels": jnp.sum(m.astype(jnp.float32)),
    }


def fov_error_sums(
    pose_enc: jax.Array, intrinsics: jax.Array, image_hw: Sequence[int], frame_mask: jax.Array
) -> dict[str, jax.Array]:
    """The camera head's field-of-view error, as sums over the valid frames.

    Args:
      pose_enc: (B, S, 9) predicted absT_quaR_FoV encodings (fov_h, fov_w in radians last).
      intrinsics: (B, S, 3, 3) ground-truth pixel intrinsics.
      image_hw: (H, W) of the images the intrinsics belong to.
      frame_mask: (B, S) bool.

    Returns:
      ``fov_deg`` Σ over frames of the mean of |Δfov_h| and |Δfov_w| in degrees, ``frames``.
    """
    h, w = image_hw
    gt_h = 2.0 * jnp.arctan((h / 2.0) / intrinsics[..., 1, 1])
    gt_w = 2.0 * jnp.arctan((w / 2.0) / intrinsics[..., 0, 0])
    err = 0.5 * (jnp.abs(pose_enc[..., 7] - gt_h) + jnp.abs(pose_enc[..., 8] - gt_w))
    m = frame_mask.astype(bool)
    return {
        "fov_deg": jnp.sum(jnp.where(m, jnp.degrees(err), 0.0)),
        "frames": jnp.sum(m.astype(jnp.float32)),
    }


def finish(sums: Mapping[str, float]) -> dict[str, float]:
    """Accumulated sums → ``abs_rel`` (mean), ``delta_1_25`` (fraction), ``fov_deg`` (mean) and
    the counts.

    Raises:
      ValueError: no valid pixel or frame was seen (a metric of nothing is not 0).
    """
    if not sums.get("pixels") or not sums.get("frames"):
        raise ValueError(
            f"esm metrics: no valid depth pixels / frames ({sums.get('pixels')} pixels, "
            f"{sums.get('frames')} frames)"
        )
    return {
        "abs_rel": float(sums["abs_rel"] / sums["pixels"]),
        "delta_1_25": float(sums["delta"] / sums["pixels"]),
        "fov_deg": float(sums["fov_deg"] / sums["frames"]),
        "pixels": int(sums["pixels"]),
        "frames": int(sums["frames"]),
    }
