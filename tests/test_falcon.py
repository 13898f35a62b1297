"""FALCON composition: every variant forward + backward, zero-init equivalence to Kosmos-VLA-2D,
input validation, and the full-size parameter counts (eval_shape only)."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import init_params, micro_config

from falcon_jax.models.components import COMPONENT_NAMES
from falcon_jax.models.example import example_batch
from falcon_jax.models.falcon import FALCON, FalconConfig
from falcon_jax.models.head import fusion as fusion_registry
from falcon_jax.models.losses import action_loss

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _loss(model, params, batch):
    out = model.apply({"params": params}, batch)
    mask = batch["action_mask"] & batch["frame_mask"][..., None]
    return action_loss(
        out["arm"], out["gripper"], batch["action"][..., :6], batch["action"][..., 6], mask
    )["loss"], out


FUSIONS = tuple(fusion_registry.FUSIONS)  # every registered variant
CONDITIONING = ((False, False), (True, False), (True, True))  # RGB, RGB-D, RGB-D + pose
# Every (fusion, conditioning) pair once; the LSTM head conditions its ESM on RGB only (B4, a
# config error otherwise), so RGB variants use the LSTM and conditioned ones the MLP, plus one
# RGB MLP: every (fusion, predictor) and every allowed (predictor, conditioning) pair occurs, in
# 13 compiles instead of 24 (the head-level tests cover fusion × predictor exhaustively).
VARIANTS = [
    dict(predictor="lstm" if (d, c) == (False, False) else "mlp", fusion=f, depth=d, camera=c)
    for f in FUSIONS
    for d, c in CONDITIONING
] + [dict(predictor="mlp", fusion="add", depth=False, camera=False)]


@pytest.mark.parametrize("depth,camera", [(True, False), (False, True), (True, True)])
def test_lstm_with_depth_or_camera_fails_at_config_build_time(depth, camera):
    named = [n for n, on in (("esm_depth", depth), ("esm_camera", camera)) if on]
    with pytest.raises(ValueError) as err:
        micro_config(predictor="lstm", depth=depth, camera=camera)
    msg = str(err.value)
    assert "head.predictor='lstm'" in msg and all(f"{n}=True" in msg for n in named), msg
    # the same options with the MLP head, or the LSTM on RGB, build
    micro_config(predictor="mlp", depth=depth, camera=camera)
    micro_config(predictor="lstm")


@pytest.mark.slow
@pytest.mark.parametrize(
    "variant",
    VARIANTS + [dict(esm=False, predictor="mlp"), dict(esm=False, predictor="lstm")],
    ids=lambda v: "-".join(f"{k}={v[k]}" for k in v),
)
def test_every_variant_forward_backward(variant):
    mc = micro_config(**variant)
    model = FALCON(mc)
    batch = example_batch(mc, 2, text_len=8, seed=1)
    batch = {k: jnp.asarray(v) for k, v in batch.items()}
    params = init_params(model, batch)
    (loss, out), grads = jax.jit(
        jax.value_and_grad(lambda p: _loss(model, p, batch), has_aux=True)
    )(params)
    t = mc.window
    assert out["arm"].shape == (2, t, 2, 6) and out["gripper"].shape == (2, t, 2, 1)
    assert out["action_feature"].shape == (2, t, 16)
    assert np.isfinite(float(loss))
    # On the host: an eager jnp reduction per leaf compiles a kernel per leaf shape (~7 s here).
    grads = jax.device_get(grads)
    assert all(np.isfinite(g).all() for g in jax.tree_util.tree_leaves(grads))
    # The VLM always receives gradient (it produces the action feature).
    assert np.abs(grads["vlm"]["text_model"]["layer_norm"]["scale"]).max() > 0
    assert np.abs(grads["action_token"]).max() > 0
    if mc.esm is not None:
        assert out["spatial_tokens"].shape == (2, t, 4, 32)
        # The ESM is frozen inside FALCON (stop_gradient): exactly zero gradient.
        assert all(not g.any() for g in jax.tree_util.tree_leaves(grads["esm"]))


def test_zero_init_adapter_gives_the_2d_actions_and_learns():
    mc3 = micro_config(esm=True)
    mc2 = micro_config(esm=False)
    batch = {k: jnp.asarray(v) for k, v in example_batch(mc3, 3, text_len=8, seed=2).items()}
    p3 = init_params(FALCON(mc3), batch, 0)
    p2 = init_params(FALCON(mc2), batch, 1)
    shared = dict(
        p3, vlm=p2["vlm"], action_token=p2["action_token"], head={**p3["head"], **p2["head"]}
    )
    out3 = jax.jit(FALCON(mc3).apply)({"params": shared}, batch)
    out2 = jax.jit(FALCON(mc2).apply)({"params": p2}, batch)
    np.testing.assert_array_equal(np.asarray(out3["arm"]), np.asarray(out2["arm"]))
    np.testing.assert_array_equal(np.asarray(out3["gripper"]), np.asarray(out2["gripper"]))
    assert float(jnp.max(jnp.abs(out3["spatial_feat"]))) > 0  # the spatial branch did run

    grads = jax.jit(jax.grad(lambda p: _loss(FALCON(mc3), p, batch)[0]))(shared)
    g = grads["head"]["spatial_injector"]["proj1_0"]["kernel"]
    assert float(jnp.max(jnp.abs(g))) > 0
    import optax

    tx = optax.sgd(0.1)
    updates, _ = tx.update(grads, tx.init(shared))
    moved = optax.apply_updates(shared, updates)
    assert float(jnp.max(jnp.abs(moved["head"]["spatial_injector"]["proj1_0"]["kernel"]))) > 0


def test_bad_batches_are_rejected():
    mc = micro_config(wrist=True)
    model = FALCON(mc)
    batch = {k: jnp.asarray(v) for k, v in example_batch(mc, 1, text_len=8).items()}
    params = init_params(model, batch)
    bad = dict(batch, image_primary=jnp.zeros((1, 1, 30, 28, 3), jnp.uint8))
    with pytest.raises(
        ValueError, match=r"image_primary: expected \(B, T, 28, 28, 3\), got \(1, 1, 30, 28, 3\)"
    ):
        jax.jit(model.apply)({"params": params}, bad)
    no_wrist = {k: v for k, v in batch.items() if k != "image_wrist"}
    with pytest.raises(ValueError, match="use_wrist is on but the batch has no 'image_wrist'"):
        jax.jit(model.apply)({"params": params}, no_wrist)
    with pytest.raises(ValueError, match="batch is missing 'text_ids'"):
        jax.jit(model.apply)(
            {"params": params}, {k: v for k, v in batch.items() if k != "text_ids"}
        )
    with pytest.raises(
        ValueError, match="head.use_spatial must be True exactly when an ESM is configured"
    ):
        FalconConfig(vlm=mc.vlm, esm=None, head=mc.head)
    with pytest.raises(
        ValueError,
        match=r"^FalconConfig.from_dict: unknown keys \['use_wirst'\] \(closest: 'use_wirst' -> 'use_wrist'\?\)",
    ):
        FalconConfig.from_dict({"vlm": {}, "head": {}, "use_wirst": True})


@pytest.mark.slow
def test_full_size_parameter_counts_match_the_official_model():
    """python -m falcon_jax.recipe.summary --config configs/oxe.py --json (jax.eval_shape, nothing allocated)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-m", "falcon_jax.recipe.summary", "--config", "configs/oxe.py", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    counts = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(counts) == set(COMPONENT_NAMES) | {"total"}
    assert counts["vision"] + counts["connector"] + counts["vlm"] == 1_664_485_376  # HF Kosmos-2
    esm = counts["esm"] + counts["esm_heads"]
    assert abs(esm - 1_158_356_212) / 1_158_356_212 < 1e-3
    # adapter 2048→512→1024→1024→2048 with two LayerNorms
    assert counts["adapter"] == (2048 * 512 + 512) + 2 * 512 + (512 * 1024 + 1024) + 2 * 1024 + (
        1024 * 1024 + 1024
    ) + (1024 * 2048 + 2048)
    assert 2.8e9 < counts["total"] < 2.95e9  # the paper rounds to "2.9 B"
    assert counts["fusion"] == 0 and counts["action_token"] == 2048
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")


