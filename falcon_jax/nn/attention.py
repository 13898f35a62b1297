"""Scaled dot-product attention with a selectable backend.

Every attention layer in falcon_jax calls :func:`dot_product_attention`, so the backend (XLA
reference math on CPU and for float32 parity checks, cuDNN fused attention on GPUs in bf16) is a
single switch in the model config rather than a property of each layer.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp

AttentionImpl = Literal["auto", "serve", "xla", "cudnn"]
_VALID_IMPLS = ("auto", "serve", "xla", "cudnn")


def _resolve_impl(impl: str, dtype) -> str | None:
    if impl not in _VALID_IMPLS:
        raise ValueError(f"attention implementation must be one of {_VALID_IMPLS}, got {impl!r}")
    if impl == "xla":
        return "xla"
    if impl == "cudnn":
        return "cudnn"
    # auto / serve: cuDNN flash attention only exists for half precision on NVIDIA GPUs.
    on_gpu = jax.default_backend() == "gpu"
    if on_gpu and jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)):
        return None  # let JAX pick cuDNN when it supports the shapes, XLA otherwise
    return "xla"


def dot_product_attention(
    query: jax.Array,
    key: jax.Array,
    value: jax.Array,
    *,
    mask: jax.Array | None = None,
    bias: jax.Array | None = None,
    scale: float | None = None,
    is_causal: bool = False,
    implementation: str = "auto",
) -> jax.Array:
    """Multi-head attention ``softmax(q·kᵀ·scale + bias, where mask)·v``.

    Args:
      query: (B, Tq, N, H) queries.
      key: (B, Tk, N, H) keys.
      value: (B, Tk, N, H) values.
      mask: optional boolean mask broadcastable to (B, N, Tq, Tk); True = attend.
      bias: optional additive bias broadcastable to (B, N, Tq, Tk).
      scale: logit scale, default ``H ** -0.5``.
      is_causal: apply a causal mask (query i attends to keys <= i).
      implementation: "auto" (cuDNN for bf16/fp16 on GPU, XLA otherwise), "serve" (as auto for
        forward-only programs: odd lengths go to cuDNN's inference kernel unpadded; not for
        differentiation), "xla" or "cudnn".

    Returns:
      (B, Tq, N, H) attention output in the dtype of ``query``.
    """
    if query.ndim != 4 or key.ndim != 4 or value.ndim != 4:
        raise ValueError(
            "dot_product_attention expects (B, T, N, H) arrays, got "
            f"query {query.shape}, key {key.shape}, value {value.shape}"
        )
    impl = _resolve_impl(implementation, query.dtype)
    if impl is None and mask is None and bias is None:
        # Training kernels need even lengths (padded here); the forward-only kernel a serving
        # program runs takes any length, and each pad / slice is a kernel of its own at batch 1.
        fused = jax.nn.dot_product_attention if implementation == "serve" else _cudnn_even
        try:
            return fused(
                query, key, value, scale=scale, is_causal=is_causal, implementation="cudnn"
            )
        except Exception:  # unsupported shape/dtype for cuDNN: fall back to the XLA math
            impl = "xla"
    elif impl is None:
        # cuDNN only takes full (Tq, Tk) biases; a padding mask goes to the XLA math.
        impl = "xla"
    return jax.nn.dot_product_attention(
        query,
        key,
        value,
        bias=bias,
        mask=mask,
        scale=scale,
        is_causal=is_causal,
        implementation=impl,
    )


def _cudnn_even(query, key, value, *, scale, is_causal, implementation):
    """Fused attention with odd sequence lengths padded to even ones.

    cuDNN's training kernels reject odd lengths (e.g. 257 CLIP tokens, 261 ESM tokens), and under
    ``nn.remat`` that rejection happens when the backward pass re-traces the forward — too late for
    a try/except at the call. Padding one query / key row and declaring the true lengths
    (``*_seq_lengths``: cuDNN's padding mask, no bias tensor) gives the same result for every length.
    """
    tq, tk = query.shape[1], key.shape[1]
    pq, pk = tq % 2, tk % 2
    if not (pq or pk):
        return jax.nn.dot_product_attention(
            query, key, value, scale=scale, is_causal=is_causal, implementation=implementation
        )
    pad = lambda x, n: jnp.pad(x, ((0, 0), (0, n), (0, 0), (0, 0)))  # noqa: E731
    b = query.shape[0]
    out = jax.nn.dot_product_attention(
        pad(query, pq),
        pad(key, pk),
        pad(value, pk),
        scale=scale,
        is_causal=is_causal,
        query_seq_lengths=jnp.full((b,), tq, jnp.int32),
        key_value_seq_lengths=jnp.full((b,), tk, jnp.int32),
        implementation=implementation,
    )
    return out[:, :tq]
