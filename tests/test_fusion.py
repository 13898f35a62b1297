"""The fusion registry: every variant against a float64 NumPy reference, zero-init, costs by
hand, the places that derive from the registry, and a throwaway variant added through it alone."""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import micro_config

from falcon_jax.convert.common import StateDict
from falcon_jax.convert.heads import convert_head
from falcon_jax.models import components, cost
from falcon_jax.models.head import HeadConfig, SpatialActionHead
from falcon_jax.models.head import fusion as F

D, DS, W0, W1, P, K, HEADS = 4, 6, 5, 3, 4, 2, 2
B, T = 2, 1


def tiny_head(fusion: str, **kw) -> HeadConfig:
    sizes = dict(
        feature_dim=D,
        spatial_dim=DS,
        adapter_widths=(W0, W1),
        cross_attention_heads=HEADS,
        vlm_tokens=K,
    )
    return HeadConfig.tiny(fusion=fusion, **{**sizes, **kw})


# ----------------------------------------------------------------------------- float64 reference

_erf = np.vectorize(math.erf)


def _gelu(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def _ln(x, p):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-5) * p["scale"] + p["bias"]


def _lin(x, p):
    return x @ p["kernel"] + p["bias"]


def ref_adapter(x, p):
    h = _ln(_lin(x, p["proj0_0"]), p["proj0_1"])
    h = _ln(_gelu(_lin(h, p["adapter_0"])), p["adapter_2"])
    h = _gelu(_lin(h, p["adapter_3"]))
    return _lin(h, p["proj1_0"])


def ref_mha(t, keys, p):
    """t (B, T, D), keys (B, T, N, D): softmax attention per head, then the output projection."""
    dh = D // HEADS
    q = _lin(t, p["q_proj"]).reshape(B, T, HEADS, dh)
    k = _lin(keys, p["k_proj"]).reshape(B, T, -1, HEADS, dh)
    v = _lin(keys, p["v_proj"]).reshape(B, T, -1, HEADS, dh)
    logits = np.einsum("bthd,btnhd->bthn", q, k) / math.sqrt(dh)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w = w / w.sum(-1, keepdims=True)
    out = np.einsum("bthn,btnhd->bthd", w, v).reshape(B, T, D)
    return t + _lin(out, p["out_proj"])


def ref_fused(name, t, spatial, p):
    """The fused feature of variant ``name`` (and the VLM tokens of ``vlm_tokens``)."""
    a = p["spatial_injector"]
    if name == "add":
        return t + ref_adapter(spatial.max(-2), a)
    if name == "film":
        s = ref_adapter(spatial.max(-2), a)
        gb = _lin(s, p["fusion"]["film"])
        gamma, beta = gb[..., :D], gb[..., D:]
        m = t * (1.0 + gamma) + beta
        g = 1.0 / (1.0 + np.exp(-_lin(np.concatenate([m, s], -1), p["fusion"]["gate"])))
        return g * m + (1.0 - g) * (t + s)
    if name == "cross_attention":
        return ref_mha(t, ref_adapter(spatial.max(-2), a)[:, :, None], p["fusion"])
    if name == "cross_attention_tokens":
        return ref_mha(t, ref_adapter(spatial, a), p["fusion"])
    if name == "vlm_tokens":
        groups = spatial.reshape(B, T, K, P // K, DS).max(-2)  # tokens 0–1, 2–3
        return t, ref_adapter(groups, a)
    raise KeyError(name)


def _dense(rng, i, o):
    return {"kernel": rng.normal(size=(i, o)), "bias": rng.normal(size=(o,))}


def explicit_params(name, seed=0):
    """float64 parameters for the adapter and the variant's module (nothing zero)."""
    rng = np.random.default_rng(seed)
    ln = lambda n: {"scale": 1.0 + 0.1 * rng.normal(size=(n,)), "bias": rng.normal(size=(n,))}  # noqa: E731
    p = {
        "spatial_injector": {
            "proj0_0": _dense(rng, DS, W0),
            "proj0_1": ln(W0),
            "adapter_0": _dense(rng, W0, W1),
            "adapter_2": ln(W1),
            "adapter_3": _dense(rng, W1, W1),
            "proj1_0": _dense(rng, W1, D),
        }
    }
    if name == "film":
        p["fusion"] = {"film": _dense(rng, D, 2 * D), "gate": _dense(rng, 2 * D, D)}
    if name.startswith("cross_attention"):
        p["fusion"] = {n: _dense(rng, D, D) for n in ("q_proj", "k_proj", "v_proj", "out_proj")}
    return p


def _f32(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), tree)


def _fuse(model, params, t, spatial):
    """``model.fuse`` on float32 copies of the float64 ``params`` / t (B, T, D) / spatial
    (B, T, P, DS); the head's fusion outputs ("fused", ...)."""
    return model.apply(
        {"params": _f32(params)},
        jnp.asarray(t, jnp.float32),
        jnp.asarray(spatial, jnp.float32),
        method=SpatialActionHead.fuse,
    )


