"""SimplerEnv / CALVIN adapters against the recorded outputs of the official FALCON wrappers.

tests/fixtures/adapters/ holds what the official ``eval/simpler`` and ``eval/calvin`` wrappers
produced with a stub model returning fixed chunks (README.md there). Here the same chunks come
out of a real :class:`FalconPolicy` whose model call is replaced by a stub returning them, so the
chain under test is the policy's own post-processing (votes, ensembling, un-normalisation with the
converter's statistics, gripper threshold) followed by the adapter — and the frames the stub
receives are compared with the official wrappers' preprocessed images.
"""

import dataclasses
import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import micro_config

from falcon_jax.convert.vla import calvin_statistics, official_statistics
from falcon_jax.data import images as img_lib
from falcon_jax.data.config import ESM_IMAGE_KEY
from falcon_jax.data.inputs import ModelInputs
from falcon_jax.models.vlm.tokenizer import FALCON_PROMPT, WordTokenizer, falcon_prompt
from falcon_jax.policy import ExecutionConfig, FalconPolicy
from falcon_jax.policy import policy as policy_module
from falcon_jax.policy.adapters import calvin, simpler
from falcon_jax.policy.adapters.common import AdaptedPolicy, AdapterError

FIXTURES = Path(__file__).parent / "fixtures" / "adapters"
SUB = 8  # the recordings keep every 8th pixel beside each frame's SHA-256


def _fixture(name):
    meta = json.loads((FIXTURES / f"{name}.json").read_text())
    arrays = dict(np.load(FIXTURES / f"{name}.npz"))
    return meta, arrays


def _sha(x) -> str:
    return hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()


def _assert_frame(got, digest, subsample, what):
    got = np.asarray(got)
    assert list(got.shape) == digest["shape"] and str(got.dtype) == digest["dtype"], what
    if _sha(got) != digest["sha256"]:
        diff = np.abs(got[::SUB, ::SUB].astype(np.float64) - subsample.astype(np.float64))
        pytest.fail(
            f"{what} differs from the official frame (max |Δ| {diff.max()} on the subsample)"
        )


def _unplanar(x):
    return np.ascontiguousarray(np.asarray(x).transpose(0, 2, 3, 1))


class StubModel:
    """Stands in for ``falcon_forward``: returns recorded chunk i on call i (every window slot)
    and keeps the model inputs of the window slot showing the current frame."""

    def __init__(self, arm, logits):
        self.arm, self.logits = np.asarray(arm), np.asarray(logits)
        self.calls = 0
        self.frames = []

    def __call__(self, model, params, window, *, cache=None, dropout_rng=None):
        slot = 0 if cache is None else int(np.asarray(cache.newest)[0])
        self.frames.append({k: np.asarray(v)[0, slot] for k, v in window.items() if v.ndim > 2})
        arm, logits = self.arm[self.calls], self.logits[self.calls]
        self.calls += 1
        b, t = window["image_primary"].shape[:2]
        c = arm.shape[0]
        return {
            "arm": jnp.broadcast_to(jnp.asarray(arm), (b, t, c, 6)),
            "gripper": jnp.broadcast_to(jnp.asarray(logits)[:, None], (b, t, c, 1)),
        }


def _micro(statistics, *, chunk, window=1, pixel_range="unit", **model):
    """A 224-px micro model config and its ``inputs`` asset (the model itself never runs)."""
    mc = micro_config(esm=True, predictor="lstm" if window > 1 else "mlp", **model)
    vlm = dataclasses.replace(mc.vlm, vision=dataclasses.replace(mc.vlm.vision, image_size=224))
    head = dataclasses.replace(mc.head, chunk=chunk, window=window)
    mc = dataclasses.replace(mc, vlm=vlm, head=head, esm_pixel_range=pixel_range)
    return mc, ModelInputs.for_model(mc, statistics, text_length=24, pad_history=False)


