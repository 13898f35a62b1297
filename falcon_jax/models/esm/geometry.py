"""Camera geometry of the ESM: SE(3) algebra, the 9-d pose encoding, depth normalisation.

Conventions (as the official code): extrinsics are world→camera ``[R | t]`` (B, S, 3, 4) in OpenCV
axes; intrinsics are pixel matrices of the image as fed to the model; quaternions are scalar-last
(x, y, z, w) and standardised to w ≥ 0; the pose encoding "absT_quaR_FoV" is
``[t (3), quaternion (4), fov_h, fov_w]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

_HI = jax.lax.Precision.HIGHEST  # geometry is tiny: always full precision


def homogeneous(extrinsics: jax.Array) -> jax.Array:
    """(…, 3, 4) → (…, 4, 4) by appending the row [0, 0, 0, 1]."""
    bottom = jnp.zeros(extrinsics.shape[:-2] + (1, 4), extrinsics.dtype).at[..., 0, 3].set(1.0)
    return jnp.concatenate([extrinsics, bottom], axis=-2)


def closed_form_inverse_se3(pose: jax.Array) -> jax.Array:
    """Inverse of (…, 3|4, 4) rigid transforms as (…, 4, 4): [Rᵀ | −Rᵀt]."""
    r = pose[..., :3, :3]
    t = pose[..., :3, 3:]
    rt = jnp.swapaxes(r, -1, -2)
    top = jnp.concatenate([rt, -jnp.matmul(rt, t, precision=_HI)], axis=-1)
    bottom = jnp.zeros(pose.shape[:-2] + (1, 4), pose.dtype).at[..., 0, 3].set(1.0)
    return jnp.concatenate([top, bottom], axis=-2)


def normalize_extrinsics(
    extrinsics: jax.Array,
    frame_mask: jax.Array | None = None,
    *,
    mode: str = "official",
    min_distance: float = 1e-4,
) -> jax.Array:
    """Re-expresses (B, S, 3, 4) extrinsics relative to frame 0 and normalises their scale.

    E'ᵢ = Eᵢ·E₀⁻¹; the translations are divided by the mean over the frames in ``frame_mask``
    (B, S) (all frames when None) of ‖t'ᵢ − t'₀‖ — translation columns, not camera centres, as the
    release does. ``mode="official"`` clamps that mean at 1e-6 (behaviour B8, bit-faithful);
    ``mode="robust"`` sets E'₀ = I exactly and zeroes the translations when the mean distance is
    below ``min_distance`` (coincident cameras), instead of amplifying round-off.

    The reference is always frame 0: with the official selection rules (camera frames are a prefix)
    this is the first selected frame, as in the release.
    """
    b, s = extrinsics.shape[:2]
    if frame_mask is None:
        frame_mask = jnp.ones((b, s), bool)
    w = frame_mask.astype(extrinsics.dtype)
    count = jnp.maximum(w.sum(axis=1), 1.0)
    if mode == "official":
        rel = jnp.matmul(
            homogeneous(extrinsics), closed_form_inverse_se3(extrinsics[:, :1]), precision=_HI
        )
        rel = rel[:, :, :3]
        t = rel[..., 3]
        dist = jnp.linalg.norm(t - t[:, :1], axis=-1)
        scale = jnp.maximum((dist * w).sum(axis=1) / count, 1e-6)
        return rel.at[..., 3].set(t / scale[:, None, None])
    if mode == "robust":
        r0 = extrinsics[:, :1, :, :3]
        t0 = extrinsics[:, :1, :, 3]
        r = jnp.matmul(extrinsics[..., :3], jnp.swapaxes(r0, -1, -2), precision=_HI)
        t = extrinsics[..., 3] - jnp.einsum(
            "bsij,bsj->bsi", r, jnp.broadcast_to(t0, extrinsics[..., 3].shape), precision=_HI
        )
        # Frame 0 is the identity by construction, not by round-off.
        r = r.at[:, 0].set(jnp.eye(3, dtype=r.dtype))
        t = t.at[:, 0].set(0.0)
        dist = jnp.linalg.norm(t, axis=-1)
        mean = (dist * w).sum(axis=1) / count
        coincident = mean < min_distance
        t = jnp.where(
            coincident[:, None, None], 0.0, t / jnp.where(coincident, 1.0, mean)[:, None, None]
        )
        return jnp.concatenate([r, t[..., None]], axis=-1)
    raise ValueError(f"normalize_extrinsics: mode must be 'official' or 'robust', got {mode!r}")


def _sqrt_positive(x: jax.Array) -> jax.Array:
    """sqrt(max(x, 0)) with a zero (not infinite) gradient at 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def matrix_to_quaternion(r: jax.Array) -> jax.Array:
    """(…, 3, 3) rotation matrices → (…, 4) quaternions (x, y, z, w) with w ≥ 0.

    Of the four algebraically equivalent formulas (one per quaternion component used as the
    divisor) the best-conditioned one — the one with the largest |component| — is taken, so the
    result is accurate for every rotation, including those near 180°.
    """
    m = r.reshape(r.shape[:-2] + (9,))
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = [m[..., i] for i in range(9)]
    q_abs = _sqrt_positive(
        jnp.stack(
            [
                1.0 + m00 + m11 + m22,
                1.0 + m00 - m11 - m22,
                1.0 - m00 + m11 - m22,
                1.0 - m00 - m11 + m22,
            ],
            axis=-1,
        )
    )
    # Row k is the quaternion (r, i, j, k) multiplied by 4·q_k.
    cand = jnp.stack(
        [
            jnp.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            jnp.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], axis=-1),
            jnp.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], axis=-1),
            jnp.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], axis=-1),
        ],
        axis=-2,
    )
    cand = cand / (2.0 * jnp.maximum(q_abs, 0.1))[..., None]
    best = jnp.argmax(q_abs, axis=-1)
    q_rijk = jnp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = jnp.concatenate([q_rijk[..., 1:], q_rijk[..., :1]], axis=-1)
    return jnp.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_matrix(q: jax.Array) -> jax.Array:
    """(…, 4) quaternions (x, y, z, w), not necessarily unit, → (…, 3, 3) rotation matrices."""
    i, j, k, w = [q[..., n] for n in range(4)]
    two_s = 2.0 / jnp.sum(q * q, axis=-1)
    out = jnp.stack(
        [
            1 - two_s * (j * j + k * k),
            two_s * (i * j - k * w),
            two_s * (i * k + j * w),
            two_s * (i * j + k * w),
            1 - two_s * (i * i + k * k),
            two_s * (j * k - i * w),
            two_s * (i * k - j * w),
            two_s * (j * k + i * w),
            1 - two_s * (i * i + j * j),
        ],
        axis=-1,
    )
    return out.reshape(q.shape[:-1] + (3, 3))


