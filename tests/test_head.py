"""Spatial-Enhanced Action Head: official parity (fixtures), variants, zero-init, losses."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from falcon_jax.convert.common import StateDict
from falcon_jax.convert.heads import convert_head, head_config_from_official
from falcon_jax.models.head import HeadConfig, SpatialActionHead
from falcon_jax.models.head import fusion as fusion_registry
from falcon_jax.models.losses import action_loss


@pytest.fixture(scope="module")
def fx(fixtures_dir):
    head = load_file(str(fixtures_dir / "head.safetensors"))
    esm = load_file(str(fixtures_dir / "esm.safetensors"))
    meta = json.load(open(fixtures_dir / "head.json"))
    return head, esm, meta


def _load(head, meta, which):
    prefix = f"params.{which}."
    tensors = {k[len(prefix) :]: v for k, v in head.items() if k.startswith(prefix)}
    hp = meta["hyperparameters"]["FCDecoder_ESM" if which == "fc" else "LSTMDecoder_ESM"]
    cfg = head_config_from_official(hp, {k: v.shape for k, v in tensors.items()})
    sd = StateDict(tensors, source=f"head.safetensors:{which}")
    params = convert_head(sd, cfg)
    sd.finish()
    return cfg, {"params": params}


def _atol(meta, name):
    return meta["tensors"][name]["deviation"]["recommended"]["atol"]


def _assert_matches(got, head, meta, prefix, names):
    """Each ``got[ours]`` has the shape of the stored ``{prefix}.{theirs}`` and lies within its
    recommended atol; ``names``: a name where both agree, else an (ours, theirs) pair."""
    for name in names:
        ours, theirs = (name, name) if isinstance(name, str) else name
        ref = head[f"{prefix}.{theirs}"]
        value = np.asarray(got[ours])
        assert value.shape == ref.shape, ours
        np.testing.assert_allclose(
            value, ref, rtol=0, atol=_atol(meta, f"{prefix}.{theirs}"), err_msg=ours
        )


@pytest.mark.parametrize("case", ["rgb", "depth", "depth_cam"])
def test_fc_head_matches_official(fx, case, highest_precision):
    head, esm, meta = fx
    cfg, params = _load(head, meta, "fc")
    assert cfg.spatial_pooling == "max" and cfg.predictor == "mlp"
    tok = head["inputs.tok_seq"][:, :, 0]  # (B, T, 1, D) → (B, T, D), latent = 1
    spatial = esm[f"outputs.{case}.spatial_tokens"]
    out = jax.jit(SpatialActionHead(cfg).apply)(params, tok, spatial)
    fc_outputs = ["spatial_feat", "spatial_feat_adapted", "fused", "mlp_out", "arm", "gripper"]
    _assert_matches(out, head, meta, f"outputs.fc.{case}", fc_outputs)
    losses = action_loss(
        out["arm"],
        out["gripper"],
        head["inputs.labels_arm"],
        head["inputs.labels_gripper"],
        head["inputs.labels_mask"].astype(bool),
    )
    loss_names = ["loss_arm", "loss_gripper", "acc_gripper", ("loss", "loss_total")]
    _assert_matches(losses, head, meta, f"outputs.fc.{case}", loss_names)


def test_lstm_head_training_path_matches_official(fx, highest_precision):
    head, esm, meta = fx
    cfg, params = _load(head, meta, "lstm")
    assert cfg.spatial_pooling == "mean" and cfg.window == 2 and cfg.lstm_layers == 4
    tok = head["inputs.tok_seq"][:, :, 0]
    out = jax.jit(SpatialActionHead(cfg).apply)(params, tok, esm["outputs.rgb.spatial_tokens"])
    h_n, c_n = out["state"]
    got = dict(out, h_n=h_n, c_n=c_n)
    lstm_outputs = "spatial_feat spatial_feat_adapted fused rnn_out h_n c_n arm gripper".split()
    _assert_matches(got, head, meta, "outputs.lstm.train", lstm_outputs)


def test_converter_rejects_missing_and_misshaped_keys(fx):
    head, _, meta = fx
    prefix = "params.fc."
    tensors = {k[len(prefix) :]: v for k, v in head.items() if k.startswith(prefix)}
    cfg = head_config_from_official(
        meta["hyperparameters"]["FCDecoder_ESM"], {k: v.shape for k, v in tensors.items()}
    )
    broken = dict(tensors)
    del broken["gripper.mlp.4.bias"]
    with pytest.raises(ValueError, match=r"missing key 'gripper\.mlp\.4\.bias'"):
        convert_head(StateDict(broken, source="fc"), cfg)
    broken = dict(tensors, **{"actions.mlp.6.bias": np.zeros(5, np.float32)})
    with pytest.raises(
        ValueError, match=r"actions\.mlp\.6\.bias' has shape \(5,\), expected \(18,\)"
    ):
        convert_head(StateDict(broken, source="fc"), cfg)
    extra = dict(tensors, **{"spatial_injector.extra.weight": np.zeros(3, np.float32)})
    sd = StateDict(extra, source="fc")
    convert_head(sd, cfg)
    with pytest.raises(ValueError, match=r"unmapped keys: spatial_injector\.extra\.weight"):
        sd.finish()


VARIANTS = [(p, f) for p in ("mlp", "lstm") for f in fusion_registry.FUSIONS]


@pytest.mark.parametrize("predictor,fusion", VARIANTS)
def test_every_variant_runs_forward_and_backward(predictor, fusion):
    cfg = HeadConfig.tiny(
        predictor=predictor, fusion=fusion, window=2 if predictor == "lstm" else 1
    )
    model = SpatialActionHead(cfg)
    rng = np.random.default_rng(0)
    feat = jnp.asarray(rng.normal(size=(2, 2, 32)), jnp.float32)
    spatial = jnp.asarray(rng.normal(size=(2, 2, 16, 128)), jnp.float32)
    params = model.init(jax.random.PRNGKey(0), feat, spatial)
    labels = jnp.asarray(rng.uniform(-1, 1, size=(2, 2, 3, 6)), jnp.float32)
    grip = jnp.asarray(rng.integers(0, 2, size=(2, 2, 3)), jnp.float32)
    mask = jnp.asarray([[[1, 1, 0], [1, 1, 1]], [[1, 0, 0], [1, 1, 1]]], bool)

    def loss(p):
        out = model.apply(p, feat, spatial)
        assert out["arm"].shape == (2, 2, 3, 6) and out["gripper"].shape == (2, 2, 3, 1)
        return action_loss(out["arm"], out["gripper"], labels, grip, mask)["loss"]

    value, grads = jax.value_and_grad(loss)(params)
    assert np.isfinite(float(value))
    assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(grads))
    assert float(jnp.max(jnp.abs(model.apply(params, feat, spatial)["arm"]))) <= 1.0
    if fusion == "vlm_tokens":
        toks = model.apply(params, spatial, method=SpatialActionHead.vlm_tokens)
        assert toks.shape == (2, 2, cfg.vlm_tokens, 32)


@pytest.mark.parametrize(
    "fusion", [n for n, v in fusion_registry.FUSIONS.items() if v.identity_at_init]
)
def test_zero_init_adapter_reproduces_the_2d_head_and_moves_after_one_step(fusion):
    cfg3d = HeadConfig.tiny(fusion=fusion)
    cfg2d = HeadConfig.tiny(use_spatial=False)
    rng = np.random.default_rng(1)
    feat = jnp.asarray(rng.normal(size=(3, 1, 32)), jnp.float32)
    spatial = jnp.asarray(rng.normal(size=(3, 1, 16, 128)), jnp.float32)
    p3d = SpatialActionHead(cfg3d).init(jax.random.PRNGKey(0), feat, spatial)
    p2d = SpatialActionHead(cfg2d).init(jax.random.PRNGKey(1), feat)
    shared = {k: v for k, v in p2d["params"].items()}
    p3d = {"params": {**p3d["params"], **shared}}  # same predictor + heads as the 2D model
    out3d = SpatialActionHead(cfg3d).apply(p3d, feat, spatial)
    out2d = SpatialActionHead(cfg2d).apply(p2d, feat)
    np.testing.assert_array_equal(np.asarray(out3d["arm"]), np.asarray(out2d["arm"]))
    np.testing.assert_array_equal(np.asarray(out3d["gripper"]), np.asarray(out2d["gripper"]))

    labels = jnp.full((3, 1, 3, 6), 0.5)

    def loss(p):
        out = SpatialActionHead(cfg3d).apply(p, feat, spatial)
        return jnp.mean((out["arm"] - labels) ** 2)

    grads = jax.grad(loss)(p3d)["params"]
    zero_layer = ("spatial_injector", "proj1_0")  # the layer that starts at zero
    if not HeadConfig.tiny(fusion=fusion).fusion_variant.adapter_zero_init:
        zero_layer = ("fusion", "out_proj")
    g = grads[zero_layer[0]][zero_layer[1]]["kernel"]
    assert float(jnp.max(jnp.abs(g))) > 0.0, (
        "the zero-initialised output layer must receive gradient"
    )


def test_action_loss_hand_computed():
    arm = jnp.array([[[[0.5, -2.0], [0.0, 0.0]]]])  # (1, 1, 2, 2)
    labels = jnp.array([[[[0.0, 0.0], [3.0, 0.0]]]])
    logits = jnp.array([[[[2.0], [-1.0]]]])
    grip = jnp.array([[[1.0, 1.0]]])
    mask = jnp.array([[[True, False]]])
    out = action_loss(arm, logits, labels, grip, mask)
    # valid row 0 only: huber(0.5) = 0.125, huber(-2) = 2 - 0.5 = 1.5 → mean over 2 dims = 0.8125
    np.testing.assert_allclose(float(out["loss_arm"]), 0.8125, rtol=1e-6)
    bce = np.log1p(np.exp(-2.0))
    np.testing.assert_allclose(float(out["loss_gripper"]), bce, rtol=1e-6)
    np.testing.assert_allclose(float(out["acc_gripper"]), 1.0)
    np.testing.assert_allclose(float(out["loss"]), 0.8125 + 0.01 * bce, rtol=1e-6)
    mse = action_loss(arm, logits, labels, grip, mask, arm_loss="mse")
    np.testing.assert_allclose(float(mse["loss_arm"]), (0.25 + 4.0) / 2, rtol=1e-6)
    empty = action_loss(arm, logits, labels, grip, jnp.zeros((1, 1, 2), bool))
    assert float(empty["loss"]) == 0.0
    with pytest.raises(ValueError, match="arm_loss must be one of"):
        action_loss(arm, logits, labels, grip, mask, arm_loss="l1")
    with pytest.raises(
        ValueError, match=r"mask \(1, 2\) does not match the chunk shape \(1, 1, 2\)"
    ):
        action_loss(arm, logits, labels, grip, jnp.ones((1, 2), bool))


def test_head_rejects_bad_inputs():
    cfg = HeadConfig.tiny()
    model = SpatialActionHead(cfg)
    feat = jnp.zeros((2, 1, 32))
    params = model.init(jax.random.PRNGKey(0), feat, jnp.zeros((2, 1, 16, 128)))
    with pytest.raises(
        ValueError, match=r"action_feature: expected \(B, T, 32\), got \(2, 1, 31\)"
    ):
        model.apply(params, jnp.zeros((2, 1, 31)), jnp.zeros((2, 1, 16, 128)))
    with pytest.raises(
        ValueError, match=r"spatial_tokens: expected \(B, T, P, 128\), got \(2, 1, 16, 64\)"
    ):
        model.apply(params, feat, jnp.zeros((2, 1, 16, 64)))
    with pytest.raises(ValueError, match="none were given"):
        model.apply(params, feat)
    with pytest.raises(ValueError, match="head.fusion must be one of"):
        HeadConfig.tiny(fusion="concat")
    with pytest.raises(
        ValueError,
        match=r"^HeadConfig.from_dict: unknown keys \['chunck'\] \(closest: 'chunck' -> 'chunk'\?\)",
    ):
        HeadConfig.from_dict({"chunk": 3, "chunck": 3})
