"""Shared neural-network building blocks used by every model family."""

from falcon_jax.nn.attention import dot_product_attention
from falcon_jax.nn.precision import Precision, canonical_dtype

__all__ = ["dot_product_attention", "Precision", "canonical_dtype"]