def _agent(monkeypatch, stub, mc, adapter, instructions, execution=None):
    """AdaptedPolicy(adapter, a FalconPolicy whose model call is ``stub``)."""
    monkeypatch.setattr(policy_module, "falcon_forward", stub)
    policy = FalconPolicy(
        mc,
        None,
        WordTokenizer.from_instructions(instructions),
        adapter.inputs,
        execution or adapter.execution_config(),
        cache_features=False,
        cache_esm_tokens=False,
    )
    return AdaptedPolicy(adapter, policy)


# ----------------------------------------------------------------------------- SimplerEnv


def _simpler_statistics(meta):
    cfg = meta["config"]
    stats = official_statistics(
        {"action": {**meta["statistics"]}},
        norm_action=cfg["norm_action"],
        norm_min=cfg["norm_min"],
        norm_max=cfg["norm_max"],
    )
    return {meta["unnorm_key"]: stats}


def _simpler_agent(monkeypatch, meta, arrays, *, threshold=None):
    statistics = _simpler_statistics(meta)
    mc, inputs = _micro(statistics, chunk=meta["config"]["fwd_pred_next_n"])
    adapter = simpler.SimplerAdapter(meta["policy_setup"], inputs)
    execution = None
    if threshold is not None:  # a deliberately wrong policy: skip the adapter's check
        execution = dataclasses.replace(adapter.execution_config(), gripper_threshold=threshold)
        adapter.check_policy = lambda policy: None
    stub = StubModel(arrays["chunk_arm"], arrays["chunk_gripper_logits"])
    instructions = sorted({s["instruction"] for s in meta["steps"]})
    return _agent(monkeypatch, stub, mc, adapter, instructions, execution), stub


def _replay_simpler(agent, meta, frames):
    out = []
    with jax.disable_jit():  # the stub model counts its calls
        for step in meta["steps"]:
            if step["reset_before"]:
                agent.reset()
            out.append(
                agent.step({"image": frames[step["frame"]], "instruction": step["instruction"]})
            )
    return out


@pytest.mark.parametrize("robot", ["google_robot", "widowx_bridge"])
def test_simpler_adapter_reproduces_the_official_wrapper(monkeypatch, robot):
    meta, arrays = _fixture(f"simpler_{robot}")
    frames = _unplanar(arrays["raw_frames_planar"])
    agent, stub = _simpler_agent(monkeypatch, meta, arrays)
    got = _replay_simpler(agent, meta, frames)
    assert stub.calls == len(meta["steps"])
    grippers = []
    for t, (step, action) in enumerate(zip(meta["steps"], got)):
        want = step["action"]
        for key in ("world_vector", "rot_axangle"):
            np.testing.assert_allclose(action[key], want[key], atol=2e-6, err_msg=f"step {t} {key}")
        np.testing.assert_array_equal(action["gripper"], want["gripper"], err_msg=f"step {t}")
        np.testing.assert_array_equal(action["terminate_episode"], [0.0])
        np.testing.assert_allclose(
            action["env_action"], np.concatenate([want[k] for k in ("world_vector", "rot_axangle", "gripper")]), atol=2e-6
        )  # fmt: skip
        grippers.append(want["gripper"][0])
        # the prompt the official text function built from the same instruction
        assert falcon_prompt(step["instruction"], FALCON_PROMPT) == step["prompt"]
    # the recording covers what the gripper conventions are about
    if robot == "google_robot":
        assert {2.0, -2.0, 0.0} <= set(grippers)  # sticky close, sticky open, no change
    else:
        assert {1.0, -1.0} <= set(grippers)
        starts = [a["gripper"][0] for s, a in zip(meta["steps"], got) if s["reset_before"]]
        assert starts == [-1.0] * len(starts)  # the first step of an episode never opens
    # the VLM frames the policy gave the model are the official ones (224² PIL bicubic)
    for k, digest in enumerate(meta["frames"][:2]):
        vlm = stub.frames[k]["image_primary"]
        _assert_frame(vlm, digest["vlm"], arrays["vlm_subsample"][k], f"{robot} VLM frame {k}")


