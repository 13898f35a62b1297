"""Spatial adapter (official ``PCDInjector_V1``, ``spatial_injector``).

Projects a pooled spatial feature (Ds) into the VLM feature space (D):
``proj0 = [Linear(Ds→w0), LayerNorm]`` → ``adapter = [Linear(w0→w1), GELU, LayerNorm,
Linear(w1→w1), GELU]`` → ``proj1 = [Linear(w1→D)]`` with ``proj1`` zero-initialised, so a freshly
added spatial branch contributes exactly nothing and FALCON starts from the 2D policy. Submodule
names are the official ones with ``.`` → ``_`` (``proj0.0`` → ``proj0_0``).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.nn.precision import canonical_dtype

_LN_EPS = 1e-5


def dense(
    features: int,
    name: str,
    dtype: Any,
    param_dtype: Any,
    zero: bool = False,
    use_bias: bool = True,
):
    """A Linear with the official head initialisation (xavier-uniform weights, zero bias)."""
    return nn.Dense(
        features,
        use_bias=use_bias,
        dtype=dtype,
        param_dtype=param_dtype,
        kernel_init=nn.initializers.zeros if zero else nn.initializers.xavier_uniform(),
        bias_init=nn.initializers.zeros,
        name=name,
    )


def layer_norm(name: str, param_dtype: Any) -> nn.LayerNorm:
    # Statistics in float32 whatever the compute dtype (the reference runs LN in fp32 under autocast).
    return nn.LayerNorm(epsilon=_LN_EPS, dtype=jnp.float32, param_dtype=param_dtype, name=name)


class SpatialAdapter(nn.Module):
    """(..., Ds) → (..., D) zero-initialised MLP adapter."""

    out_dim: int
    widths: tuple = (512, 1024)
    zero_init_output: bool = True
    dtype: Any = "float32"
    param_dtype: Any = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dt, pdt = canonical_dtype(self.dtype), canonical_dtype(self.param_dtype)
        w0, w1 = self.widths
        x = dense(w0, "proj0_0", dt, pdt)(x)
        x = layer_norm("proj0_1", pdt)(x)
        x = dense(w1, "adapter_0", dt, pdt)(x)
        x = nn.gelu(x, approximate=False)
        x = layer_norm("adapter_2", pdt)(x)
        x = dense(w1, "adapter_3", dt, pdt)(x)
        x = nn.gelu(x, approximate=False)
        return dense(self.out_dim, "proj1_0", dt, pdt, zero=self.zero_init_output)(x)
