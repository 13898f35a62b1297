"""What a new user meets first: config errors, list overrides, --help, the quiet log."""

import io
import logging
import os
import subprocess
import sys

import pytest

from falcon_jax import logging_setup
from falcon_jax.policy.evaluate import (
    EvalConfig,
    _episode_views,
    compared_checkpoints,
    evaluate_checkpoint,
    evaluation_fingerprint,
    finished_evaluation,
    keep_videos,
    pick_recorded_worlds,
    report,
    video_targets,
)
from falcon_jax.recipe.configs_lib import (
    ConfigError,
    apply_override,
    config_from_argv,
    parse_sequence,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEMO = os.path.join(ROOT, "configs", "demo.py")


@pytest.fixture(scope="module")
def demo_argv():
    return lambda *args: config_from_argv(["train.py", *args], DEMO)


def test_overrides_follow_the_field_types_and_lists_parse(demo_argv):
    config, rest = demo_argv(
        "--workdir=/tmp/x",
        "--config.stages.stage2.lr=1e-4",
        "--config.log_every",
        "7",
        "--config.progress_bar=false",
        "--config.eval.baselines=random",
        "--config.eval.tasks=[]",
        "--config.run_stages=stage1,stage2",
        "--config.eval.execution.mode=chunk",
    )
    assert rest == ["train.py", "--workdir=/tmp/x"]
    assert config.stages.stage2.lr == 1e-4 and isinstance(config.stages.stage2.lr, float)
    assert config.log_every == 7 and config.progress_bar is False
    assert config.eval.baselines == ["random"] and config.eval.tasks == []
    assert config.run_stages == ("stage1", "stage2")  # a tuple stays a tuple
    assert config.eval.execution.mode == "chunk"
    # element types follow the first element; a literal is taken as written
    assert parse_sequence("1,2", [0], "x") == [1, 2]
    assert parse_sequence("(0.5, 2)", (1.0,), "x") == (0.5, 2)
    assert parse_sequence("", ("a",), "x") == ()


def test_an_unknown_key_names_the_full_path_and_the_closest_keys(demo_argv):
    with pytest.raises(ConfigError) as e:
        demo_argv("--config.stages.stage2.learning_rate=1e-4")
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("unknown config key config.stages.stage2.learning_rate; closest: ")
    assert msg.split("closest: ")[1].split(" (")[0] == "config.stages.stage2.lr"
    with pytest.raises(ConfigError, match=r"config\.eval\.video; closest: config\.eval\.videos"):
        demo_argv("--config.eval.video=1")
    with pytest.raises(
        ConfigError,
        match=r"^unknown config key config\.stage; closest: "
        r"config\.stages, config\.run_stages",
    ):
        demo_argv("--config.stage.x=1")
    with pytest.raises(ConfigError, match=r"config\.eval is a section, not a field"):
        demo_argv("--config.eval=1")
    with pytest.raises(ConfigError, match=r"^config\.log_every: expected int, got 'x'$"):
        demo_argv("--config.log_every=x")
    with pytest.raises(ConfigError, match=r"^config\.progress_bar: expected a bool"):
        demo_argv("--config.progress_bar=maybe")
    with pytest.raises(ConfigError, match=r"^config file not found: nope\.py "):
        config_from_argv(["eval.py", "--config=nope.py"], DEMO)
    config, _ = demo_argv()
    with pytest.raises(ConfigError, match=r"unknown config key config\.seed\.x: config\.seed is a"):
        apply_override(config, "seed.x", "1")


def _run(script, *args):
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, script), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_data_fields_follow_the_model_and_stage_and_a_disagreeing_one_names_both(demo_argv):
    """window / chunk / image size / views / depth / cameras / batch come from the model and the
    stage: the config files leave them out of config.data; a value set anyway must agree."""
    from falcon_jax.data import DataConfig
    from falcon_jax.recipe.configs_lib import DERIVED_DATA_FIELDS, data_section, model_config_from
    from falcon_jax.recipe.stages import stage_data_config

    config, _ = demo_argv()
    assert not set(DERIVED_DATA_FIELDS) & set(config.data)
    apply_override(config, "model.head.chunk", "6")
    apply_override(config, "stages.stage1.batch_size", "8")
    fc, two_d = model_config_from(config), model_config_from(config, two_d=True)
    s1 = stage_data_config(config, "stage1", fc)
    assert (s1["window"], s1["chunk"], s1["batch_size"], s1["image_size"]) == (1, 6, 8, [56, 56])
    assert (s1["views"], s1["load_depth"], s1["load_camera"]) == (["primary"], True, True)
    # the 2D model reads no depth / cameras; ESM pre-training learns them, one view
    vla = stage_data_config(config, "vla_2d", two_d)
    assert (vla["load_depth"], vla["load_camera"], vla["batch_size"]) == (False, False, 32)
    esm = stage_data_config(config, "esm_pretrain", fc)
    assert (esm["load_depth"], esm["load_camera"], esm["batch_size"]) == (True, True, 16)

    with pytest.raises(
        ConfigError,
        match=r"^config key config.data.chunk is derived: it follows "
        r"config.model.head.chunk; override that field instead$",
    ):
        apply_override(config, "data.chunk", "4")
    config.data.chunk = 4  # written in a config file anyway
    with pytest.raises(
        ValueError,
        match=r"config.data.chunk = 4 disagrees with "
        r"config.model.head.chunk \(gives 6\)",
    ):
        stage_data_config(config, "stage1", fc)
    del config.data["chunk"]
    config.data.batch_size = 32
    with pytest.raises(ValueError, match=r"disagrees with config.stages.stage1.batch_size"):
        stage_data_config(config, "stage1", fc)
    assert stage_data_config(config, "stage2", fc)["batch_size"] == 32  # agrees
    with pytest.raises(ValueError, match=r"^unknown stage 'stage3'; config.stages has \['esm_pre"):
        stage_data_config(config, "stage3", fc)
    with pytest.raises(ConfigError, match=r"data.window follows config.model.head.window"):
        data_section(DataConfig.tiny, datasets=["x"], window=2)