@pytest.mark.slow
def test_unrolled_layer_stacks_compute_the_same_model(highest_precision):
    """``scan_unroll`` (serving) changes the program, not the parameters or the function."""
    from falcon_jax.policy.policy import serving_config

    mc = micro_config(esm=True)
    import dataclasses

    mc = dataclasses.replace(
        mc,
        vlm=dataclasses.replace(mc.vlm, text=dataclasses.replace(mc.vlm.text, layers=3)),
        esm=dataclasses.replace(mc.esm, depth=3, dino_depth=2),
    )
    batch = {k: jnp.asarray(v) for k, v in example_batch(mc, 2, text_len=8, seed=4).items()}
    params = init_params(FALCON(mc), batch)
    unrolled = serving_config(mc, fuse_qkv=False)
    assert (
        unrolled.vlm.scan_unroll == 3
        and unrolled.esm.scan_unroll == 3
        and not unrolled.vlm.fused_qkv
    )
    a = jax.jit(FALCON(mc).apply)({"params": params}, batch)
    b = jax.jit(FALCON(unrolled).apply)({"params": params}, batch)
    np.testing.assert_allclose(np.asarray(a["arm"]), np.asarray(b["arm"]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(a["spatial_tokens"]), np.asarray(b["spatial_tokens"]), rtol=1e-5, atol=1e-5
    )
    # The full serving layout (unrolled + fused q/k/v) on the fused tree: the same function again.
    from falcon_jax.models.vlm import fuse_qkv_params

    serving = serving_config(mc)
    assert serving.vlm.fused_qkv
    c = jax.jit(FALCON(serving).apply)({"params": fuse_qkv_params(params)}, batch)
    np.testing.assert_allclose(np.asarray(a["arm"]), np.asarray(c["arm"]), rtol=1e-5, atol=1e-6)
    with pytest.raises(
        Exception, match="qkv_proj"
    ):  # the serving model does not read the HF layout
        FALCON(serving).apply({"params": params}, batch)