def extrinsics_to_pose_encoding(
    extrinsics: jax.Array, intrinsics: jax.Array, image_hw: Sequence[int]
) -> jax.Array:
    """(…, 3, 4) extrinsics + (…, 3, 3) pixel intrinsics → (…, 9) absT_quaR_FoV encoding.

    fov_h = 2·atan((H/2)/f_y), fov_w = 2·atan((W/2)/f_x); the principal point is ignored.
    """
    h, w = image_hw
    t = extrinsics[..., :3, 3]
    quat = matrix_to_quaternion(extrinsics[..., :3, :3])
    fov_h = 2.0 * jnp.arctan((h / 2.0) / intrinsics[..., 1, 1])
    fov_w = 2.0 * jnp.arctan((w / 2.0) / intrinsics[..., 0, 0])
    return jnp.concatenate([t, quat, fov_h[..., None], fov_w[..., None]], axis=-1).astype(
        jnp.float32
    )


def pose_encoding_to_extrinsics_intrinsics(pose: jax.Array, image_hw: Sequence[int]):
    """Inverse of :func:`extrinsics_to_pose_encoding`: (…, 9) → ((…, 3, 4), (…, 3, 3)).

    The intrinsics get the principal point at the image centre (W/2, H/2) and zero skew.
    """
    h, w = image_hw
    r = quaternion_to_matrix(pose[..., 3:7])
    extrinsics = jnp.concatenate([r, pose[..., :3, None]], axis=-1)
    fy = (h / 2.0) / jnp.tan(pose[..., 7] / 2.0)
    fx = (w / 2.0) / jnp.tan(pose[..., 8] / 2.0)
    zeros = jnp.zeros_like(fx)
    ones = jnp.ones_like(fx)
    intrinsics = jnp.stack(
        [
            jnp.stack([fx, zeros, zeros + w / 2.0], -1),
            jnp.stack([zeros, fy, zeros + h / 2.0], -1),
            jnp.stack([zeros, zeros, ones], -1),
        ],
        axis=-2,
    )
    return extrinsics, intrinsics