def _inputs(seed=1):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(B, T, D)), rng.normal(size=(B, T, P, DS))


# ----------------------------------------------------------------------------- tests


def test_the_registered_variants():
    assert list(F.FUSIONS) == [
        "add",
        "film",
        "cross_attention",
        "cross_attention_tokens",
        "vlm_tokens",
    ]
    assert F.official_names() == ("add",)
    assert [n for n, v in F.FUSIONS.items() if v.feeds_vlm] == ["vlm_tokens"]
    assert [n for n, v in F.FUSIONS.items() if not v.identity_at_init] == ["vlm_tokens"]


@pytest.mark.parametrize("name", ["add", "film", "cross_attention", "cross_attention_tokens"])
def test_fused_feature_matches_the_float64_reference(name, highest_precision):
    t, spatial = _inputs()
    p = explicit_params(name)
    model = SpatialActionHead(tiny_head(name))
    out = _fuse(model, p, t, spatial)
    np.testing.assert_allclose(np.asarray(out["fused"]), ref_fused(name, t, spatial, p), atol=2e-5)
    assert set(p) == set(out_params(name))  # the tree holds exactly the adapter (+ module)


def out_params(name):
    shapes = jax.eval_shape(
        SpatialActionHead(tiny_head(name)).init,
        jax.random.PRNGKey(0),
        jnp.zeros((B, T, D)),
        jnp.zeros((B, T, P, DS)),
    )["params"]
    return {k for k in shapes if k in ("spatial_injector", "fusion")}


def test_pooled_cross_attention_has_one_key_so_the_query_does_not_matter(highest_precision):
    """One key per step: weight 1, f = t + W_o·(W_v·t~ + b_v) + b_o (the paper's definition)."""
    t, spatial = _inputs()
    p = explicit_params("cross_attention")
    s = ref_adapter(spatial.max(-2), p["spatial_injector"])
    by_hand = t + _lin(_lin(s, p["fusion"]["v_proj"]), p["fusion"]["out_proj"])
    model = SpatialActionHead(tiny_head("cross_attention"))
    fused = _fuse(model, p, t, spatial)["fused"]
    np.testing.assert_allclose(np.asarray(fused), by_hand, atol=2e-5)


def test_vlm_tokens_are_the_adapted_group_max_and_the_head_passes_t_act(highest_precision):
    t, spatial = _inputs()
    p = explicit_params("vlm_tokens")
    model = SpatialActionHead(tiny_head("vlm_tokens"))
    ref_t, ref_tokens = ref_fused("vlm_tokens", t, spatial, p)
    tokens = model.apply(
        {"params": _f32(p)}, jnp.asarray(spatial, jnp.float32), method=SpatialActionHead.vlm_tokens
    )
    assert tokens.shape == (B, T, K, D)
    np.testing.assert_allclose(np.asarray(tokens), ref_tokens, atol=2e-5)
    fused = _fuse(model, p, t, spatial)["fused"]
    np.testing.assert_array_equal(np.asarray(fused), np.asarray(t, np.float32))
    with pytest.raises(ValueError, match="only defined for a fusion that feeds the VLM, not 'add'"):
        SpatialActionHead(tiny_head("add")).apply(
            {"params": _f32(explicit_params("add"))},
            jnp.asarray(spatial, jnp.float32),
            method=SpatialActionHead.vlm_tokens,
        )


@pytest.mark.parametrize(
    "name", [n for n, v in F.FUSIONS.items() if v.identity_at_init and n != "add"]
)
def test_a_fresh_variant_equals_add_with_its_zero_adapter(name):
    t, spatial = (jnp.asarray(x, jnp.float32) for x in _inputs())
    fresh = SpatialActionHead(tiny_head(name))
    params = fresh.init(jax.random.PRNGKey(3), t, spatial)
    fused = fresh.apply(params, t, spatial, method=SpatialActionHead.fuse)["fused"]
    add = SpatialActionHead(tiny_head("add"))
    add_params = add.init(jax.random.PRNGKey(4), t, spatial)
    zero = jax.tree.map(jnp.zeros_like, add_params["params"]["spatial_injector"]["proj1_0"])
    assert (
        float(jnp.max(jnp.abs(add_params["params"]["spatial_injector"]["proj1_0"]["kernel"]))) == 0
    )
    add_params["params"]["spatial_injector"]["proj1_0"] = zero
    add_fused = add.apply(add_params, t, spatial, method=SpatialActionHead.fuse)["fused"]
    np.testing.assert_array_equal(np.asarray(fused), np.asarray(add_fused))
    np.testing.assert_array_equal(np.asarray(fused), np.asarray(t))


