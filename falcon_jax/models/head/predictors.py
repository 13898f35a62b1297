"""Action predictors: the FC ("MLP") decoder, the stacked LSTM, and the action / gripper MLP heads.

Submodule names mirror the official ``FCDecoder_ESM`` / ``LSTMDecoder_ESM`` (``mlp.0`` → ``mlp_0``,
``actions.mlp.6`` → ``actions/mlp_6``, ``rnn`` layer k → ``rnn/layer_k``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.models.head.adapter import dense
from falcon_jax.nn.precision import canonical_dtype


class MLPHead(nn.Module):
    """Official ``MLPTanhHead`` / ``MLPSigmoidHead``: [Linear, ReLU] × 3 → Linear (→ tanh).

    (..., hidden) → (..., out). The official "sigmoid" head returns logits (its Sigmoid is
    commented out), so ``activation=None`` there.
    """

    out_dim: int
    widths: Sequence[int] = (1024, 512, 256)
    activation: str | None = None  # "tanh" or None
    dtype: Any = "float32"
    param_dtype: Any = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dt, pdt = canonical_dtype(self.dtype), canonical_dtype(self.param_dtype)
        for i, w in enumerate(self.widths):
            x = nn.relu(dense(w, f"mlp_{2 * i}", dt, pdt)(x))
        x = dense(self.out_dim, f"mlp_{2 * len(self.widths)}", dt, pdt)(x)
        x = x.astype(jnp.float32)
        return jnp.tanh(x) if self.activation == "tanh" else x


class FCDecoder(nn.Module):
    """Official ``mlp = [Linear(D→D/2), ReLU, Linear(D/2→hidden)]``: (..., D) → (..., hidden)."""

    hidden_size: int
    width: int
    dtype: Any = "float32"
    param_dtype: Any = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dt, pdt = canonical_dtype(self.dtype), canonical_dtype(self.param_dtype)
        x = nn.relu(dense(self.width, "mlp_0", dt, pdt)(x))
        return dense(self.hidden_size, "mlp_2", dt, pdt)(x)


def _torch_lstm_init(hidden: int):
    """PyTorch's default LSTM init: U(-1/sqrt(H), 1/sqrt(H)) for every weight and bias."""
    bound = 1.0 / float(hidden) ** 0.5

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class LSTMLayer(nn.Module):
    """One PyTorch-compatible LSTM layer over a sequence.

    Parameters: ``w_ih`` (in, 4H), ``w_hh`` (H, 4H) and ``bias`` (4H,) with the gates packed in
    PyTorch order (i, f, g, o); ``bias`` is the sum of PyTorch's ``bias_ih`` and ``bias_hh``. The
    input projection of all T steps is one matmul; the recurrence is a ``lax.scan``.
    """

    hidden: int
    dtype: Any = "float32"
    param_dtype: Any = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, h0: jax.Array, c0: jax.Array):
        """x (B, T, in), h0/c0 (B, H) → outputs (B, T, H), (h_T, c_T)."""
        dt, pdt = canonical_dtype(self.dtype), canonical_dtype(self.param_dtype)
        init = _torch_lstm_init(self.hidden)
        w_ih = self.param("w_ih", init, (x.shape[-1], 4 * self.hidden), pdt)
        w_hh = self.param("w_hh", init, (self.hidden, 4 * self.hidden), pdt)
        bias = self.param("bias", init, (4 * self.hidden,), pdt)
        x_proj = jnp.dot(x.astype(dt), w_ih.astype(dt)).astype(jnp.float32) + bias.astype(
            jnp.float32
        )

        def cell(carry, xp):
            h, c = carry
            gates = xp + jnp.dot(h.astype(dt), w_hh.astype(dt)).astype(jnp.float32)
            i, f, g, o = jnp.split(gates, 4, axis=-1)
            c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            h = jax.nn.sigmoid(o) * jnp.tanh(c)
            return (h, c), h

        carry0 = (h0.astype(jnp.float32), c0.astype(jnp.float32))
        (h, c), ys = jax.lax.scan(cell, carry0, jnp.swapaxes(x_proj, 0, 1))
        return jnp.swapaxes(ys, 0, 1), (h, c)


class StackedLSTM(nn.Module):
    """``nn.LSTM(batch_first=True, num_layers=L)``: (B, T, in) → (B, T, H), state (h, c) each (L, B, H)."""

    hidden: int
    num_layers: int
    dtype: Any = "float32"
    param_dtype: Any = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, state: tuple | None = None):
        b = x.shape[0]
        if state is None:
            state = self.zero_state(b)
        h0, c0 = state
        if h0.shape != (self.num_layers, b, self.hidden):
            raise ValueError(
                f"LSTM state: expected (layers, B, H) = {(self.num_layers, b, self.hidden)}, got {h0.shape}"
            )
        hs, cs = [], []
        for k in range(self.num_layers):  # layer 0 has a different input width: not scannable
            x, (h, c) = LSTMLayer(self.hidden, self.dtype, self.param_dtype, name=f"layer_{k}")(
                x, h0[k], c0[k]
            )
            hs.append(h)
            cs.append(c)
        return x, (jnp.stack(hs), jnp.stack(cs))

    def zero_state(self, batch: int) -> tuple:
        z = jnp.zeros((self.num_layers, batch, self.hidden), jnp.float32)
        return (z, z)
