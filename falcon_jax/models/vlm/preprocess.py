"""On-device CLIP normalisation of the VLM images (official ``image_processor``, falcon_official.md §1.2).

The data pipeline yields uint8 images already resized to the model resolution (official: bicubic
224 x 224, aspect not kept); the model turns them into CLIP-normalised floats on the device.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def clip_normalize(images: jax.Array) -> jax.Array:
    """``(x / 255 - mean) / std`` per RGB channel (torchvision ``ToTensor`` + ``Normalize``).

    Args:
      images: (..., H, W, 3) uint8 in [0, 255], or float already in [0, 1].

    Returns:
      (..., H, W, 3) float32 CLIP-normalised pixels (``Kosmos2.encode_images`` input).
    """
    if images.shape[-1] != 3:
        raise ValueError(
            f"images: expected (..., H, W, 3) RGB channels-last, got {tuple(images.shape)}"
        )
    x = images.astype(jnp.float32)
    if images.dtype == jnp.uint8:
        x = x / 255.0
    elif not jnp.issubdtype(images.dtype, jnp.floating):
        raise ValueError(f"images: expected uint8 or float, got {images.dtype}")
    return (x - jnp.asarray(CLIP_MEAN, jnp.float32)) / jnp.asarray(CLIP_STD, jnp.float32)
