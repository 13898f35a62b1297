"""Serving layout of Kosmos-2's self-attention: q/k/v projections fused into one ``qkv_proj``.

HF Kosmos-2 (and so the converter, the checkpoints and training) keeps ``q_proj``, ``k_proj`` and
``v_proj`` apart. At batch 1 every projection is its own small GEMM of ≈ 260 rows whose time is set
by the launch and the few output tiles, not by its FLOPs, so serving reads the three as one
(W, 3W) matrix (``Kosmos2Config.fused_qkv``): 48 fewer GEMMs per FALCON step at full size. The
connector's cross-attention (queries and keys/values from different inputs) stays as it is.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

_QKV = ("q_proj", "k_proj", "v_proj")


def _fuse(attn: Mapping[str, Any], where: str) -> dict:
    parts = [attn[n] for n in _QKV]
    out = {k: v for k, v in attn.items() if k not in _QKV}
    fused = {}
    for leaf in ("kernel", "bias"):
        arrays = [p.get(leaf) for p in parts]
        if any(a is None for a in arrays):
            raise ValueError(
                f"{where}: q/k/v projections must all have a {leaf!r}; got "
                f"{[sorted(p) for p in parts]}"
            )
        shapes = {tuple(a.shape) for a in arrays}
        if len(shapes) != 1:
            raise ValueError(
                f"{where}: q/k/v {leaf} shapes differ: {[tuple(a.shape) for a in arrays]}"
            )
        # Columns q | k | v along the output axis (last; stacked layers keep their leading axis).
        if all(isinstance(a, jax.ShapeDtypeStruct) for a in arrays):  # abstract trees stay abstract
            a = arrays[0]
            fused[leaf] = jax.ShapeDtypeStruct(
                a.shape[:-1] + (3 * a.shape[-1],), a.dtype, sharding=getattr(a, "sharding", None)
            )
        else:
            fused[leaf] = jnp.concatenate(arrays, axis=-1)
    out["qkv_proj"] = fused
    return out


def fuse_qkv_params(params: Mapping[str, Any], _path: str = "") -> dict:
    """Every ``self_attn`` subtree holding ``q_proj``/``k_proj``/``v_proj`` → one ``qkv_proj``.

    Works on a FALCON, Kosmos-2 or sub-tree, with per-layer or scan-stacked (L, W, W) kernels; the
    result is what a model with ``Kosmos2Config.fused_qkv=True`` expects. Trees already fused are
    returned unchanged (idempotent). Leaves are concatenated, so the input tree stays valid;
    ``jax.ShapeDtypeStruct`` leaves give the abstract fused tree.
    """
    out = {}
    for key, value in params.items():
        where = f"{_path}/{key}" if _path else str(key)
        if isinstance(value, Mapping):
            if key == "self_attn" and all(n in value for n in _QKV):
                out[key] = _fuse(value, where)
            else:
                out[key] = fuse_qkv_params(value, where)
        else:
            out[key] = value
    return out