def test_entry_points_help_exits_zero_and_config_errors_are_one_line():
    for script in ("train.py", "eval.py"):
        proc = _run(script, "--help")
        assert proc.returncode == 0, proc.stderr
        assert "--config.<path>=<value>" in proc.stdout and "--[no]verbose" in proc.stdout
    proc = _run("train.py", "--config.stages.stage2.learning_rate=1e-4")
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        "train.py: error: unknown config key config.stages.stage2.learning_rate; closest: "
        "config.stages.stage2.lr (section config.stages.stage2 has 12 keys: accumulate, "
        "batch_size, ema_decay, grad_clip, init_from, kind, lr, schedule, steps, trains, "
        "warmup_steps, weight_decay)"
    ]
    proc = _run("eval.py", "--config=configs/missing.py")
    assert proc.returncode == 1
    assert (
        proc.stderr.strip()
        == f"eval.py: error: config file not found: configs/missing.py (cwd {ROOT})"
    )


def test_stdout_filter_drops_known_prints_whole_and_keeps_the_rest():
    out = io.StringIO()
    f = logging_setup._FilteredStdout(out, logging_setup.DROPPED_PRINTS)
    f.write("Failed to import warp: No module named 'warp'\nkeep ")
    f.write("this\n\x1b[1mDownloading and preparing dataset 0 B (download: 0 B)\x1b[0m\n")
    f.write("Dataset falcon_sim_demo downloaded and prepared to data/sim. Subsequent calls\n")
    f.write("Failed to import nothing\npartial")
    assert out.getvalue() == "keep this\nFailed to import nothing\n"
    f.flush()
    assert out.getvalue().endswith("partial")


def test_logging_setup_shows_project_lines_and_hides_known_noise(capsys):
    stdout = sys.stdout
    try:
        logging_setup.configure(verbose=False)
        logging.getLogger("falcon_jax.train").info("project line")
        logging.getLogger("jax._src.xla_bridge").info("Unable to initialize backend 'tpu'")
        logging.getLogger("absl").warning("Variant folder %s has no %s", "d", "dataset_info.json")
        logging.getLogger("orbax").warning("a real warning")
        sys.stdout.flush()
        text = capsys.readouterr().out
        assert "project line" in text and "a real warning" in text
        assert "warning from orbax: a real warning" in text
        assert "tpu" not in text and "Variant folder" not in text
        logging_setup.configure(verbose=True)
        logging.getLogger("jax._src.xla_bridge").info("Unable to initialize backend 'tpu'")
        assert "tpu" in capsys.readouterr().out
    finally:
        sys.stdout = stdout
        logging_setup.configure(verbose=True)