def normalize_depth(
    depth: jax.Array, depth_mask: jax.Array, frame_mask: jax.Array, eps: float = 1e-8
) -> jax.Array:
    """Official depth normalisation: D / (mean valid depth of the sample + eps) · mask.

    Args:
      depth: (B, S, H, W) depth; values where ``depth_mask`` ≤ 0 are ignored (may be NaN).
      depth_mask: (B, S, H, W) validity (float or bool; used both as selector and as multiplier).
      frame_mask: (B, S) frames that take part in the per-sample mean (the depth-conditioned frames).

    Returns:
      (B, S, H, W) float32; all zeros for a sample without any valid pixel in its selected frames.
    """
    mask = depth_mask.astype(jnp.float32)
    valid = (mask > 0) & frame_mask[:, :, None, None]
    d = jnp.where(mask > 0, depth.astype(jnp.float32), 0.0)
    count = valid.sum(axis=(1, 2, 3))
    mean = jnp.where(valid, d, 0.0).sum(axis=(1, 2, 3)) / jnp.maximum(count, 1)
    norm = d / (mean + eps)[:, None, None, None] * mask
    return jnp.where((count > 0)[:, None, None, None], norm, 0.0)


def depth_to_world_points(
    depth: jax.Array, intrinsics: jax.Array, extrinsics: jax.Array
) -> jax.Array:
    """Unprojects (B, S, H, W) depth to world points (B, S, H, W, 3).

    Pixel (u, v) = (column, row) without +0.5 (VGGT convention); camera point d·K⁻¹[u, v, 1];
    world point = R_c2w·p + t_c2w with the closed-form inverse of the world→camera extrinsics.
    """
    h, w = depth.shape[-2:]
    v, u = jnp.meshgrid(
        jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij"
    )
    fx = intrinsics[..., 0, 0][..., None, None]
    fy = intrinsics[..., 1, 1][..., None, None]
    cx = intrinsics[..., 0, 2][..., None, None]
    cy = intrinsics[..., 1, 2][..., None, None]
    cam = jnp.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], axis=-1)
    c2w = closed_form_inverse_se3(extrinsics)
    r = c2w[..., :3, :3]
    t = c2w[..., :3, 3]
    return jnp.einsum("bsij,bshwj->bshwi", r, cam, precision=_HI) + t[:, :, None, None, :]


def concrete_value(x) -> np.ndarray | None:
    """``x`` as numpy, or None when it is traced (inside ``jit`` / ``grad``): public-API test."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def check_rigid_extrinsics(
    extrinsics, frame_mask=None, *, name: str = "extrinsics", tol: float = 1e-3
) -> None:
    """Raises ValueError unless every selected (B, S, 3, 4) extrinsic has a proper rotation.

    Checks max|RᵀR − I| ≤ tol and det(R) = +1 within tol, on concrete (numpy-convertible) values
    only; traced values are skipped (validate the data pipeline's output instead).
    """
    e = concrete_value(extrinsics)
    sel = (
        np.ones(np.shape(extrinsics)[:2], bool)
        if frame_mask is None
        else concrete_value(frame_mask)
    )
    if e is None or sel is None:
        return
    e = e.astype(np.float64)
    sel = sel.astype(bool)
    r = e[..., :3, :3]
    if not np.all(np.isfinite(e[sel])):
        b, s = np.argwhere(sel & ~np.all(np.isfinite(e), axis=(-1, -2)))[0]
        raise ValueError(f"{name}[{b}, {s}] is not finite")
    ortho = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(r)
    for b, s in np.argwhere(sel & (ortho > tol)):
        raise ValueError(
            f"{name}[{b}, {s}]: rotation is not orthonormal (max |RᵀR − I| = {ortho[b, s]:.3g} > {tol}); "
            "expected a rigid world→camera [R | t]"
        )
    for b, s in np.argwhere(sel & (np.abs(det - 1.0) > tol)):
        raise ValueError(
            f"{name}[{b}, {s}]: rotation has determinant {det[b, s]:.4g}, expected +1 "
            "(a reflection or a scaled matrix is not a rigid world→camera [R | t])"
        )
