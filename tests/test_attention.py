"""The attention wrapper: the even-length padding used on the cuDNN path equals plain attention."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax.nn.attention import _cudnn_even, dot_product_attention


@pytest.mark.parametrize(
    "tq,tk,causal", [(257, 257, False), (261, 261, True), (5, 8, False), (6, 7, False)]
)
def test_even_padding_is_exact(tq, tk, causal, highest_precision):
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.normal(size=(2, tq, 3, 8)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(2, tk, 3, 8)), jnp.float32)
    v = jnp.asarray(rng.normal(size=(2, tk, 3, 8)), jnp.float32)
    ref = jax.nn.dot_product_attention(q, k, v, is_causal=causal, implementation="xla")
    # the same padding code, run through the XLA implementation (cuDNN needs a GPU)
    got = _cudnn_even(q, k, v, scale=None, is_causal=causal, implementation="xla")
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-5, atol=1e-6)


def test_wrapper_rejects_bad_ranks_and_impls():
    x = jnp.zeros((2, 3, 4))
    with pytest.raises(ValueError, match=r"expects \(B, T, N, H\) arrays"):
        dot_product_attention(x, x, x)
    y = jnp.zeros((1, 3, 2, 4))
    with pytest.raises(ValueError, match="attention implementation must be one of"):
        dot_product_attention(y, y, y, implementation="flash")


def test_serving_form_hands_odd_lengths_to_cudnn_unpadded(monkeypatch):
    """On a GPU in bf16, "auto" pads 257 tokens to 258 for cuDNN's training kernels; "serve" (the
    policy's forward-only programs) passes 257 as they are; masked calls take the XLA math."""
    import falcon_jax.nn.attention as attention

    calls = []

    def recorder(q, k, v, **kw):
        calls.append((kw["implementation"], q.shape[1], k.shape[1], "query_seq_lengths" in kw))
        return jnp.zeros(q.shape, q.dtype)

    monkeypatch.setattr(attention.jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(attention.jax.nn, "dot_product_attention", recorder)
    x = jnp.zeros((1, 257, 2, 8), jnp.bfloat16)
    dot_product_attention(x, x, x, implementation="auto")
    dot_product_attention(x, x, x, implementation="serve")
    dot_product_attention(x, x, x, mask=jnp.ones((1, 1, 1, 257), bool), implementation="serve")
    assert calls == [
        ("cudnn", 258, 258, True),
        ("cudnn", 257, 257, False),
        ("xla", 257, 257, False),
    ]