# ----------------------------------------------------------------------------- videos


def test_recorded_worlds_cover_every_task_that_still_needs_a_video():
    needed = video_targets(["lift", "light_on"], per_outcome=1)
    batch = ["lift"] * 3 + ["light_on"] * 3
    # round-robin over the tasks of the batch: lift 0, light_on 3, lift 1, light_on 4
    assert pick_recorded_worlds(batch, needed, limit=4) == [0, 1, 3, 4]
    recorded = [
        dict(task="lift", success=False, episode=0),
        dict(task="lift", success=False, episode=1),  # a second failure of lift is not kept
        dict(task="light_on", success=True, episode=3),
        dict(task="light_on", success=False, episode=4),
    ]
    kept = keep_videos(recorded, needed)
    assert [k["episode"] for k in kept] == [0, 3, 4]
    assert needed == {
        ("lift", "success"): 1,
        ("lift", "failure"): 0,
        ("light_on", "success"): 0,
        ("light_on", "failure"): 0,
    }
    # light_on is covered: only lift's worlds are recorded now, all of them within the limit
    assert pick_recorded_worlds(batch, needed, limit=16) == [0, 1, 2]
    needed[("lift", "success")] = 0
    assert pick_recorded_worlds(batch, needed, limit=16) == []


def test_episode_views_end_at_done_and_find_the_success_step():
    import numpy as np

    t_all, r = 6, 2
    done = np.zeros((t_all, r), bool)
    success = np.zeros((t_all, r), bool)
    done[2:, 0] = success[2:, 0] = True  # world 0 succeeds at step 3; world 1 never ends early
    frames = dict(
        image=np.arange(t_all * r).reshape(t_all, r, 1, 1, 1).repeat(3, -1).astype(np.uint8),
        done=done,
        success=success,
    )
    views, length, success_step = _episode_views(frames, 0)
    assert (length, success_step) == (3, 3)
    assert views["image"].shape == (3, 1, 1, 3) and set(views) == {"image"}
    assert list(views["image"][:, 0, 0, 0]) == [0, 2, 4]
    _, length, success_step = _episode_views(frames, 1)
    assert (length, success_step) == (6, None)


def test_captions_name_task_instruction_step_and_outcome():
    import numpy as np

    from falcon_jax.envs.video import CAPTION_LINE_PX, caption_frames, episode_caption

    kw = dict(task="lift", variation="default", instruction="lift the red cube", time_limit=60)
    assert episode_caption(step=2, length=5, success_step=4, **kw) == [
        "lift (default): 'lift the red cube'",
        "step 2/5  (succeeds at step 4)",
    ]
    assert episode_caption(step=4, length=5, success_step=4, **kw)[1] == (
        "step 4/5  SUCCESS at step 4"
    )
    assert episode_caption(step=60, length=60, success_step=None, **kw)[1] == (
        "step 60/60  FAILURE (no success in 60 steps)"
    )
    frames = np.full((2, 20, 60, 3), 100, np.uint8)
    captions = [["a" * 20], ["b", "c"]]  # 60 px wide: 9 characters a line, so "a" * 20 wraps
    out = caption_frames(frames, captions)
    band = 3 * CAPTION_LINE_PX + 4
    assert out.shape == (2, 20 + band, 60, 3)
    assert (out[:, band:] == 100).all()  # the frames themselves are untouched
    assert out[0, :band].max() > 0 and out[1, :band].max() > 0  # text is drawn
    with pytest.raises(ValueError, match="1 captions for 2 frames"):
        caption_frames(frames, captions[:1])


# ----------------------------------------------------------------------------- rerun


