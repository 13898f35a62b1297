"""The fusion registry: how the action feature and the ESM spatial tokens combine.

Each variant is one :class:`FusionVariant` in :data:`FUSIONS`; the head's dispatch, the VLM
sequence length (``FalconConfig.extra_vlm_tokens``), the policy's feature-cache rule, the FLOP model
(:func:`fusion_cost`) and the converter's list of official variants all read it. Notation
(docs/model.md): ``t_act`` (B, T, D) the action feature, ``T_spl`` (B, T, P, Ds) the spatial tokens,
``D`` the adapter (official ``spatial_injector``, parameters ``head/spatial_injector/``, component
``adapter``), ``t~ = D(pool(T_spl))`` the pooled, adapted spatial feature (B, T, D).

- ``add`` (paper, official): ``f = t_act + t~``.
- ``film`` (paper, "FiLM-gated modulation"): ``(γ, β) = W_f·t~ + b_f``,
  ``m = t_act·(1 + γ) + β``, gate ``g = σ(W_g·[m; t~] + b_g)``,
  ``f = t_act + g·(m − t_act) + (1 − g)·t~`` — the gate blends the modulated action feature with
  the additive fusion ``t_act + t~``; with the zero-initialised adapter (``t~ = 0``) it is exactly
  ``t_act``.
- ``cross_attention`` (paper): ``f = t_act + W_o·MHA(q = t_act, k = v = t~)``, one key per step,
  ``W_o`` zero-initialised. With a single key the softmax weight is 1: ``f = t_act +
  W_o·(W_v·t~ + b_v) + b_o`` whatever the query, so ``q_proj`` / ``k_proj`` get no gradient.
- ``cross_attention_tokens`` (ours): as ``cross_attention`` over all P adapted tokens,
  ``k = v = D(T_spl)`` (P keys per step).
- ``vlm_tokens`` (paper, "FALCON_VLM-tokens"): the spatial tokens are max-pooled into K groups,
  adapted and inserted into the VLM sequence (before the action token); ``f = t_act``.

A variant's own parameters (its ``module``, built under the name :data:`PARAM_SCOPE`) live under
``head/fusion/``: the ``fusion`` component of ``falcon_jax.models.components``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.models.head.adapter import dense
from falcon_jax.nn.attention import dot_product_attention
from falcon_jax.nn.precision import canonical_dtype

if TYPE_CHECKING:
    from falcon_jax.models.head.config import HeadConfig

# The head's attribute (and parameter subtree) holding a variant's module: head/fusion/...
PARAM_SCOPE = "fusion"


# ----------------------------------------------------------------------------- adapter inputs


def pool_tokens(tokens: jax.Array, how: str) -> jax.Array:
    """(B, T, P, Ds) → (B, T, Ds) max or mean over the P spatial tokens."""
    if how == "max":
        return jnp.max(tokens, axis=-2)
    if how == "mean":
        return jnp.mean(tokens.astype(jnp.float32), axis=-2).astype(tokens.dtype)
    raise ValueError(f"unknown pooling {how!r}")


def pool_to_k_tokens(tokens: jax.Array, k: int) -> jax.Array:
    """(B, T, P, Ds) → (B, T, K, Ds): max over K contiguous groups of P/K tokens (AdaptiveMaxPool1d)."""
    p = tokens.shape[-2]
    if p % k:
        raise ValueError(f"vlm_tokens fusion: {p} spatial tokens are not divisible into {k} groups")
    return jnp.max(tokens.reshape(*tokens.shape[:-2], k, p // k, tokens.shape[-1]), axis=-2)


@dataclasses.dataclass(frozen=True)
class AdapterInput:
    """What the adapter sees of the spatial tokens (B, T, P, Ds).

    Attributes:
      select: ``(tokens, head config) → (B, T, Ds)`` or ``(B, T, N, Ds)``.
      count: ``(head config, P) → N`` vectors per step (1 for a pooled feature).
      pooled: ``select`` returns one vector per step (the head reports it as ``spatial_feat``).
    """

    select: Callable[[jax.Array, Any], jax.Array]
    count: Callable[[Any, int], int]
    pooled: bool = False


ADAPTER_INPUTS: dict[str, AdapterInput] = {
    "pooled": AdapterInput(
        lambda t, c: pool_tokens(t, c.spatial_pooling), lambda c, p: 1, pooled=True
    ),
    "tokens": AdapterInput(lambda t, c: t, lambda c, p: p),
    "k_tokens": AdapterInput(
        lambda t, c: pool_to_k_tokens(t, c.vlm_tokens), lambda c, p: c.vlm_tokens
    ),
}


# ----------------------------------------------------------------------------- modules


class AddFusion(nn.Module):
    """``f = t_act + t~``: (B, T, D), (B, T, D) → (B, T, D); no parameters."""

    @nn.compact
    def __call__(self, action_feature: jax.Array, adapted: jax.Array) -> jax.Array:
        return action_feature + adapted.astype(action_feature.dtype)


class GatedFiLMFusion(nn.Module):
    """FiLM-gated modulation (module docstring): (B, T, D), (B, T, D) → (B, T, D).

    Parameters: ``film`` (D → 2D: γ then β) and ``gate`` (2D → D), xavier-uniform, zero bias.
    """

    dtype: Any = "float32"
    param_dtype: Any = "float32"

    @nn.compact
    def __call__(self, action_feature: jax.Array, adapted: jax.Array) -> jax.Array:
        dt, pdt = canonical_dtype(self.dtype), canonical_dtype(self.param_dtype)
        d = action_feature.shape[-1]
        gamma, beta = jnp.split(dense(2 * d, "film", dt, pdt)(adapted).astype(jnp.float32), 2, -1)
        x = action_feature.astype(jnp.float32)
        spatial = adapted.astype(jnp.float32)
        modulated = x * (1.0 + gamma) + beta
        gate_in = jnp.concatenate([modulated, spatial], axis=-1).astype(dt)
        gate = jax.nn.sigmoid(dense(d, "gate", dt, pdt)(gate_in).astype(jnp.float32))
        # Written as a residual so that t~ = 0 gives exactly t_act (m − x = 0, (1 − g)·0 = 0).
        fused = x + gate * (modulated - x) + (1.0 - gate) * spatial
        return fused.astype(action_feature.dtype)


class CrossAttentionFusion(nn.Module):
    """``t_act + W_o·MHA(q = t_act, k = v = keys)``: (B, T, D), keys (B, T, D) (one per step) or
    (B, T, N, D) → (B, T, D). Parameters ``q_proj``, ``k_proj``, ``v_proj``, ``out_proj`` (zero)."""

    num_heads: int
    dtype: Any = "float32"
    param_dtype: Any = "float32"

    @nn.compact
    def __call__(self, action_feature: jax.Array, keys: jax.Array) -> jax.Array:
        dt, pdt = canonical_dtype(self.dtype), canonical_dtype(self.param_dtype)
        if keys.ndim == 3:
            keys = keys[:, :, None]
        b, t, d = action_feature.shape
        n, h = keys.shape[-2], self.num_heads
        q = dense(d, "q_proj", dt, pdt)(action_feature).reshape(b * t, 1, h, d // h)
        k = dense(d, "k_proj", dt, pdt)(keys).reshape(b * t, n, h, d // h)
        v = dense(d, "v_proj", dt, pdt)(keys).reshape(b * t, n, h, d // h)
        out = dot_product_attention(q, k, v, implementation="xla").reshape(b, t, d)
        update = dense(d, "out_proj", dt, pdt, zero=True)(out)
        return action_feature + update.astype(action_feature.dtype)


# ----------------------------------------------------------------------------- costs


def no_cost(head: HeadConfig, steps: int, keys: int) -> tuple[float, float]:
    """A parameter-free fusion: no matmul FLOPs (element-wise work is not counted)."""
    return 0.0, 0.0


def film_cost(head: HeadConfig, steps: int, keys: int) -> tuple[float, float]:
    """``film`` (D → 2D) and ``gate`` (2D → D) per step."""
    d = head.feature_dim
    return 2.0 * steps * (d * 2 * d + 2 * d * d), 0.0


def cross_attention_cost(head: HeadConfig, steps: int, keys: int) -> tuple[float, float]:
    """q / out projections per step, k / v per key; QKᵀ and AV: 2·keys·D each per step."""
    d = head.feature_dim
    return 2.0 * steps * d * d * 2 + 2.0 * steps * keys * d * d * 2, 4.0 * steps * keys * d


def _check_heads(head: HeadConfig) -> None:
    if head.feature_dim % head.cross_attention_heads:
        raise ValueError(
            f"head.fusion={head.fusion!r}: feature_dim {head.feature_dim} is not divisible by "
            f"cross_attention_heads {head.cross_attention_heads}"
        )


# ----------------------------------------------------------------------------- registry


@dataclasses.dataclass(frozen=True)
class FusionVariant:
    """One fusion variant.

    Attributes:
      name: the value of ``HeadConfig.fusion``.
      formula: the fused feature, one line (docs and messages).
      adapter_input: key of :data:`ADAPTER_INPUTS`: what the adapter sees.
      module: ``head config → nn.Module`` called as ``module(t_act (B, T, D), adapted) → f (B, T, D)``
        and built under :data:`PARAM_SCOPE`; ``None``: ``f = t_act`` (the spatial tokens go to the
        VLM instead).
      feeds_vlm: the adapted tokens are inserted into the VLM sequence (a frame's action feature
        then depends on its window, so the policy cannot cache it).
      adapter_zero_init: the adapter's last layer starts at zero (off where the module's own output
        layer is zero, else both would get zero gradient).
      identity_at_init: a fresh model computes ``f = t_act`` (equals Kosmos-VLA-2D).
      official: the official release implements it (the converter accepts only these).
      cost: ``(head config, steps B·T, keys per step) → (linear, attention)`` FLOPs of ``module``
        (the adapter's are counted by :func:`fusion_cost` from ``adapter_input``).
      check: optional ``head config → None`` raising ValueError on a bad combination.
    """

    name: str
    formula: str
    adapter_input: str = "pooled"
    module: Callable[[Any], nn.Module] | None = None
    feeds_vlm: bool = False
    adapter_zero_init: bool = True
    identity_at_init: bool = True
    official: bool = False
    cost: Callable[[Any, int, int], tuple[float, float]] = no_cost
    check: Callable[[Any], None] | None = None

    def __post_init__(self):
        if self.adapter_input not in ADAPTER_INPUTS:
            raise ValueError(
                f"fusion variant {self.name!r}: adapter_input must be one of "
                f"{sorted(ADAPTER_INPUTS)}, got {self.adapter_input!r}"
            )
        if self.module is None and not self.feeds_vlm:
            raise ValueError(
                f"fusion variant {self.name!r} neither fuses in the head (module) nor feeds the VLM"
            )


FUSIONS: dict[str, FusionVariant] = {}


def register(v: FusionVariant) -> FusionVariant:
    """Adds ``v`` to :data:`FUSIONS` (ValueError if its name is taken)."""
    if v.name in FUSIONS:
        raise ValueError(f"fusion variant {v.name!r} is already registered")
    FUSIONS[v.name] = v
    return v


def unregister(name: str) -> None:
    """Removes a variant (tests that register a throwaway one)."""
    variant(name)
    del FUSIONS[name]


def variant(name: str, where: str = "head.fusion") -> FusionVariant:
    """The registered variant ``name``.

    Raises:
      ValueError: naming ``where``, the unknown name and the registered ones.
    """
    if name not in FUSIONS:
        raise ValueError(
            f"{where} must be one of the registered fusion variants ({', '.join(FUSIONS)}), "
            f"got {name!r}"
        )
    return FUSIONS[name]


def official_names() -> tuple[str, ...]:
    """The variants the official release implements."""
    return tuple(n for n, v in FUSIONS.items() if v.official)


def fusion_cost(head: HeadConfig, *, steps: int, tokens_per_frame: int) -> tuple[float, float]:
    """(linear, attention) FLOPs of the adapter and the fusion of ``steps`` (B·T) head steps.

    Args:
      head: the head config (its ``fusion`` names the variant).
      steps: head steps B·T (a frame's spatial tokens are adapted once per step it appears in).
      tokens_per_frame: P spatial tokens per frame.
    """
    v = variant(head.fusion)
    per_step = ADAPTER_INPUTS[v.adapter_input].count(head, tokens_per_frame)
    w0, w1 = head.adapter_widths
    widths = head.spatial_dim * w0 + w0 * w1 + w1 * w1 + w1 * head.feature_dim
    linear, attention = v.cost(head, steps, per_step)
    return 2.0 * steps * per_step * widths + linear, attention


def _kw(c) -> dict:
    return dict(dtype=c.dtype, param_dtype=c.param_dtype)


def _cross_attention_variant(name: str, formula: str, adapter_input: str) -> FusionVariant:
    """A :class:`CrossAttentionFusion` variant; the two differ only in what the adapter reads."""
    return FusionVariant(
        name,
        formula,
        adapter_input=adapter_input,
        module=lambda c: CrossAttentionFusion(c.cross_attention_heads, **_kw(c)),
        adapter_zero_init=False,
        cost=cross_attention_cost,
        check=_check_heads,
    )


register(
    FusionVariant("add", "t_act + D(pool(T_spl))", module=lambda c: AddFusion(), official=True)
)
register(
    FusionVariant(
        "film",
        "t_act + g·(m − t_act) + (1 − g)·t~, m = t_act·(1 + γ) + β, (γ, β) = W_f·t~, "
        "g = σ(W_g·[m; t~])",
        module=lambda c: GatedFiLMFusion(**_kw(c)),
        cost=film_cost,
    )
)
register(
    _cross_attention_variant(
        "cross_attention", "t_act + W_o·MHA(q = t_act, k = v = D(pool(T_spl)))", "pooled"
    )
)
register(
    _cross_attention_variant(
        "cross_attention_tokens",
        "t_act + W_o·MHA(q = t_act, k = v = D(T_spl)) over all P tokens",
        "tokens",
    )
)
register(
    FusionVariant(
        "vlm_tokens",
        "t_act; D(K-group max-pool of T_spl) inserted into the VLM sequence",
        adapter_input="k_tokens",
        feeds_vlm=True,
        identity_at_init=False,  # zero tokens still occupy sequence positions
    )
)