@pytest.mark.parametrize("robot", ["google_robot", "widowx_bridge"])
def test_simpler_esm_frame_is_the_official_square_pad(robot):
    """The ESM input of the official SimplerEnv path (``inputs.esm_preprocess='pad_square'``)."""
    meta, arrays = _fixture(f"simpler_{robot}")
    frames = _unplanar(arrays["raw_frames_planar"])
    for k, digest in enumerate(meta["frames"]):
        esm = img_lib.esm_square_pad(frames[k], 224)
        _assert_frame(esm, digest["esm"], arrays["esm_subsample"][k], f"{robot} ESM frame {k}")
        stretched = img_lib.resize_frame(img_lib.Image.fromarray(frames[k]), (224, 224))
        assert _sha(stretched) != digest["esm"]["sha256"]  # the stretch is not it


@pytest.mark.parametrize("robot", ["google_robot", "widowx_bridge"])
def test_simpler_policy_feeds_the_esm_the_official_square_pad(monkeypatch, robot):
    """With the official SimplerEnv asset (``esm_preprocess='pad_square'``) the ESM frame the
    policy builds from the adapter's raw frame is the official one."""
    meta, arrays = _fixture(f"simpler_{robot}")
    frames = _unplanar(arrays["raw_frames_planar"])
    mc, inputs = _micro(_simpler_statistics(meta), chunk=meta["config"]["fwd_pred_next_n"])
    adapter = simpler.SimplerAdapter(
        robot, dataclasses.replace(inputs, esm_preprocess="pad_square")
    )
    stub = StubModel(arrays["chunk_arm"], arrays["chunk_gripper_logits"])
    agent = _agent(monkeypatch, stub, mc, adapter, [meta["steps"][0]["instruction"]])
    with jax.disable_jit():
        for k in range(2):
            agent.step({"image": frames[k], "instruction": meta["steps"][0]["instruction"]})
    for k, digest in enumerate(meta["frames"]):
        _assert_frame(
            stub.frames[k][ESM_IMAGE_KEY], digest["esm"], arrays["esm_subsample"][k], f"ESM {k}"
        )
        _assert_frame(
            stub.frames[k]["image_primary"], digest["vlm"], arrays["vlm_subsample"][k], "VLM"
        )


def test_simpler_threshold_b15_is_exercised(monkeypatch):
    """A majority vote (0.5) instead of the official 0.769 changes recorded actions."""
    meta, arrays = _fixture("simpler_google_robot")
    statistics = _simpler_statistics(meta)
    thr = simpler.official_gripper_threshold(statistics[meta["unnorm_key"]])
    assert thr == pytest.approx(0.5 / 0.65, abs=1e-9)  # g > 2 (0.5 + 0.65) / 1.3 − 1
    plain = official_statistics({"action": meta["statistics"]}, norm_action=False)
    assert simpler.official_gripper_threshold(plain) == 0.5
    frames = _unplanar(arrays["raw_frames_planar"])
    agent, _ = _simpler_agent(monkeypatch, meta, arrays, threshold=0.5)
    got = _replay_simpler(agent, meta, frames)
    wrong = [a["gripper"][0] != s["action"]["gripper"][0] for s, a in zip(meta["steps"], got)]
    assert any(wrong)


def test_euler_to_axis_angle_hand_values():
    np.testing.assert_allclose(simpler.euler_to_axis_angle(0.3, 0.0, 0.0), [0.3, 0, 0], atol=1e-15)
    np.testing.assert_allclose(
        simpler.euler_to_axis_angle(0.0, -0.2, 0.0), [0, -0.2, 0], atol=1e-15
    )
    np.testing.assert_allclose(simpler.euler_to_axis_angle(0.0, 0.0, 0.1), [0, 0, 0.1], atol=1e-15)
    np.testing.assert_array_equal(simpler.euler_to_axis_angle(0.0, 0.0, 0.0), np.zeros(3))

    def rot(axis, a):
        c, s = np.cos(a), np.sin(a)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        m = np.eye(3)
        m[i, i] = m[j, j] = c
        m[i, j], m[j, i] = (-s, s) if axis != 1 else (s, -s)
        return m

    r, p, y = 0.4, -0.3, 0.7
    v = simpler.euler_to_axis_angle(r, p, y)
    angle = np.linalg.norm(v)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rodrigues = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
    np.testing.assert_allclose(rodrigues, rot(2, y) @ rot(1, p) @ rot(0, r), atol=1e-12)


