"""What a new user meets first: config errors, list overrides, --help, the quiet log."""

import io
import logging
import os
import subprocess
import sys

import pytest

from falcon_jax import logging_setup
from falcon_jax.configs_lib import ConfigError, apply_override, config_from_argv, parse_sequence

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


def test_entry_points_help_exits_zero_and_config_errors_are_one_line():
    for script in ("train.py", "eval.py"):
        proc = _run(script, "--help")
        assert proc.returncode == 0, proc.stderr
        assert "--config.<path>=<value>" in proc.stdout and "--[no]verbose" in proc.stdout
    proc = _run("train.py", "--config.stages.stage2.learning_rate=1e-4")
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        "train.py: error: unknown config key config.stages.stage2.learning_rate; closest: "
        "config.stages.stage2.lr (section config.stages.stage2 has 11 keys: accumulate, "
        "batch_size, ema_decay, grad_clip, init_from, kind, lr, schedule, steps, warmup_steps, "
        "weight_decay)"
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