def test_a_rerun_reuses_a_finished_evaluation_unless_forced_or_changed(tmp_path):
    ckpt = tmp_path / "stage2" / "checkpoints"
    (ckpt / "400").mkdir(parents=True)
    out = str(tmp_path / "eval")
    config = EvalConfig(tasks=("lift",), episodes=2, batch_size=2, baselines=("noop",), videos=0)
    rows = [dict(task="lift", variation="default", success=0.5, episodes=2)]
    results = [
        dict(name="falcon", rows=rows, success=0.5, episodes=2, seconds=1.0),
        dict(name="noop", rows=[dict(rows[0], success=0.0)], success=0.0, episodes=2, seconds=1.0),
    ]
    fp = evaluation_fingerprint(str(ckpt), config, None)
    text = report(results, out, fp)
    assert "Overall success: **50.0 %**, no-op: 0.0 %" in text
    # 1 of 2: Wilson [9.5, 90.5] %
    assert "| lift | default | 50.0 % | 2 | 9–91 % | 0.0 % |" in text
    # the fake checkpoint cannot be loaded: a result proves the stored evaluation was reused
    assert evaluate_checkpoint(str(ckpt), config, out) == text
    assert finished_evaluation(out, evaluation_fingerprint(str(ckpt), config, None)) == text
    other = EvalConfig(tasks=("lift",), episodes=4, batch_size=2, baselines=("noop",), videos=0)
    assert finished_evaluation(out, evaluation_fingerprint(str(ckpt), other, None)) is None
    forced = EvalConfig(**{**config.__dict__, "force": True})
    assert evaluation_fingerprint(str(ckpt), forced, None) == fp  # force is not a setting
    with pytest.raises(Exception) as e:  # forced: it really loads the (fake) checkpoint
        evaluate_checkpoint(str(ckpt), forced, out)
    assert "reusing" not in str(e.value)
    (ckpt / "800").mkdir()  # the stage trained on: a new checkpoint
    assert finished_evaluation(out, evaluation_fingerprint(str(ckpt), config, None)) is None


def test_compared_stages_are_siblings_in_the_fingerprint_and_the_report(tmp_path):
    ckpt = tmp_path / "stage2" / "checkpoints"
    (ckpt / "400").mkdir(parents=True)
    config = EvalConfig(tasks=("lift",), episodes=2, compare_stages=("vla_2d",), videos=0)
    with pytest.raises(FileNotFoundError, match=r"eval.compare_stages has 'vla_2d', but .*vla_2d"):
        compared_checkpoints(str(ckpt), config)
    (tmp_path / "vla_2d" / "checkpoints" / "1500").mkdir(parents=True)
    assert compared_checkpoints(str(ckpt), config) == {
        "vla_2d": str(tmp_path / "vla_2d" / "checkpoints")
    }
    fp = evaluation_fingerprint(str(ckpt), config, None)
    assert fp["compared"]["vla_2d"]["checkpoint_entries"] == ["1500"]
    rows = [dict(task="lift", variation="default", success=0.5, episodes=2)]
    results = [
        dict(name="falcon", rows=rows, success=0.5, episodes=2, seconds=1.0),
        dict(name="vla_2d", rows=[dict(rows[0], success=1.0)], success=1.0, episodes=2, seconds=1),
    ]
    text = report(results, str(tmp_path / "eval"), fp)
    assert "Overall success: **50.0 %**, Kosmos-VLA-2D: 100.0 %" in text
    assert "| lift | default | 50.0 % | 2 | 9–91 % | 100.0 % |" in text
    # the compared stage trained on: the stored evaluation is stale
    (tmp_path / "vla_2d" / "checkpoints" / "3000").mkdir()
    assert (
        finished_evaluation(str(tmp_path / "eval"), evaluation_fingerprint(str(ckpt), config, None))
        is None
    )


# ----------------------------------------------------------------------------- dry run


def _stub_optimizer(mask):
    import types

    from falcon_jax.train import optim

    return types.SimpleNamespace(partition=lambda p: optim.partition(p, mask), merge=optim.merge)


def test_activation_estimate_counts_what_the_backward_pass_keeps():
    import jax
    import jax.numpy as jnp

    from falcon_jax.train.memory_plan import _itemsize, saved_activation_bytes

    d, h = 6, 5
    params = {
        "w1": jax.ShapeDtypeStruct((d, h), jnp.float32),
        "w2": jax.ShapeDtypeStruct((h, 1), jnp.float32),
    }

    def batch(b):
        return {"x": jax.ShapeDtypeStruct((b, d), jnp.float32)}

    def linear(p, bt, rng):
        return jnp.sum(bt["x"] @ p["w1"] @ p["w2"]), {}

    def tanh(p, bt, rng):
        return jnp.sum(jnp.tanh(bt["x"] @ p["w1"]) @ p["w2"]), {}

    def per_sample_floats(loss, mask, b=3):
        return saved_activation_bytes(loss, _stub_optimizer(mask), params, batch, b) / (4 * b)

    both, w2_only, w1_only = (
        {"w1": True, "w2": True},
        {"w1": False, "w2": True},
        {"w1": True, "w2": False},
    )
    # dW1 = xᵀ (g w2ᵀ) needs x (6 floats a sample); dW2 = hᵀ g needs h = x W1 (5 floats)
    assert per_sample_floats(linear, both) == 11
    assert per_sample_floats(linear, w2_only) == 5  # frozen W1: x is not kept
    assert per_sample_floats(linear, w1_only) == 6  # frozen W2: h is not kept
    assert per_sample_floats(tanh, w2_only) == 5  # tanh(x W1) only
    assert per_sample_floats(linear, both, b=7) == 11  # per sample, whatever the batch
    key = jax.eval_shape(lambda: jax.random.key(0))  # a typed key (dropout) is a residual too
    assert _itemsize(key.dtype) == 8 and _itemsize(jnp.bfloat16) == 2