def test_simpler_adapter_names_bad_input():
    meta, _ = _fixture("simpler_google_robot")
    mc = micro_config(esm=True)
    inputs = dataclasses.replace(
        ModelInputs.for_model(mc, _simpler_statistics(meta), text_length=24), chunk=5
    )
    adapter = simpler.SimplerAdapter("google_robot", inputs)
    img = np.zeros((8, 10, 3), np.uint8)
    cases = [
        ({"image": img.astype(np.float32), "instruction": "x"}, "observation['image']: expected dtype uint8, got float32"),
        ({"image": img[None], "instruction": "x"}, "expected an (H, W, 3) uint8 RGB frame of one environment, got shape (1, 8, 10, 3)"),
        ({"image": img}, "observation has no 'instruction'; got keys ['image']"),
        ({"image": img, "instruction": "  "}, "observation['instruction'] is empty ('  ')"),
        ({"image": img, "instruction": 3}, "observation['instruction'] must be a string, got int"),
        ({"image": img, "instruction": "x", "wrist": img}, "unknown observation key(s) ['wrist']"),
    ]  # fmt: skip
    for raw, message in cases:
        with pytest.raises(AdapterError, match=re.escape(message)):
            adapter.observation(raw)
    with pytest.raises(
        AdapterError,
        match=r"expected the policy's actions for one environment, \(1, 1, 7\) or \(1, 7\), got shape \(1, 5, 7\)",
    ):
        adapter.action(np.zeros((1, 5, 7)))
    with pytest.raises(
        AdapterError,
        match=r"the gripper column must be the policy's command \+1 \(open\) / -1 \(close\), got \[0.3\]",
    ):
        adapter.action(np.array([[[0, 0, 0, 0, 0, 0, 0.3]]]))
    with pytest.raises(AdapterError, match="robot 'franka': expected one of"):
        simpler.SimplerAdapter("franka", inputs)
    with pytest.raises(AdapterError, match=r"inputs.chunk is 2: .* the chunk must be ≥ 5"):
        simpler.SimplerAdapter("google_robot", dataclasses.replace(inputs, chunk=2))
    wrist = ModelInputs.for_model(
        micro_config(esm=True, wrist=True), _simpler_statistics(meta), text_length=24
    )
    with pytest.raises(
        AdapterError, match=r"inputs.views is \['primary', 'wrist'\], but SimplerEnv"
    ):
        simpler.SimplerAdapter("google_robot", dataclasses.replace(wrist, chunk=5))
    with pytest.raises(
        AdapterError,
        match=r"inputs.statistics has datasets \['a', 'b'\] and not 'bridge_orig': pass dataset=",
    ):
        two = {"a": calvin_statistics(), "b": calvin_statistics()}
        simpler.SimplerAdapter(
            "widowx_bridge",
            dataclasses.replace(
                inputs, statistics=two, normalization={"a": "bounds", "b": "bounds"}
            ),
        )
    with pytest.raises(AdapterError, match="task 'franka_lift': SimplerEnv task names start with"):
        simpler.robot_of_task("franka_lift")

    class Wrong:
        execution = ExecutionConfig(mode="chunk")
        dataset = "fractal20220817_data"

    with pytest.raises(
        AdapterError,
        match=r"the policy executes ExecutionConfig\(mode='chunk'.*but the official SimplerEnv wrapper needs ExecutionConfig\(mode='ensemble', replan_every=1, ensemble_size=5, gripper_threshold=0.769",
    ):
        AdaptedPolicy(adapter, Wrong())  # fmt: skip


class ScriptedPolicy:
    """A stand-in policy: a fixed action, counting calls and resets, keeping instructions."""

    def __init__(self, rows=1, gripper=-1.0):
        self.rows, self.gripper = rows, gripper
        self.instructions, self.resets = [], 0

    def __call__(self, observations, instructions):
        self.instructions.append(instructions[0])
        a = np.zeros((1, self.rows, 7))
        a[..., 6] = self.gripper
        return a

    def reset_all(self):
        self.resets += 1


