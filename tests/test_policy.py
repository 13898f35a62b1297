"""Policy wrapper: temporal ensembling and un-normalisation against hand-computed values, LSTM
history handling against the model run on the explicit window, and input validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import init_params, micro_config

from falcon_jax.data.inputs import ModelInputs
from falcon_jax.models.falcon import FALCON
from falcon_jax.models.vlm.tokenizer import WordTokenizer
from falcon_jax.policy import ExecutionConfig, FalconPolicy
from falcon_jax.policy.executor import ensemble_push, gripper_command, init_ensemble, reset_where

STATS = {
    "action": {
        "normalization": "bounds_q99",
        "q01": [-0.1, -0.2, -0.3, -0.4, -0.5, -0.6, 0.0],
        "q99": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0],
        "mask": [True] * 6 + [False],
    }
}


def test_temporal_ensembling_matches_hand_computation():
    c = 5
    state = init_ensemble(1, 5, c, action_dim=1)
    chunks = [jnp.arange(c, dtype=jnp.float32).reshape(1, c, 1) + 10.0 * t for t in range(7)]
    got = []
    for ch in chunks:
        state, a = ensemble_push(state, ch)
        got.append(float(a[0, 0]))
    # step t: mean over i = 0..min(4, t) of chunk_{t-i}[i] = mean(10(t-i) + i)
    want = [np.mean([10.0 * (t - i) + i for i in range(min(4, t) + 1)]) for t in range(7)]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    cleared = reset_where(state, jnp.array([True]))
    _, a = ensemble_push(cleared, chunks[0])
    assert float(a[0, 0]) == 0.0  # a fresh episode only has its own first chunk
    np.testing.assert_array_equal(
        gripper_command(jnp.array([0.2, 0.5, 0.8]), 0.5), [-1.0, -1.0, 1.0]
    )
    with pytest.raises(ValueError, match="receding horizon needs replan_every < chunk"):
        ExecutionConfig(mode="receding", replan_every=5).steps_per_call(5)


def _policy(mc, execution, seed=0):
    model = FALCON(mc)
    from falcon_jax.models.example import example_batch

    batch = {k: jnp.asarray(v) for k, v in example_batch(mc, 1, text_len=16).items()}
    params = init_params(model, batch, seed)
    tok = WordTokenizer.from_instructions(["pick up the red block", "open the drawer"])
    inputs = ModelInputs.for_model(mc, {"sim": STATS}, text_length=16)
    return FalconPolicy(mc, params, tok, inputs, execution)


def _obs(rng, b, s=28):
    return {"image": rng.integers(0, 256, (b, s, s, 3), dtype=np.uint8)}


def test_chunk_mode_unnormalises_with_the_training_statistics():
    mc = micro_config(esm=True)
    policy = _policy(mc, ExecutionConfig(mode="chunk"))
    rng = np.random.default_rng(0)
    obs = _obs(rng, 2)
    actions = policy(obs, ["pick up the red block", "open the drawer"])
    assert actions.shape == (2, mc.head.chunk, 7)
    ids, mask = policy.tokenize(["pick up the red block", "open the drawer"])
    out = jax.jit(FALCON(mc).apply)(
        {"params": policy.params},
        {"image_primary": jnp.asarray(obs["image"])[:, None], "text_ids": ids, "text_mask": mask},
    )
    arm = np.asarray(out["arm"][:, 0])
    q01, q99 = np.array(STATS["action"]["q01"][:6]), np.array(STATS["action"]["q99"][:6])
    np.testing.assert_allclose(
        actions[..., :6], (arm + 1) / 2 * (q99 - q01) + q01, rtol=1e-5, atol=1e-6
    )
    opens = 1.0 / (1.0 + np.exp(-np.asarray(out["gripper"][:, 0, :, 0]))) > 0.5
    np.testing.assert_array_equal(actions[..., 6], np.where(opens, 1.0, -1.0))


def test_lstm_history_equals_the_model_on_the_padded_window():
    mc = micro_config(esm=True, predictor="lstm")  # window 2
    policy = _policy(mc, ExecutionConfig(mode="chunk"))
    rng = np.random.default_rng(1)
    frames = [_obs(rng, 1) for _ in range(3)]
    instr = ["open the drawer"]
    got = [policy(f, instr) for f in frames]
    ids, mask = policy.tokenize(instr)
    run = jax.jit(FALCON(mc).apply)
    # step t sees the window [f_{t-1}, f_t], with the first frame repeated before the episode start
    windows = [[0, 0], [0, 1], [1, 2]]
    for t, (i, j) in enumerate(windows):
        images = np.stack([frames[i]["image"][0], frames[j]["image"][0]])[None]
        out = run(
            {"params": policy.params},
            {"image_primary": jnp.asarray(images), "text_ids": ids, "text_mask": mask},
        )
        arm = np.asarray(out["arm"][:, -1])
        q01, q99 = np.array(STATS["action"]["q01"][:6]), np.array(STATS["action"]["q99"][:6])
        np.testing.assert_allclose(
            got[t][..., :6], (arm + 1) / 2 * (q99 - q01) + q01, rtol=1e-4, atol=1e-5
        )
    # The ESM's per-frame DINOv2 tokens come from the policy's cache (the newest frame computed per
    # call): the comparison above is against the model computing every frame of the window.
    assert policy.cache_esm_tokens
    cached = np.asarray(policy._state.esm_tokens)
    recent = np.stack([frames[1]["image"][0], frames[2]["image"][0]])[None]
    fresh = jax.jit(FALCON(mc).apply, static_argnames="method")(
        {"params": policy.params}, jnp.asarray(recent), method=FALCON.esm_patch_tokens
    )
    assert cached.shape == fresh.shape == (1, 2, (28 // mc.esm.patch_size) ** 2, mc.esm.embed_dim)
    np.testing.assert_allclose(cached, np.asarray(fresh), rtol=1e-5, atol=1e-6)
    # a new instruction starts a new episode: the history is the new frame only
    again = policy(frames[2], ["pick up the red block"])
    ids2, mask2 = policy.tokenize(["pick up the red block"])
    images = np.stack([frames[2]["image"][0]] * 2)[None]
    out = run(
        {"params": policy.params},
        {"image_primary": jnp.asarray(images), "text_ids": ids2, "text_mask": mask2},
    )
    arm = np.asarray(out["arm"][:, -1])
    np.testing.assert_allclose(
        again[..., :6], (arm + 1) / 2 * (q99 - q01) + q01, rtol=1e-4, atol=1e-5
    )


def test_bad_observations_are_rejected():
    mc = micro_config(esm=True, depth=True, camera=True, wrist=True)
    policy = _policy(mc, ExecutionConfig(mode="ensemble"))
    rng = np.random.default_rng(2)
    good = {
        "image": rng.integers(0, 256, (1, 28, 28, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (1, 28, 28, 3), dtype=np.uint8),
        "depth": np.ones((1, 28, 28), np.float32),
        "depth_mask": np.ones((1, 28, 28), bool),
        "intrinsics": np.eye(3, dtype=np.float32)[None],
        "extrinsics": np.eye(3, 4, dtype=np.float32)[None],
    }
    assert policy(good, ["open the drawer"]).shape == (1, 1, 7)
    with pytest.raises(
        ValueError, match=r"observations\['image'\]: expected uint8 pixels, got float32"
    ):
        policy(dict(good, image=good["image"].astype(np.float32)), ["open the drawer"])
    with pytest.raises(
        ValueError, match=r"observations\['image'\]: expected \(B, H, W, 3\), got \(28, 28, 3\)"
    ):
        policy(dict(good, image=good["image"][0]), ["open the drawer"])
    with pytest.raises(ValueError, match=r"needs observations\['extrinsics'\]"):
        policy({k: v for k, v in good.items() if k != "extrinsics"}, ["open the drawer"])
    with pytest.raises(ValueError, match=r"observations\['extrinsics'\]: expected \(B, 3, 4\)"):
        policy(dict(good, extrinsics=np.eye(4, dtype=np.float32)[None]), ["open the drawer"])
    with pytest.raises(ValueError, match=r"instructions\[0\]: is empty"):
        policy(good, ["   "])
    with pytest.raises(ValueError, match="got 2 instructions for 1 environments"):
        policy(good, ["a", "b"])
    with pytest.raises(ValueError, match="non-finite values inside depth_mask"):
        policy(dict(good, depth=np.full((1, 28, 28), np.nan, np.float32)), ["open the drawer"])
