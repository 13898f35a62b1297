"""Precision policy shared by all modules.

falcon_jax follows the mixed-precision recipe of the reference implementation under autocast:

- parameters are stored in ``param_dtype`` (float32 master weights by default);
- matrix multiplies and convolutions run in ``dtype`` (float32 for parity, bfloat16 on accelerators);
- LayerNorm, softmax statistics and the residual stream stay in float32, so long stacks do not
  accumulate bf16 round-off.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

_DTYPES = {
    "float32": jnp.float32,
    "fp32": jnp.float32,
    "bfloat16": jnp.bfloat16,
    "bf16": jnp.bfloat16,
    "float16": jnp.float16,
    "fp16": jnp.float16,
}


def canonical_dtype(dtype: Any) -> Any:
    """Maps a dtype or its name ("bf16", "float32", ...) to a jnp dtype; raises on anything else."""
    if isinstance(dtype, str):
        try:
            return _DTYPES[dtype.lower()]
        except KeyError:
            raise ValueError(
                f"unknown dtype {dtype!r}; expected one of {sorted(_DTYPES)}"
            ) from None
    return jnp.dtype(dtype).type


@dataclasses.dataclass(frozen=True)
class Precision:
    """Compute / parameter dtypes of a module family.

    Attributes:
      dtype: compute dtype of matmuls and convolutions.
      param_dtype: storage dtype of parameters.
    """

    dtype: str = "float32"
    param_dtype: str = "float32"

    @property
    def compute(self):
        return canonical_dtype(self.dtype)

    @property
    def params(self):
        return canonical_dtype(self.param_dtype)
