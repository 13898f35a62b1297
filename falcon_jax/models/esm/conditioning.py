"""Which frames receive depth / camera-pose conditioning ("stochastic conditioning").

The ESM takes per-frame boolean masks ``depth_frames`` / ``camera_frames`` (B, S). This module
draws them:

* ``scheme="official"`` reproduces the ESM pre-training rule of the release (behaviour B7): for each
  modality independently, with probability 0.33 no frame; otherwise a count k uniform in {0, …, S};
  camera frames are the prefix 0 … k−1, depth frames are frame 0 plus k−1 distinct random others.
  The release draws once per batch from an unseeded NumPy generator; here every sample draws its
  own selection from the explicit key.
* ``scheme="bernoulli"`` is the paper's rule: every frame and modality independently with
  probability ``p`` (0.66 in the paper).

The VLA path of the release uses a deterministic fraction instead (:func:`select_frames_official`).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

_NONE_PROB = 0.33
SCHEMES = ("official", "bernoulli")
PAPER_P = 0.66  # the paper's per-frame, per-modality conditioning probability


def _official_counts(key: jax.Array, batch_size: int, num_frames: int) -> jax.Array:
    k_none, k_count = jax.random.split(key)
    none = jax.random.uniform(k_none, (batch_size,)) < _NONE_PROB
    count = jax.random.randint(k_count, (batch_size,), 0, num_frames + 1)
    return jnp.where(none, 0, count)


def sample_condition_masks(
    rng: jax.Array, batch_size: int, num_frames: int, scheme: str = "official", p: float = PAPER_P
) -> tuple[jax.Array, jax.Array]:
    """Draws (depth_frames, camera_frames), two (B, S) bool masks, per sample from ``rng``.

    Args:
      rng: PRNG key.
      batch_size, num_frames: B and S (static).
      scheme: "official" (release, B7) or "bernoulli" (paper, independent per frame with prob ``p``).
      p: Bernoulli probability of the "bernoulli" scheme.
    """
    if scheme not in SCHEMES:
        raise ValueError(
            f"sample_condition_masks: scheme must be 'official' or 'bernoulli', got {scheme!r}"
        )
    if num_frames < 1 or batch_size < 1:
        raise ValueError(
            f"sample_condition_masks: batch_size and num_frames must be ≥ 1, got {batch_size}, {num_frames}"
        )
    k_depth, k_cam, k_perm = jax.random.split(rng, 3)
    shape = (batch_size, num_frames)
    if scheme == "bernoulli":
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"sample_condition_masks: p must be in [0, 1], got {p}")
        return jax.random.bernoulli(k_depth, p, shape), jax.random.bernoulli(k_cam, p, shape)
    frame = jnp.arange(num_frames)[None, :]
    cam_count = _official_counts(k_cam, batch_size, num_frames)
    camera_frames = frame < cam_count[:, None]
    depth_count = _official_counts(k_depth, batch_size, num_frames)
    # Frame 0 plus (k − 1) distinct others: rank frames 1..S−1 by random noise, keep the k−1 first.
    noise = jax.random.uniform(k_perm, shape).at[:, 0].set(-1.0)
    rank = jnp.argsort(jnp.argsort(noise, axis=1), axis=1)  # frame 0 has rank 0
    depth_frames = rank < depth_count[:, None]
    return depth_frames, camera_frames


def select_frames_official(
    num_frames: int,
    fraction: float,
    *,
    kind: str = "camera",
    rng: np.random.Generator | None = None,
) -> list[int]:
    """Frame indices of the release's VLA path (``select_*_gt_infer``, behaviour 15).

    ``num = int(round(S · fraction))`` with Python's banker's rounding (S = 1, fraction 0.5 → 0).
    Camera frames are the prefix 0 … num−1; depth frames are frame 0 plus num−1 random others,
    which needs ``rng`` unless the choice is forced (num ≤ 1 or num = S).
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"select_frames_official: fraction must be in [0, 1], got {fraction}")
    num = max(0, min(int(round(num_frames * fraction)), num_frames))
    if kind == "camera" or num <= 1 or num == num_frames:
        return list(range(num))
    if kind != "depth":
        raise ValueError(f"select_frames_official: kind must be 'camera' or 'depth', got {kind!r}")
    if rng is None:
        raise ValueError(
            f"select_frames_official: picking {num - 1} of {num_frames - 1} extra depth frames is random; pass rng"
        )
    others = rng.choice(np.arange(1, num_frames), size=num - 1, replace=False)
    return sorted([0] + [int(i) for i in others])


def frames_to_mask(
    frames: Sequence[int] | None, batch_size: int, num_frames: int, name: str = "frames"
) -> np.ndarray:
    """A list of frame indices (shared by the batch) → a (B, S) bool mask."""
    mask = np.zeros((batch_size, num_frames), bool)
    for i in frames or ():
        if not 0 <= int(i) < num_frames:
            raise ValueError(f"{name}: frame index {i} out of range for {num_frames} frames")
        mask[:, int(i)] = True
    return mask