def test_dry_run_summary_reports_params_state_and_activations_per_device():
    import jax
    import jax.numpy as jnp

    from falcon_jax.train import build_program, make_mesh
    from falcon_jax.train import testing as toy
    from falcon_jax.train.memory_plan import stage_plan

    mesh = make_mesh({"data": 1}, jax.devices()[:1])
    program = build_program(
        toy.toy_init_params, toy.toy_loss_fn, toy.toy_stage_head_only(), mesh, toy.toy_sharding()
    )

    def batch_fn(b):
        return {
            "x": jax.ShapeDtypeStruct((b, toy.IN_DIM), jnp.float32),
            "y": jax.ShapeDtypeStruct((b, toy.OUT_DIM), jnp.float32),
        }

    plan = stage_plan(program, global_batch=8, loss_fn=toy.toy_loss_fn, batch_fn=batch_fn)
    head = toy.WIDTH * toy.OUT_DIM + toy.OUT_DIM
    encoder = toy.IN_DIM * toy.WIDTH + toy.WIDTH
    blocks = toy.DEPTH * (toy.WIDTH * toy.WIDTH + toy.WIDTH)
    assert (plan.params_trained, plan.params_frozen) == (head, encoder + blocks)
    assert plan.params == 4 * (head + encoder + blocks)  # float32, one device holds everything
    assert plan.gradients == 4 * head
    assert plan.batch_per_device == 8
    # head only: the backward keeps the head's input h (WIDTH) and the error term (OUT_DIM)
    assert plan.activations == 4 * 8 * (toy.WIDTH + toy.OUT_DIM)
    text = plan.summary()
    assert text.splitlines()[0].startswith("stage 'head_only': mesh {'data': 1, 'fsdp': 1, ")
    assert f"parameters   {head + encoder + blocks:,} ({head:,} trained" in text
    assert "activations 640 B  (saved for the backward pass, batch 8 per device" in text


def test_the_train_loop_says_when_it_compiles_and_logs_metrics_through_the_bar(caplog):
    import jax

    from falcon_jax.train import LoopConfig, build_program, make_mesh, train_loop
    from falcon_jax.train import testing as toy
    from falcon_jax.train.loop import NEGATIVE_LOSS_NOTE

    mesh = make_mesh({"data": 1}, jax.devices()[:1])
    program = build_program(
        toy.toy_init_params, toy.toy_loss_fn, toy.toy_stage_all(), mesh, toy.toy_sharding()
    )
    state = program.init(jax.random.PRNGKey(0))
    with caplog.at_level(logging.INFO, logger="falcon_jax"):
        train_loop(
            program,
            state,
            toy.ToyIterator(8),
            LoopConfig(num_steps=2, log_every=1, progress_bar=False),
        )
    messages = [r.getMessage() for r in caplog.records if r.name.startswith("falcon_jax")]
    assert messages[0] == "compiling all step (first call; XLA, once per stage) ..."
    assert messages[1].startswith("compiled all step in ") and messages[1].endswith(" s")
    assert [m.split(":")[0] for m in messages[2:]] == ["all step 1", "all step 2"]
    assert NEGATIVE_LOSS_NOTE not in messages  # the toy's squared error is never negative
    # the project's records reach the tqdm-aware handler (never a raw stream write over a bar)
    logging_setup.configure()
    assert any(isinstance(h, logging_setup._TqdmHandler) for h in logging.getLogger().handlers)