class FakeSimplerEnv:
    """A drawer task: the drawer is open after the 2nd step, then the instruction advances; the
    episode is truncated after 5 steps and succeeds at the last."""

    def __init__(self):
        self.t, self.stage = 0, 0

    def reset(self, options=None):
        self.t, self.stage = 0, 0
        return {"rgb": np.zeros((6, 8, 3), np.uint8)}, {}

    def get_language_instruction(self):
        return ["open top drawer", "place apple into top drawer"][self.stage]

    def is_final_subtask(self):
        return self.stage == 1

    def advance_to_next_subtask(self):
        self.stage = 1

    def step(self, action):
        assert action.shape == (7,)
        self.t += 1
        info = {"episode_stats": {"is_drawer_open": self.t >= 2}}
        return {"rgb": np.full((6, 8, 3), self.t, np.uint8)}, 0.0, self.t == 5, self.t == 5, info


def test_simpler_episode_loop_follows_the_official_order():
    meta, _ = _fixture("simpler_google_robot")
    inputs = dataclasses.replace(
        ModelInputs.for_model(micro_config(esm=True), _simpler_statistics(meta), text_length=24), chunk=5
    )  # fmt: skip
    policy = ScriptedPolicy()
    agent = AdaptedPolicy(simpler.SimplerAdapter("google_robot", inputs), policy)
    res = simpler.run_episode(FakeSimplerEnv(), agent, lambda env, obs: obs["rgb"])
    assert res == {"success": True, "steps": 5, "episode_stats": {"is_drawer_open": True}}
    # the drawer opens at step 2; the evaluator reads the instruction before advancing, so the
    # policy sees the old one once more, then the new one with a fresh memory
    assert policy.instructions == ["open top drawer"] * 3 + ["place apple into top drawer"] * 2
    assert policy.resets == 3  # agent.reset() + first observation + instruction change


# ----------------------------------------------------------------------------- CALVIN


def _calvin_agent(monkeypatch, meta, arrays):
    cfg = meta["config"]
    act_chunk = meta["use_act_chunk"]
    statistics = {"calvin": calvin_statistics(cfg["norm_min"], cfg["norm_max"])}
    mc, inputs = _micro(
        statistics,
        chunk=cfg["fwd_pred_next_n"],
        window=1 if act_chunk else 2,  # the per-step recording is the LSTM head's
        pixel_range="byte",
        wrist=cfg["use_hand_rgb"],
        depth=act_chunk,  # the FC recording is depth-conditioned; LSTM heads ignore depth (B4)
    )
    adapter = calvin.CalvinAdapter(inputs, act_chunk=act_chunk)
    stub = StubModel(arrays["chunk_arm"], arrays["chunk_gripper_logits"])
    instructions = sorted({s["instruction"] for s in meta["steps"]})
    return _agent(monkeypatch, stub, mc, adapter, instructions), stub


def _calvin_raw(frames, k, instruction):
    return {
        "rgb_obs": {"rgb_static": frames["static"][k], "rgb_gripper": frames["gripper"][k]},
        "depth_obs": {"depth_static": frames["depth"].copy()},
        "robot_obs": np.zeros(15),
        "instruction": instruction,
    }


def _calvin_frames():
    raw = dict(np.load(FIXTURES / "calvin_frames.npz"))
    return {
        "static": _unplanar(raw["raw_static_planar"]),
        "gripper": _unplanar(raw["raw_gripper_planar"]),
        "depth": raw["raw_depth"],
    }


