"""Example batches with the exact shapes and dtypes of the training batch (docs/design.md).

Used to initialise parameters, to ``jax.eval_shape`` full-size models without allocating them, and
by benchmarks and tests.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.models.falcon import FalconConfig


def batch_spec(
    config: FalconConfig,
    batch_size: int,
    *,
    window: int | None = None,
    text_len: int = 32,
    depth: bool | None = None,
    camera: bool | None = None,
) -> dict:
    """{key: jax.ShapeDtypeStruct} of a training batch for ``config``."""
    t = window or config.window
    s = config.image_size
    b = batch_size
    c = config.head.chunk
    spec = {
        "image_primary": ((b, t, s, s, 3), jnp.uint8),
        "text_ids": ((b, text_len), jnp.int32),
        "text_mask": ((b, text_len), jnp.bool_),
        "action": ((b, t, c, 7), jnp.float32),
        "action_mask": ((b, t, c), jnp.bool_),
        "frame_mask": ((b, t), jnp.bool_),
        "proprio": ((b, t, 8), jnp.float32),
        "dataset_id": ((b,), jnp.int32),
    }
    if config.use_wrist:
        spec["image_wrist"] = ((b, t, s, s, 3), jnp.uint8)
    if depth if depth is not None else config.esm_depth:
        spec["depth_primary"] = ((b, t, s, s), jnp.float32)
        spec["depth_mask_primary"] = ((b, t, s, s), jnp.bool_)
    if camera if camera is not None else config.esm_camera:
        spec["intrinsics_primary"] = ((b, t, 3, 3), jnp.float32)
        spec["extrinsics_primary"] = ((b, t, 3, 4), jnp.float32)
    return {k: jax.ShapeDtypeStruct(shape, dtype) for k, (shape, dtype) in spec.items()}


def example_batch(config: FalconConfig, batch_size: int = 1, *, seed: int = 0, **kwargs) -> dict:
    """A random but well-formed numpy batch matching :func:`batch_spec` (valid cameras and text)."""
    rng = np.random.default_rng(seed)
    spec = batch_spec(config, batch_size, **kwargs)
    out = {}
    for k, sd in spec.items():
        shape = sd.shape
        if k.startswith("image"):
            out[k] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        elif k == "text_ids":
            vocab = config.vlm.text.vocab_size
            ids = rng.integers(4, vocab, size=shape).astype(np.int32)
            lengths = rng.integers(4, shape[1] + 1, size=shape[0])
            for i, n in enumerate(lengths):
                ids[i, 0] = config.vlm.text.bos_token_id
                ids[i, n - 1] = config.vlm.text.eos_token_id
                ids[i, n:] = config.vlm.text.pad_token_id
            out[k] = ids
            out["text_mask"] = np.arange(shape[1])[None] < lengths[:, None]
        elif k == "text_mask":
            continue
        elif k == "action":
            a = rng.uniform(-1, 1, size=shape).astype(np.float32)
            a[..., 6] = rng.integers(0, 2, size=shape[:-1])
            out[k] = a
        elif k in ("action_mask", "frame_mask"):
            out[k] = np.ones(shape, bool)
        elif k == "depth_primary":
            out[k] = rng.uniform(0.3, 2.0, size=shape).astype(np.float32)
        elif k == "depth_mask_primary":
            out[k] = rng.uniform(size=shape) > 0.1
        elif k == "intrinsics_primary":
            s = config.image_size
            kmat = np.array([[s, 0, s / 2], [0, s, s / 2], [0, 0, 1]], np.float32)
            out[k] = np.broadcast_to(kmat, shape).copy()
        elif k == "extrinsics_primary":
            e = np.zeros(shape, np.float32)
            e[..., :3, :3] = np.eye(3)
            e[..., :, 3] = rng.normal(size=shape[:-2] + (3,)) * 0.1
            e[..., 0, :, 3] = 0.0  # frame 0 is the reference camera
            out[k] = e
        elif k == "dataset_id":
            out[k] = np.zeros(shape, np.int32)
        else:
            out[k] = rng.normal(size=shape).astype(np.float32)
    return out
