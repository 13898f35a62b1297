"""Serving replays training exactly.

A tiny FC and a tiny LSTM FALCON are trained for a few steps with a non-default prompt template,
text length, views (+ wrist) and normalisation; ``FalconPolicy.from_checkpoint`` then gets the
raw stored frames (32², resized by the policy to the model's 28²) of the episodes behind the
first training batch, and its action chunk must equal the training forward's un-normalised
prediction on that batch bit for bit (float32, CPU). The same for a converted official-layout
checkpoint against inputs built by hand under the official conventions. The ``inputs`` asset
is required and checked field by field.
"""

import dataclasses
import importlib.util
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from falcon_jax.convert.common import flatten_tree
from falcon_jax.data import make_dataset, unnormalize_actions
from falcon_jax.data.ingest import write_episodes
from falcon_jax.data.inputs import INPUTS_ASSET, InputsAssetError, ModelInputs, view_pixels
from falcon_jax.data.transforms import StandardEpisode
from falcon_jax.models.falcon import FALCON, falcon_forward
from falcon_jax.policy import ExecutionConfig, FalconPolicy
from falcon_jax.recipe.stages import run_recipe, stage_data_config
from falcon_jax.recipe.task import build_task
from falcon_jax.train.checkpoints import Checkpointer

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TEMPLATE = "<grounding>Robot task: {instruction}, carefully"
TEXT_LENGTH = 21
INSTRUCTIONS = ["pick up the red block", "open the drawer", "push the blue cube"]
RAW_HW = (32, 32)  # stored frames; the models see 28²