@pytest.mark.parametrize("name", ["calvin_step", "calvin_chunk"])
def test_calvin_adapter_reproduces_the_official_wrapper(monkeypatch, name):
    meta, arrays = _fixture(name)
    frames = _calvin_frames()
    agent, stub = _calvin_agent(monkeypatch, meta, arrays)
    with jax.disable_jit():
        for t, step in enumerate(meta["steps"]):
            if step["reset_before"]:
                agent.reset()
            action = agent.step(_calvin_raw(frames, step["frame"], step["instruction"]))
            want = np.asarray(step["action"])
            assert action.shape == want.shape, f"step {t}"
            np.testing.assert_allclose(action, want, atol=1e-6, err_msg=f"step {t}")
            assert falcon_prompt(step["instruction"], FALCON_PROMPT) == step["prompt"]
    assert stub.calls == len(meta["steps"])
    for k, digest in enumerate(meta["frames"]):
        seen = stub.frames[k]
        _assert_frame(
            seen["image_primary"], digest["vlm"], arrays["vlm_subsample"][k], f"static {k}"
        )
        _assert_frame(
            seen["image_wrist"], digest["wrist"], arrays["wrist_subsample"][k], f"wrist {k}"
        )
        # the ESM reads the VLM's frame ("stretch"); the official ESM image is that resize too
        _assert_frame(seen["image_primary"], digest["esm"], arrays["esm_subsample"][k], f"ESM {k}")
        if meta["use_act_chunk"]:
            _assert_frame(
                seen["depth_primary"], digest["depth"], arrays["depth_subsample"][k], f"depth {k}"
            )
            assert digest["depth_mask_all_true"] and seen["depth_mask_primary"].all()
        else:
            assert "depth_primary" not in seen  # LSTM heads never see depth (B4)
    # both gripper commands and a reset per sub-task are in the recording
    grippers = np.concatenate([np.atleast_2d(s["action"])[:, 6] for s in meta["steps"]])
    assert set(grippers) == {-1.0, 1.0}
    assert sum(s["reset_before"] for s in meta["steps"]) == 2  # fmt: skip


def test_calvin_depth_uses_the_opencv_nearest_rule():
    """The official depth resize (cv2 INTER_NEAREST) is not the data pipeline's pixel-centre
    nearest rule: the adapter must use the former."""
    meta, arrays = _fixture("calvin_chunk")
    depth = np.where(np.isfinite(_calvin_frames()["depth"]), _calvin_frames()["depth"], 0.0)
    depth = depth.astype(np.float32)
    ours = calvin.nearest_resize_opencv(depth, (224, 224))
    _assert_frame(ours, meta["frames"][0]["depth"], arrays["depth_subsample"][0], "depth")
    assert _sha(img_lib.resize_depth(depth, (224, 224))) != meta["frames"][0]["depth"]["sha256"]
    # hand value: 200 → 224 copies source row ⌊y · 200/224⌋: rows 0, 0, 1, 2, …
    np.testing.assert_array_equal(
        calvin.nearest_resize_opencv(np.arange(200.0)[:, None] * np.ones((1, 200)), (224, 224))[:5, 0],
        [0, 0, 1, 2, 3],
    )  # fmt: skip


def test_calvin_adapter_names_bad_input():
    stats = {"calvin": calvin_statistics()}
    wrist_depth = ModelInputs.for_model(
        micro_config(esm=True, wrist=True, depth=True), stats, text_length=24
    )
    adapter = calvin.CalvinAdapter(wrist_depth, act_chunk=True)
    frames = _calvin_frames()
    good = _calvin_raw(frames, 0, "open the drawer")
    adapter.observation(good)
    no_wrist = {**good, "rgb_obs": {"rgb_static": good["rgb_obs"]["rgb_static"]}}
    with pytest.raises(
        AdapterError,
        match=r"this checkpoint reads the 'wrist' view: observation\['rgb_obs'\] needs 'rgb_gripper'; got \['rgb_static'\]",
    ):
        adapter.observation(no_wrist)
    with pytest.raises(
        AdapterError,
        match=r"observation\['depth_obs'\]\['depth_static'\]: expected \(200, 200\) \(the static camera's pixels\), got shape \(84, 84\)",
    ):
        adapter.observation({**good, "depth_obs": {"depth_static": np.ones((84, 84), np.float32)}})
    with pytest.raises(
        AdapterError, match=r"conditioned on depth: observation\['depth_obs'\] needs 'depth_static'"
    ):
        adapter.observation({k: v for k, v in good.items() if k != "depth_obs"})
    with pytest.raises(AdapterError, match=r"observation has no 'rgb_obs' mapping"):
        adapter.observation({"instruction": "open the drawer"})
    with pytest.raises(
        AdapterError,
        match=r"expected the policy's actions for one environment, \(1, 2, 7\) or \(2, 7\), got shape \(1, 1, 7\)",
    ):
        adapter.action(np.zeros((1, 1, 7)))
    camera = ModelInputs.for_model(micro_config(esm=True, camera=True), stats, text_length=24)
    with pytest.raises(
        AdapterError, match="conditioned on the camera pose .* never passes to the model"
    ):
        calvin.CalvinAdapter(camera, act_chunk=True)
    with pytest.raises(
        AdapterError,
        match=r"the policy executes ExecutionConfig\(mode='ensemble'.*ensemble_size=5.*CALVIN wrapper needs ExecutionConfig\(mode='chunk'",
    ):
        calvin.CalvinAdapter(wrist_depth, act_chunk=True).check_policy(
            type("P", (), {"execution": ExecutionConfig()})()
        )  # fmt: skip