# Hand count, tiny_head: adapter per vector Ds·w0 + w0·w1 + w1·w1 + w1·D = 30 + 15 + 9 + 12 = 66
# MACs; steps = B·T = 6, P = 4 tokens per frame, K = 2, D = 4.
HAND_COST = {
    "add": (2 * 6 * 66, 0),  # 792
    # + film (D → 2D) and gate (2D → D): 2·6·(32 + 32) = 768
    "film": (792 + 768, 0),
    # + q, out: 2·6·16·2 = 384; k, v on 1 key: 2·6·1·16·2 = 384; QKᵀ + AV: 4·6·1·4 = 96
    "cross_attention": (792 + 384 + 384, 96),
    # adapter on 4 tokens: 2·6·4·66 = 3168; q, out 384; k, v on 4 keys 1536; attention 4·6·4·4
    "cross_attention_tokens": (3168 + 384 + 1536, 384),
    "vlm_tokens": (2 * 6 * 2 * 66, 0),  # the adapter on K = 2 tokens per step, no module
}


@pytest.mark.parametrize("name", list(HAND_COST))
def test_cost_of_every_variant_by_hand(name):
    assert F.fusion_cost(tiny_head(name), steps=6, tokens_per_frame=P) == HAND_COST[name]


def test_falcon_derives_vlm_tokens_and_the_cache_rule_from_the_registry():
    for name, v in F.FUSIONS.items():
        mc = micro_config(fusion=name)
        assert mc.spatial_into_vlm == v.feeds_vlm
        assert mc.extra_vlm_tokens == (2 if v.feeds_vlm else 0)  # micro_config: K = 2
    assert not micro_config(esm=False).spatial_into_vlm  # Kosmos-VLA-2D has no spatial tokens


def test_unknown_variant_and_unofficial_conversion_errors_name_the_registry():
    with pytest.raises(
        ValueError,
        match=r"head\.fusion must be one of the registered fusion variants \(add, film, "
        r"cross_attention, cross_attention_tokens, vlm_tokens\), got 'concat'",
    ):
        HeadConfig.tiny(fusion="concat")
    with pytest.raises(
        ValueError, match=r"official checkpoints use 'add' fusion; config asks for 'film'"
    ):
        convert_head(StateDict({}, source="x"), tiny_head("film"))
    with pytest.raises(
        ValueError, match="feature_dim 4 is not divisible by cross_attention_heads 3"
    ):
        tiny_head("cross_attention_tokens", cross_attention_heads=3)
    with pytest.raises(ValueError, match="fusion variant 'add' is already registered"):
        F.register(F.FUSIONS["add"])
    with pytest.raises(ValueError, match="neither fuses in the head"):
        F.FusionVariant("nothing", "t_act")


# ----------------------------------------------------------------------------- throwaway variant


class ScaleFusion(nn.Module):
    """f = t_act·(1 + w·t~), w (D,) initialised to ones."""

    @nn.compact
    def __call__(self, action_feature, adapted):
        w = self.param("w", nn.initializers.ones, (action_feature.shape[-1],))
        return action_feature * (1.0 + w * adapted)


@pytest.fixture
def scale_variant():
    v = F.register(
        F.FusionVariant(
            "scale_test",
            "t_act·(1 + w·t~)",
            module=lambda c: ScaleFusion(),
            cost=lambda head, steps, keys: (2.0 * steps * head.feature_dim, 0.0),
        )
    )
    yield v
    F.unregister("scale_test")


def test_a_throwaway_variant_through_the_registry_alone(scale_variant):
    t, spatial = _inputs()
    head = tiny_head("scale_test")
    model = SpatialActionHead(head)
    params = model.init(
        jax.random.PRNGKey(0), jnp.asarray(t, jnp.float32), jnp.zeros((B, T, P, DS))
    )
    assert params["params"]["fusion"]["w"].shape == (D,)
    p = explicit_params("add")
    p["fusion"] = {"w": np.array([0.5, -1.0, 2.0, 0.0])}
    out = model.apply(
        {"params": _f32({**params["params"], **p})},
        jnp.asarray(t, jnp.float32),
        jnp.asarray(spatial, jnp.float32),
    )
    s = ref_adapter(spatial.max(-2), p["spatial_injector"])
    np.testing.assert_allclose(
        np.asarray(out["fused"]), t * (1.0 + p["fusion"]["w"] * s), atol=2e-5
    )
    assert out["arm"].shape == (B, T, head.chunk, 6)
    # Its parameters are the "fusion" component; the FLOP model adds the declared cost to add's.
    assert components.component_of("head/fusion/w") == "fusion"
    mc = micro_config(fusion="scale_test")
    counts = components.count_by_component(components.abstract_params(mc))
    assert counts["fusion"] == 16  # micro_config: D = 16
    costs = cost.falcon_forward_cost(mc, batch=2, window=1, text_len=4, with_params=False)
    add = cost.falcon_forward_cost(micro_config(), batch=2, window=1, text_len=4, with_params=False)
    assert costs["adapter"].linear == add["adapter"].linear + 2.0 * 2 * 16
    assert costs["text_decoder"] == add["text_decoder"]


def test_unregistered_variant_is_gone():
    assert "scale_test" not in F.FUSIONS
    with pytest.raises(ValueError, match="got 'scale_test'"):
        tiny_head("scale_test")
