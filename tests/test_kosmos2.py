"""Kosmos-2 in Flax against HF transformers (torch CPU): HF layout, FALCON layout, config, sizes."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import torch
import transformers

from falcon_jax.convert.kosmos2 import load_kosmos2
from falcon_jax.models.vlm.config import Kosmos2Config, Kosmos2TextConfig, Kosmos2VisionConfig
from falcon_jax.models.vlm.kosmos2 import (
    Kosmos2,
    dummy_inputs,
    init_kosmos2_params,
    kosmos2_param_count,
)
from falcon_jax.models.vlm.preprocess import CLIP_MEAN, CLIP_STD, clip_normalize
from falcon_jax.models.vlm.sequence import build_falcon_sequence, gather_positions

SECOND_CONFIG = Kosmos2Config(
    vision=Kosmos2VisionConfig(
        width=24, layers=3, heads=2, mlp_dim=40, image_size=42, patch_size=14
    ),
    text=Kosmos2TextConfig(
        vocab_size=300, width=40, layers=3, heads=5, ffn_dim=72, max_position_embeddings=64
    ),
    latent_query_num=3,
)
CASES = [
    pytest.param(Kosmos2Config.tiny(), 0, id="tiny-seed0"),
    pytest.param(SECOND_CONFIG, 1, id="second-seed1"),
    pytest.param(Kosmos2Config.tiny(latent_query_num=6), 2, id="tiny6-seed2"),
]


def random_hf_model(config: Kosmos2Config, seed: int):
    """HF Kosmos2ForConditionalGeneration with every parameter random (LayerNorms around 1)."""
    torch.manual_seed(seed)
    model = transformers.Kosmos2ForConditionalGeneration(
        transformers.Kosmos2Config(**config.to_hf())
    ).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            is_norm_weight = (
                "norm" in name or "layrnorm" in name or "_ln" in name
            ) and name.endswith("weight")
            p.copy_(
                torch.randn_like(p) * (0.3 if p.ndim > 1 else 0.5)
                + (1.0 if is_norm_weight else 0.0)
            )
    return model


def relative_error(got, ref) -> float:
    return float(
        np.max(np.abs(np.asarray(got) - np.asarray(ref))) / np.max(np.abs(np.asarray(ref)))
    )


def hf_processor_batch(config: Kosmos2Config, lengths, rng):
    """Right-padded rows laid out as Kosmos2Processor does: <s> <image> [M image slots] </image> text </s>."""
    m, pad = config.num_image_tokens, config.text.pad_token_id
    length = max(lengths)
    ids = np.full((len(lengths), length), pad, np.int64)
    mask = np.zeros_like(ids)
    image_mask = np.zeros_like(ids)
    for row, n in enumerate(lengths):
        assert n >= m + 4
        ids[row, :n] = rng.integers(5, config.text.vocab_size, n)
        ids[row, 0], ids[row, n - 1] = config.text.bos_token_id, config.text.eos_token_id
        ids[row, 2 : 2 + m] = np.arange(4, 4 + m)  # first_image_token_id = unk + 1
        mask[row, :n] = 1
        image_mask[row, 2 : 2 + m] = 1
    return ids, mask, image_mask


@pytest.mark.parametrize("config,seed", CASES)
def test_hf_layout_matches_transformers(config, seed, highest_precision):
    hf = random_hf_model(config, seed)
    ours = load_kosmos2(dict(hf.state_dict()), hf.config.to_dict())
    assert ours.config == dataclasses.replace(config)
    rng = np.random.default_rng(seed)
    m = config.num_image_tokens
    ids, mask, image_mask = hf_processor_batch(config, [m + 9, m + 6, m + 4], rng)
    pixels = rng.standard_normal((3, 3, config.image_size, config.image_size)).astype(np.float32)
    with torch.no_grad():
        out = hf(
            pixel_values=torch.tensor(pixels),
            input_ids=torch.tensor(ids),
            attention_mask=torch.tensor(mask),
            image_embeds_position_mask=torch.tensor(image_mask),
            output_hidden_states=True,
        )
    ref = out.hidden_states[-1].numpy()
    got = ours(pixels, ids, mask, image_mask)
    assert got.shape == ref.shape and got.dtype == np.float32
    assert relative_error(got, ref) <= 1e-5
    # The tied LM head (no parameter of its own) reproduces HF's logits.
    logits = jax.jit(
        lambda h: ours.module.apply({"params": ours.params}, h, method=Kosmos2.logits)
    )(got)
    assert relative_error(logits, out.logits.numpy()) <= 1e-5


def official_falcon_forward(hf, ids, mask, static, wrist, action_token, num_action):
    """What ``BaseRoboVLM.forward_continuous`` does with HF Kosmos-2 (falcon_official.md §1.4)."""

    def insert(x, feats, attn, idx):
        x = torch.cat([x[:, :idx], feats, x[:, idx:]], dim=1)
        attn = torch.cat(
            [attn[:, :idx], torch.ones(feats.shape[:2], dtype=attn.dtype), attn[:, idx:]], dim=1
        )
        return x, attn

    with torch.no_grad():
        embeds = hf.text_model.model.embed_tokens(torch.tensor(ids))
        attn = torch.tensor(mask).long()
        static_tokens = hf.get_image_features(torch.tensor(static)).pooler_output
        wrist_tokens = hf.get_image_features(torch.tensor(wrist)).pooler_output
        x, attn = insert(embeds, static_tokens, attn, 1)  # static after BOS ...
        x, attn = insert(x, wrist_tokens, attn, 1)  # ... then wrist after BOS, before static
        at = x.shape[1] - 1  # eos_offset = 1: one before the last position
        tokens = torch.tensor(action_token).expand(x.shape[0], num_action, -1)
        x, attn = insert(x, tokens, attn, at)
        out = hf.text_model(
            inputs_embeds=x, attention_mask=attn, output_hidden_states=True
        ).hidden_states[-1]
    return (
        out.numpy(),
        attn.numpy().astype(bool),
        out[:, at : at + num_action].numpy(),
        static_tokens.numpy(),
    )


@pytest.mark.parametrize("config,seed", CASES)
def test_falcon_layout_matches_official_construction(config, seed, highest_precision):
    hf = random_hf_model(config, seed)
    ours = load_kosmos2(dict(hf.state_dict()), hf.config.to_dict())
    rng = np.random.default_rng(100 + seed)
    lengths, num_action = [8, 5, 3], 1
    ids = np.full((3, max(lengths)), config.text.pad_token_id, np.int64)
    for row, n in enumerate(lengths):
        ids[row, :n] = rng.integers(5, config.text.vocab_size, n)
        ids[row, 0], ids[row, n - 1] = config.text.bos_token_id, config.text.eos_token_id
    mask = np.arange(ids.shape[1])[None] < np.asarray(lengths)[:, None]
    shape = (3, 3, config.image_size, config.image_size)
    static, wrist = (rng.standard_normal(shape).astype(np.float32) for _ in range(2))
    action_token = rng.standard_normal((config.embed_dim,)).astype(np.float32)
    ref, ref_mask, ref_action, ref_static = official_falcon_forward(
        hf, ids, mask, static, wrist, action_token, num_action
    )

    model, params = Kosmos2(config), {"params": ours.params}

    @jax.jit
    def forward(ids, mask, static, wrist):
        encode = lambda px: model.apply(
            params, px.transpose(0, 2, 3, 1), method=Kosmos2.encode_images
        )  # noqa
        tokens = model.apply(params, ids, method=Kosmos2.embed_tokens)
        static_tokens, wrist_tokens = encode(static), encode(wrist)
        acts = jnp.broadcast_to(action_token, (ids.shape[0], num_action, config.embed_dim))
        seq, attn, pos = build_falcon_sequence(
            tokens, mask, [wrist_tokens, static_tokens], acts, "official"
        )
        hidden = model.apply(params, seq, attn, method=Kosmos2.decode)
        return hidden, attn, gather_positions(hidden, pos), static_tokens

    hidden, attn, action, static_tokens = forward(ids.astype(np.int32), mask, static, wrist)
    assert relative_error(static_tokens, ref_static) <= 1e-5
    np.testing.assert_array_equal(np.asarray(attn), ref_mask)
    assert relative_error(hidden, ref) <= 1e-5
    assert relative_error(action, ref_action) <= 1e-5


@pytest.fixture(scope="module")
def tiny_params():
    config = Kosmos2Config.tiny()
    return config, init_kosmos2_params(config, jax.random.key(0))


def test_dropout_remat_and_bf16(tiny_params, highest_precision):
    config, params = tiny_params
    model = Kosmos2(config)
    inputs = dummy_inputs(config, batch=2)

    @functools.partial(jax.jit, static_argnames="deterministic")
    def run(key, deterministic):
        rngs = None if deterministic else {"dropout": key}  # no rng needed at eval time
        return model.apply(params, *inputs, deterministic=deterministic, rngs=rngs)

    k1, k2 = jax.random.key(1), jax.random.key(2)
    ref = np.asarray(run(None, True))
    train = np.asarray(run(k1, False))
    np.testing.assert_array_equal(train, np.asarray(run(k1, False)))
    assert np.abs(train - np.asarray(run(k2, False))).max() > 1e-3
    assert np.abs(train - ref).max() > 1e-3
    with pytest.raises(Exception, match="dropout"):
        jax.eval_shape(lambda: model.apply(params, *inputs, deterministic=False))

    # remat recomputes each scanned block in the backward pass without changing gradients; bf16
    # matmuls keep LayerNorm / softmax / residual stream in float32. (Both on the text stack: the
    # vision tower uses the same scan / precision helpers.)
    embeds = jax.random.normal(jax.random.key(3), (2, 7, config.embed_dim))
    text_mask = jnp.arange(7)[None] < jnp.array([[7], [4]])

    def hidden(p, cfg):
        return Kosmos2(cfg).apply(p, embeds, text_mask, method=Kosmos2.decode)

    def loss(p, cfg):
        return jnp.sum(hidden(p, cfg) ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    (v_ref, g_ref), (v_remat, g_remat) = (
        value_and_grad(params, config),
        value_and_grad(params, dataclasses.replace(config, remat=True)),
    )
    np.testing.assert_allclose(float(v_ref), float(v_remat), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g_remat)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    bf16 = jax.jit(hidden, static_argnums=1)(params, dataclasses.replace(config, dtype="bfloat16"))
    f32 = jax.jit(hidden, static_argnums=1)(params, config)
    assert bf16.dtype == jnp.float32 and np.isfinite(np.asarray(bf16)).all()
    assert 0 < relative_error(bf16, f32) < 5e-2


def test_input_validation(tiny_params):
    config, params = tiny_params
    model = Kosmos2(config)
    pixels, ids, mask, image_mask = dummy_inputs(config)
    with pytest.raises(
        ValueError,
        match=r"pixel_values: expected \(N, 28, 28, 3\) channels-last, got \(1, 3, 28, 28\)",
    ):
        model.apply(params, jnp.zeros((1, 3, 28, 28)), method=Kosmos2.encode_images)
    with pytest.raises(ValueError, match=r"exactly 4 image positions, got \[3\]"):
        model.apply(params, pixels, ids, mask, image_mask.at[0, 1].set(False))
    with pytest.raises(ValueError, match=r"input_ids: values must lie in \[0, 1200\)"):
        model.apply(params, ids.at[0, 2].set(1200), method=Kosmos2.embed_tokens)
    with pytest.raises(ValueError, match=r"attention_mask: expected \(1, 6\)"):
        model.apply(params, jnp.zeros((1, 6, 32)), mask[:, :5], method=Kosmos2.decode)


def test_config_constructors_and_hf_round_trip():
    full = Kosmos2Config.full()
    assert (full.image_size, full.num_image_tokens, full.embed_dim) == (224, 64, 2048)
    assert (full.vision.width, full.vision.layers, full.vision.heads, full.vision.mlp_dim) == (
        1024,
        24,
        16,
        4096,
    )
    t = full.text
    assert (t.vocab_size, t.width, t.layers, t.heads, t.ffn_dim) == (65037, 2048, 24, 32, 8192)
    assert (t.pad_token_id, t.bos_token_id, t.eos_token_id, t.dropout, t.attention_dropout) == (
        1,
        0,
        2,
        0.1,
        0.1,
    )
    assert t.embed_scale == pytest.approx(2048**0.5)
    assert Kosmos2Config.from_hf(transformers.Kosmos2Config().to_dict()) == full
    for cfg in (full, Kosmos2Config.tiny(), SECOND_CONFIG):
        assert Kosmos2Config.from_dict(cfg.to_dict()) == cfg
        assert Kosmos2Config.from_hf(transformers.Kosmos2Config(**cfg.to_hf()).to_dict()) == cfg
    assert (
        Kosmos2Config.from_dict(ml_collections.ConfigDict(Kosmos2Config.tiny().to_dict()))
        == Kosmos2Config.tiny()
    )
    with pytest.raises(ValueError, match=r"Kosmos2Config.text: unknown keys \['widht'\]"):
        Kosmos2Config.from_dict({"text": {"widht": 8}})
    with pytest.raises(ValueError, match=r"Kosmos2Config: unknown keys \['latent_queries'\]"):
        Kosmos2Config.from_dict({"latent_queries": 8})
    bad = transformers.Kosmos2Config(text_config={"activation_function": "relu"}).to_dict()
    with pytest.raises(
        ValueError, match="text_config.activation_function = 'relu' is not supported"
    ):
        Kosmos2Config.from_hf(bad)
    with pytest.raises(ValueError, match="not divisible"):
        Kosmos2TextConfig(width=30, heads=4)


def test_clip_normalize_matches_the_official_transform():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 5, 4, 3), dtype=np.uint8)
    mean, std = np.array(CLIP_MEAN), np.array(CLIP_STD)
    expected = (images.astype(np.float64) / 255.0 - mean) / std
    np.testing.assert_allclose(np.asarray(clip_normalize(images)), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(clip_normalize(images / 255.0)), expected, rtol=1e-5, atol=1e-5
    )
    with pytest.raises(
        ValueError, match=r"expected \(\.\.\., H, W, 3\) RGB channels-last, got \(2, 3, 5, 4\)"
    ):
        clip_normalize(images.transpose(0, 3, 1, 2))


def test_full_size_parameter_count():
    assert kosmos2_param_count(Kosmos2Config.full()) == 1_664_485_376


def test_fused_qkv_serving_layout_computes_the_same_model(tiny_params, highest_precision):
    """``fuse_qkv_params`` + ``fused_qkv=True``: one (W, 3W) projection per self-attention, the
    same outputs; the connector's cross-attention keeps q/k/v; bad trees are named."""
    from falcon_jax.models.vlm import fuse_qkv_params

    config, params = tiny_params
    fused_config = dataclasses.replace(config, fused_qkv=True)
    fused = fuse_qkv_params(params)
    w = config.text.width
    text_attn = fused["params"]["text_model"]["layers"]["self_attn"]
    assert "q_proj" not in text_attn and text_attn["qkv_proj"]["kernel"].shape == (
        config.text.layers,
        w,
        3 * w,
    )
    src = params["params"]["text_model"]["layers"]["self_attn"]
    np.testing.assert_array_equal(
        np.asarray(text_attn["qkv_proj"]["kernel"][..., w : 2 * w]),
        np.asarray(src["k_proj"]["kernel"]),
    )
    assert "qkv_proj" in fused["params"]["vision_model"]["layers"]["self_attn"]
    assert "q_proj" in fused["params"]["image_to_text_projection"]["x_attn"]  # cross-attention
    assert jax.tree.structure(fuse_qkv_params(fused)) == jax.tree.structure(fused)  # idempotent
    abstract = fuse_qkv_params(jax.eval_shape(lambda: params))
    assert jax.tree.map(lambda x: (x.shape, x.dtype), abstract) == jax.tree.map(
        lambda x: (x.shape, x.dtype), fused
    )

    inputs = dummy_inputs(config, batch=2)
    ref = jax.jit(Kosmos2(config).apply)(params, *inputs)
    got = jax.jit(Kosmos2(fused_config).apply)(fused, *inputs)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-5, atol=1e-5)

    broken = jax.tree.map(lambda x: x, params)
    broken["params"]["text_model"]["layers"]["self_attn"]["v_proj"] = {
        "kernel": src["v_proj"]["kernel"]
    }
    with pytest.raises(
        ValueError,
        match=r"params/text_model/layers/self_attn: q/k/v projections must all have a 'bias'",
    ):
        fuse_qkv_params(broken)