class FakeCalvinEnv:
    """Solves the sub-task 'open_drawer' after 3 env steps and never 'push_blue_block_left'."""

    def __init__(self):
        self.t = 0
        self.obs = {"rgb_obs": {"rgb_static": np.zeros((200, 200, 3), np.uint8), "rgb_gripper": np.zeros((84, 84, 3), np.uint8)}}  # fmt: skip

    def reset(self, robot_obs=None, scene_obs=None):
        self.t = 0

    def get_obs(self):
        return self.obs

    def get_info(self):
        return {"t": self.t}

    def step(self, action):
        assert np.shape(action) == (7,)
        self.t += 1
        return self.obs, 0.0, False, {"t": self.t}


class FakeOracle:
    def get_task_info_for_set(self, start, current, subtasks):
        return {"open_drawer"} & subtasks if current["t"] - start["t"] >= 3 else set()


@pytest.mark.parametrize("act_chunk", [False, True])
def test_calvin_chain_loop_follows_the_official_order(act_chunk):
    stats = {"calvin": calvin_statistics()}
    inputs = ModelInputs.for_model(micro_config(esm=True, wrist=True), stats, text_length=24)
    policy = ScriptedPolicy(rows=inputs.chunk if act_chunk else 1)
    agent = AdaptedPolicy(calvin.CalvinAdapter(inputs, act_chunk=act_chunk), policy)
    env = FakeCalvinEnv()
    solved = calvin.evaluate_sequence(
        env, agent, FakeOracle(), "state", ["open_drawer", "push_blue_block_left", "open_drawer"],
        lambda i, subtask: subtask.replace("_", " "), lambda state: (None, None),
    )  # fmt: skip
    assert solved == 1  # the chain stops at the first failed sub-task
    calls = policy.instructions
    per_call = inputs.chunk if act_chunk else 1
    first = -(-3 // per_call)  # policy calls until 3 env steps are done
    budget = calvin.EP_LEN_CHUNK if act_chunk else calvin.EP_LEN
    assert calls == ["open drawer"] * first + ["push blue block left"] * budget
    assert policy.resets == 4  # per sub-task: agent.reset() + its first observation


# ----------------------------------------------------------------------------- CLIs


@pytest.mark.parametrize(
    ("module", "args", "missing"),
    [
        (simpler, ["--task", "google_robot_pick_coke_can"], "SimplerEnv is not installed: `import simpler_env` failed (No module named 'simpler_env')"),
        (calvin, ["--dataset_path", "d", "--calvin_conf", "c"], "CALVIN is not installed: `import calvin_env.envs.play_table_env` failed (No module named 'calvin_env')"),
    ],
)  # fmt: skip
def test_cli_names_the_missing_simulator(capsys, module, args, missing):
    assert module.main(["--checkpoint", "/nonexistent", *args]) == 2
    err = capsys.readouterr().err
    assert missing in err and "run it again" in err


def test_simpler_cli_runs_as_a_module():
    proc = subprocess.run(
        [sys.executable, "-m", "falcon_jax.policy.adapters.simpler", "--checkpoint", "/nonexistent", "--task", "widowx_carrot_on_plate"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "SimplerEnv is not installed: `import simpler_env` failed" in proc.stderr