def _tiny_config():
    spec = importlib.util.spec_from_file_location("tiny", os.path.join(REPO, "configs", "tiny.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()


def _make_store(root, n_episodes=3, n=5, raw_hw=RAW_HW):
    rng = np.random.default_rng(0)
    eps = []
    for e in range(n_episodes):
        action = rng.uniform(-1, 1, size=(n, 7)).astype(np.float32)
        action[:, 6] = rng.integers(0, 2, n)
        eps.append(
            StandardEpisode(
                images={
                    v: rng.integers(0, 256, (n, *raw_hw, 3), dtype=np.uint8)
                    for v in ("primary", "wrist")
                },
                image_formats={"primary": "raw", "wrist": "raw"},
                action=action,
                proprio=rng.normal(size=(n, 8)).astype(np.float32),
                language=INSTRUCTIONS[e % len(INSTRUCTIONS)],
            )
        )
    write_episodes(eps, str(root), "sim_replay", "train")
    return eps


def _train(root, store, name, lstm, esm_preprocess="stretch"):
    cfg = _tiny_config()
    cfg.data.esm_preprocess = esm_preprocess
    cfg.data.data_dir = str(store)
    cfg.data.datasets = ["sim_replay"]
    cfg.data.prompt_template = TEMPLATE
    cfg.data.text_length = TEXT_LENGTH
    cfg.data.normalization = "bounds"
    cfg.model.use_wrist = True  # the data's views follow: primary + wrist
    if lstm:  # the CALVIN recipe's history rule: only full windows are sampled
        cfg.model.head.predictor = "lstm"
        cfg.model.head.window = 2
        cfg.data.pad_history = False
    cfg.stages.stage2.init_from = []  # stage 2 from a fresh init: VLM + adapter train
    cfg.stages.stage2.steps = 2
    cfg.stages.stage2.batch_size = 4  # divisible by the 4 test devices (data-parallel mesh)
    cfg.run_stages = ("stage2",)
    workdir = root / name
    result = run_recipe(cfg, str(workdir))["stage2"]
    return cfg, workdir, result


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    episodes = _make_store(root / "store")
    return root, episodes


@pytest.fixture(scope="module")
def wide_store(tmp_path_factory):
    """Stored frames of a 5:4 camera (as 640×512): the ESM's pad-to-square input differs from
    the VLM's stretched frame."""
    root = tmp_path_factory.mktemp("replay_wide")
    episodes = _make_store(root / "store", raw_hw=(32, 40))
    return root, episodes


def _first_batch(cfg, workdir):
    """The first training batch (the trainer's seed) and the statistics the pipeline computed."""
    from falcon_jax.recipe.stages import make_tokenizer

    task = build_task(cfg, "stage2")
    data = stage_data_config(cfg, "stage2", task.model_config)
    it, info = make_dataset(
        data,
        make_tokenizer(cfg, str(workdir)),
        seed=int(cfg.seed),
        process_index=0,
        process_count=1,
    )
    return task, next(iter(it)), info


def _anchors(batch, episodes):
    """(episode, step) of each sample: its newest primary frame among the resized stored ones."""
    out = []
    for b in range(batch["image_primary"].shape[0]):
        newest = batch["image_primary"][b, -1]
        hits = [
            (e, t)
            for e, ep in enumerate(episodes)
            for t in range(len(ep.action))
            if np.array_equal(view_pixels(ep.images["primary"][t], newest.shape[:2]), newest)
        ]
        assert len(hits) == 1, hits
        out.append(hits[0])
    return out


def _replay(policy, episodes, anchors):
    """Runs the policy (pure API, batched) so that env b has seen episode e_b's raw frames
    0..t_b at the last call; env b's episode starts (reset) at call N − 1 − t_b."""
    n = max(t for _, t in anchors) + 1
    ids, mask = policy.tokenize([episodes[e].language for e, _ in anchors])
    state = policy.init_state(len(anchors))
    run = jax.jit(policy.step_inputs)
    for k in range(n):
        start = [n - 1 - t for _, t in anchors]
        state = policy.reset(state, jnp.asarray([k == s for s in start]))
        obs = {
            key: np.stack(
                [episodes[e].images[view][max(k - s, 0)] for (e, _), s in zip(anchors, start)]
            )
            for key, view in (("image", "primary"), ("wrist_image", "wrist"))
        }
        frame = {key: jnp.asarray(v) for key, v in policy.model_frame(obs).items()}
        state, actions = run(policy.params, state, frame, ids, mask)
    return np.asarray(actions), (ids, mask)


def _training_prediction(model, stats):
    """The training forward's un-normalised prediction of each sample's own step, jitted as the
    policy's step is (so XLA contracts the un-normalisation alike)."""

    @jax.jit
    def predict(params, batch):
        out = falcon_forward(model, params, batch)  # what the loss calls (dropout off in tiny)
        arm = out["arm"][:, -1]  # the anchor's own step
        vote = (jax.nn.sigmoid(out["gripper"][:, -1]) > 0.5).astype(jnp.float32)
        return unnormalize_actions(jnp.concatenate([arm, vote], -1), stats, mode="bounds")

    return predict


@pytest.mark.slow
@pytest.mark.parametrize("lstm", [False, True], ids=["fc", "lstm"])
def test_policy_replays_the_training_forward_bit_exactly(store, lstm):
    root, episodes = store
    cfg, workdir, result = _train(root, store=root / "store", name=f"run_{lstm}", lstm=lstm)
    ckpt_dir = str(workdir / "stage2" / "checkpoints")
    # The serving caches (VLM features / DINOv2 tokens of earlier frames) run the newest frame
    # at (B, 1) instead of training's (B, T): equal up to float32 summation order. Off, the
    # policy computes exactly training's shapes, so the replay is bit-exact; the cached policy is
    # checked to agree within rounding below.
    policy = FalconPolicy.from_checkpoint(
        ckpt_dir,
        execution=ExecutionConfig(mode="chunk"),
        cache_features=False,
        cache_esm_tokens=False,
    )
    # the asset carries what training used, and only it
    inputs = policy.inputs
    assert (inputs.prompt_template, inputs.text_length) == (TEMPLATE, TEXT_LENGTH)
    assert inputs.views == ("primary", "wrist") and inputs.image_sizes["wrist"] == (28, 28)
    assert inputs.normalization == {"sim_replay": "bounds"}
    assert inputs.pad_history == (not lstm) and inputs.window == (2 if lstm else 1)
    trained = {
        k: np.asarray(v) for k, v in flatten_tree(jax.device_get(result.state.params)).items()
    }
    for k, v in flatten_tree(jax.device_get(policy.params)).items():
        np.testing.assert_array_equal(np.asarray(v), trained[k], err_msg=k)

    task, batch, info = _first_batch(cfg, workdir)
    anchors = _anchors(batch, episodes)
    if lstm:
        assert all(t >= 1 for _, t in anchors)  # pad_history=False: full windows only
    actions, (ids, mask) = _replay(policy, episodes, anchors)
    # the policy's prompts tokenise to the pipeline's
    np.testing.assert_array_equal(ids, batch["text_ids"])
    np.testing.assert_array_equal(mask, batch["text_mask"])

    training_prediction = _training_prediction(
        FALCON(task.model_config), info.statistics["sim_replay"]
    )

    want = np.asarray(training_prediction(result.state.params, jax.tree.map(jnp.asarray, batch)))
    assert actions.shape == want.shape == (4, 3, 7)
    np.testing.assert_array_equal(actions[..., :6], want[..., :6])
    np.testing.assert_array_equal(actions[..., 6], np.where(want[..., 6] > 0.5, 1.0, -1.0))
    assert np.abs(actions[..., :6]).max() > 0  # a real prediction, not zeros
    if lstm:  # the default (cached) serving layout: the same chunks up to float32 rounding
        cached = FalconPolicy.from_checkpoint(ckpt_dir, execution=ExecutionConfig(mode="chunk"))
        assert cached.cache_features and cached.cache_esm_tokens
        cached_actions, _ = _replay(cached, episodes, anchors)
        np.testing.assert_allclose(cached_actions[..., :6], want[..., :6], rtol=1e-5, atol=1e-6)

    # the eager API (one environment, its own episode) gives the training forward's chunk on
    # that sample as a batch of one (XLA's float32 sums may differ by an ulp between batch sizes)
    one = jax.tree.map(lambda x: jnp.asarray(x[:1]), batch)
    want_one = np.asarray(training_prediction(result.state.params, one))
    np.testing.assert_allclose(want_one, want[:1], rtol=1e-5, atol=1e-7)
    e, t = anchors[0]
    policy.reset_all()
    for k in range(t + 1):
        raw = {
            "image": episodes[e].images["primary"][k][None],
            "wrist_image": episodes[e].images["wrist"][k][None],
        }
        eager = policy(raw, [episodes[e].language])
    np.testing.assert_array_equal(eager[0, :, :6], want_one[0, :, :6])


@pytest.mark.slow
def test_pad_square_esm_input_replays_training_bit_exactly(wide_store):
    """``esm_preprocess="pad_square"`` (the official SimplerEnv ESM input): the pipeline yields
    the ESM its own padded frames, and the policy makes the same from raw observations."""
    root, episodes = wide_store
    cfg, workdir, result = _train(
        root, store=root / "store", name="run_pad", lstm=False, esm_preprocess="pad_square"
    )
    policy = FalconPolicy.from_checkpoint(
        str(workdir / "stage2" / "checkpoints"), execution=ExecutionConfig(mode="chunk")
    )
    assert policy.inputs.esm_preprocess == "pad_square"
    task, batch, info = _first_batch(cfg, workdir)
    assert batch["esm_image_primary"].shape == batch["image_primary"].shape
    anchors = _anchors(batch, episodes)
    # the batch's ESM frames are the padded squares of the stored frames: rows 4..35 of 40²
    e, t = anchors[0]
    square = np.zeros((40, 40, 3), np.uint8)
    square[4:36] = episodes[e].images["primary"][t]
    np.testing.assert_array_equal(batch["esm_image_primary"][0, -1], view_pixels(square, (28, 28)))
    actions, _ = _replay(policy, episodes, anchors)

    predict = _training_prediction(FALCON(task.model_config), info.statistics["sim_replay"])
    want = np.asarray(predict(result.state.params, jax.tree.map(jnp.asarray, batch)))
    np.testing.assert_array_equal(actions[..., :6], want[..., :6])
    assert np.abs(actions[..., :6]).max() > 0


# ----------------------------------------------------------------------------- the asset


def test_missing_or_inconsistent_inputs_asset_is_an_error_naming_the_field():
    from model_helpers import micro_config

    mc = micro_config(esm=True, wrist=True)
    stats = {"action": {"normalization": "bounds", "min": [-1] * 7, "max": [1] * 7}}
    good = ModelInputs.for_model(mc, {"d": stats}, text_length=16).to_dict()
    with pytest.raises(InputsAssetError, match="has no 'inputs' asset"):
        ModelInputs.from_dict(None, "ckpt")
    with pytest.raises(InputsAssetError, match=r"asset lacks \['prompt_template'\]"):
        ModelInputs.from_dict({k: v for k, v in good.items() if k != "prompt_template"})
    with pytest.raises(InputsAssetError, match=r"inputs.normalization\['d'\] is 'bounds_q99'"):
        ModelInputs.from_dict(dict(good, normalization={"d": "bounds_q99"}))
    for field, value, msg in (
        ("window", 3, r"inputs.window is 3 but the model config gives 1"),
        ("chunk", 5, r"inputs.chunk is 5 but the model config gives 2"),
        (
            "views",
            ["primary"],
            r"inputs.views has 'wrist' is False but the model config gives True",
        ),
        ("esm_pixel_range", "byte", r"inputs.esm_pixel_range is 'byte'"),
        ("use_depth", True, r"inputs.use_depth is True but the model config gives False"),
    ):
        bad = dict(good, **{field: value})
        if field == "views":
            bad["image_sizes"] = {"primary": [28, 28]}
        with pytest.raises(InputsAssetError, match=msg):
            ModelInputs.from_dict(bad).check_model(mc)
    # the padded-square ESM input is RGB only
    with pytest.raises(InputsAssetError, match=r"'pad_square' is RGB only, but inputs.use_depth"):
        ModelInputs.from_dict(dict(good, esm_preprocess="pad_square", use_depth=True))
    # inputs may leave out a conditioning the model has (the official SimplerEnv evaluation)
    depth_model = micro_config(esm=True, wrist=True, depth=True)
    ModelInputs.from_dict(dict(good, esm_preprocess="pad_square")).check_model(depth_model)


# ----------------------------------------------------------------------------- converted


@pytest.fixture(scope="module")
def sp_tokenizer(tmp_path_factory):
    from model_helpers import train_sentencepiece

    words = "pick up the red block open drawer push blue cube an image of a robot".split()
    return train_sentencepiece(tmp_path_factory.mktemp("sp"), words)  # ≤ 39 distinct pieces


@pytest.mark.slow
def test_converted_official_checkpoint_serves_with_the_official_conventions(
    fixtures_dir, sp_tokenizer, tmp_path
):
    torch = pytest.importorskip("torch")
    # the converter tests' tiny official VLA (torch + transformers, else a skip)
    from test_convert_vla import VLM, official_vla_state_dict, write_official_run_files

    from falcon_jax.convert.__main__ import main as convert_main
    from falcon_jax.models.vlm.tokenizer import Kosmos2Tokenizer

    tok = Kosmos2Tokenizer.from_file(str(sp_tokenizer))
    vlm = dataclasses.replace(VLM, text=dataclasses.replace(VLM.text, vocab_size=tok.vocab_size))
    sd = official_vla_state_dict(fixtures_dir, vlm)
    torch.save({"state_dict": sd}, tmp_path / "last.pt")
    write_official_run_files(tmp_path, fixtures_dir, vlm)
    q01 = np.array([-0.1, -0.2, -0.3, -0.05, -0.02, -0.4, 0.0])
    q99 = np.array([0.1, 0.3, 0.2, 0.05, 0.06, 0.4, 1.0])
    stats_json = {"action": {"q01": q01.tolist(), "q99": q99.tolist()}, "num_transitions": 10}
    (tmp_path / "stats.json").write_text(json.dumps(stats_json))
    out = tmp_path / "converted"
    args = [
        "vla",
        "--checkpoint",
        str(tmp_path / "last.pt"),
        "--config",
        str(tmp_path / "config.json"),
    ]
    args += ["--hf_config", str(tmp_path / "hf_config.json"), "--esm_hyperparameters"]
    args += [str(tmp_path / "esm_hp.json"), "--statistics", str(tmp_path / "stats.json")]
    args += ["--tokenizer", str(sp_tokenizer), "--dataset", "bridge_orig", "--out", str(out)]
    assert convert_main(args) == 0

    policy = FalconPolicy.from_checkpoint(str(out), execution=ExecutionConfig(mode="chunk"))
    assert policy.inputs.prompt_template == "<grounding>An image of a robot {instruction}"
    # the official SimplerEnv wrapper: the ESM gets the black-padded square, RGB only (the
    # checkpoint's depth conditioning stays unused)
    assert policy.model_config.esm_depth
    assert policy.inputs.esm_preprocess == "pad_square"
    assert not policy.inputs.use_depth and not policy.inputs.use_camera
    rng = np.random.default_rng(3)
    raw = {  # a 5:4 camera (as 640×512) at another resolution than the VLM's 56²
        "image": rng.integers(0, 256, (2, 64, 80, 3), dtype=np.uint8),
    }
    instructions = ["pick up the red block", "open the drawer"]
    actions = policy(raw, instructions)

    # the official conventions, by hand: PIL bicubic resize (aspect not kept) for the VLM; for the
    # ESM the frame pasted at rows 8..71 of a black 80² square, then resized; the Kosmos prompt
    image = np.stack(
        [np.asarray(Image.fromarray(x).resize((56, 56), Image.BICUBIC)) for x in raw["image"]]
    )
    square = np.zeros((2, 80, 80, 3), np.uint8)
    square[:, 8:72] = raw["image"]
    esm_image = np.stack(
        [np.asarray(Image.fromarray(x).resize((56, 56), Image.BICUBIC)) for x in square]
    )
    assert not np.array_equal(esm_image, image)
    ids, mask = tok.batch(["<grounding>An image of a robot " + t for t in instructions], 64)
    batch = {
        "image_primary": image[:, None],
        "esm_image_primary": esm_image[:, None],
        "text_ids": np.asarray(ids, np.int32),
        "text_mask": np.asarray(mask, bool),
    }
    mc = FALCON(policy.model_config).config
    out_ref = jax.jit(lambda p, b: falcon_forward(FALCON(mc), p, b))(
        policy.params, jax.tree.map(jnp.asarray, batch)
    )
    # the ESM saw the padded square: its tokens are those of the ESM run on it directly, and they
    # change the prediction (the stretched frame would give other actions)
    direct = FALCON(mc).apply(
        {"params": policy.params},
        jnp.asarray(esm_image[:, None]),
        method=lambda m, x: m.esm(m.esm_pixels(x))["spatial_tokens"],
    )
    # (jitted vs eager float32: a few 1e-6)
    np.testing.assert_allclose(out_ref["spatial_tokens"], direct, rtol=1e-4, atol=1e-5)
    stretched = falcon_forward(
        FALCON(mc),
        policy.params,
        jax.tree.map(jnp.asarray, {k: v for k, v in batch.items() if k != "esm_image_primary"}),
    )
    assert np.abs(np.asarray(stretched["arm"]) - np.asarray(out_ref["arm"])).max() > 1e-4
    arm = np.asarray(out_ref["arm"][:, 0], np.float64)
    # the official two-step un-normalisation: ±0.65 (norm_action), then q01 / q99 (BOUNDS_Q99)
    a = (arm + 1) / 2 * 1.3 - 0.65
    official_env = (a + 1) / 2 * (q99[:6] - q01[:6]) + q01[:6]
    np.testing.assert_allclose(actions[..., :6], official_env, rtol=1e-5, atol=1e-7)
    stats = Checkpointer(str(out), read_only=True).restore_assets(0)["statistics"]["bridge_orig"]
    folded = unnormalize_actions(
        jnp.concatenate([out_ref["arm"][:, 0], jnp.zeros_like(out_ref["arm"][:, 0, :, :1])], -1),
        stats,
    )
    # the folded one-step form is the same arithmetic up to float32 rounding: XLA contracts the
    # policy's jitted (x + 1) / 2 · range + low into fused multiply-adds, this eager call does not
    # (atol: one float32 ulp of the ±0.4 range, for values that cancel to near 0)
    np.testing.assert_allclose(actions[..., :6], np.asarray(folded)[..., :6], rtol=1e-6, atol=1e-7)
    opens = np.asarray(jax.nn.sigmoid(out_ref["gripper"][:, 0, :, 0])) > 0.5
    np.testing.assert_array_equal(actions[..., 6], np.where(opens, 1.0, -1.0))
    assert INPUTS_ASSET in Checkpointer(str(out), read_only=True).restore_assets(0)
