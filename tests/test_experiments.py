"""The experiment runner (falcon_jax.experiments): configs build and validate, shared stages train
once, a killed run resumes where it stopped, the intervals are right on scripted outcomes, the
reports and docs sections are rebuilt from stored results; one real end-to-end run at the
smallest size."""

import copy
import json
import math
import os

import numpy as np
import pytest

from falcon_jax.experiments import report, runner, spec, stats, store
from falcon_jax.experiments.spec import Arm, Experiment, at
from falcon_jax.recipe.configs_lib import ConfigError, model_config_from, to_jsonable
from falcon_jax.recipe.stages import stage_data_config


class Killed(RuntimeError):
    pass


class ScriptedBackend(runner.Backend):
    """Counts calls; a stage writes an empty checkpoints/ dir after checking that every
    ``init_from`` source it reads exists; an evaluation scores success[(arm, seed)] on every
    (task, variation) of its grid. ``kill_after`` raises on that many-th training call."""

    def __init__(self, success=None, kill_after=None, episodes=None):
        self.calls = dict(prepare=0, tokenizer=0, train=[], evaluate=[], esm=[])
        self.success = success or {}
        self.kill_after = kill_after
        self.episodes = episodes

    def prepare(self, config):
        self.calls["prepare"] += 1

    def tokenizer(self, config, directory):
        self.calls["tokenizer"] += 1
        return "tokenizer"

    def train(self, config, stage, workdir, tokenizer):
        if self.kill_after is not None and len(self.calls["train"]) >= self.kill_after:
            raise Killed(f"killed before {stage}")
        for entry in config.stages[stage].get("init_from", []):
            assert os.path.isdir(entry["source"]), (stage, entry["source"])
        os.makedirs(os.path.join(workdir, stage, "checkpoints"), exist_ok=True)
        self.calls["train"].append((stage, os.path.basename(workdir), int(config.seed)))
        return dict(step=1)

    def evaluate(self, checkpoint, eval_config, test_inputs, name):
        assert os.path.isdir(checkpoint), checkpoint
        self.calls["evaluate"].append((name, checkpoint, test_inputs))
        rows = []
        for t in eval_config.tasks:
            for v in eval_config.variations:
                rate = self.success.get(name, 0.5)
                rows.append(dict(task=t, variation=v, success=rate, episodes=eval_config.episodes))
        n = len(rows) * eval_config.episodes
        return dict(name=name, rows=rows, success=rows[0]["success"], episodes=n, seconds=0.0)

    def esm_quality(self, checkpoint, config, stage, section):
        """AbsRel 0.1 x (seed + 1) with RGB, half that with depth; δ 0.9; FoV 2°."""
        assert os.path.isdir(checkpoint) and stage == "esm_pretrain", (checkpoint, stage)
        self.calls["esm"].append(
            (os.path.basename(os.path.dirname(os.path.dirname(checkpoint))), int(config.seed))
        )
        base = 0.1 * (int(config.seed) + 1)
        out = {
            i: dict(
                abs_rel=base / (2 if i != "rgb" else 1),
                delta_1_25=0.9,
                fov_deg=2.0,
                pixels=100,
                frames=4,
            )
            for i in section["inputs"]
        }
        if section["prior"]:  # the depth prior: the same data whatever the seed, no camera
            out["prior"] = dict(abs_rel=0.02, delta_1_25=0.99, fov_deg=None, pixels=100)
        return out


def _trained_stages(backend):
    return [(stage, seed) for stage, _, seed in backend.calls["train"]]


# ----------------------------------------------------------------------------- configs


@pytest.mark.parametrize("size", ["tiny", "small"])
def test_every_experiment_config_builds_and_its_arms_validate(size):
    for name in spec.EXPERIMENTS:
        e = spec.load_experiment(name, size)
        assert e.name == name and e.arms, name
        for arm in e.arms:
            spec.validate_arm(e, arm)  # again, explicitly: stages, models, eval, test inputs
            # every arm meets the same evaluation
            assert dict(arm.config.eval) == dict(e.arms[0].config.eval), (name, arm.name)
    main = spec.load_experiment("main", size)
    assert main.arm("vla_2d").policy_stage == "vla_2d"
    assert main.arm("falcon").policy_stage == "stage2"
    fusion = spec.load_experiment("fusion", size)
    assert [a.config.model.head.fusion for a in fusion.arms] == [
        "add",
        "film",
        "cross_attention",
        "cross_attention_tokens",
        "vlm_tokens",
    ]


def test_the_small_size_changes_every_image_size_together():
    e = spec.load_experiment("main", "small")
    c = e.arms[0].config
    assert c.model.vlm.vision.image_size == c.model.esm.img_size == 112
    assert "image_size" not in c.data  # derived from the model (recipe.stages.stage_data_config)
    mc = model_config_from(c)
    assert stage_data_config(c, "stage2", mc)["image_size"] == [112, 112]
    assert c.prepare.resolution == c.eval.resolution == 112
    tiny = spec.load_experiment("main", "tiny").arms[0].config
    assert c.stages.vla_2d.steps == 4 * tiny.stages.vla_2d.steps


def _experiment_file(tmp_path, arms, name="probe", **extra):
    path = tmp_path / f"{name}.py"
    path.write_text(
        "from ml_collections import ConfigDict\n"
        "def get_config():\n"
        "    c = ConfigDict()\n"
        f"    c.name = {name!r}\n"
        "    c.base = 'demo'\n"
        "    c.eval = dict(tasks=['lift'], variations=['default'], episodes=2, baselines=[])\n"
        f"    c.arms = {arms!r}\n"
        + "".join(f"    c.{k} = {v!r}\n" for k, v in extra.items())
        + "    return c\n"
    )
    return str(tmp_path)


def test_bad_arms_fail_naming_the_file_the_arm_and_the_key(tmp_path):
    d = _experiment_file(tmp_path, [dict(name="a", overrides=at("model.head.fusoin", "film"))])
    with pytest.raises(ConfigError) as e:
        spec.load_experiment("probe", "tiny", config_dir=d)
    msg = str(e.value)
    assert f"{tmp_path}/probe.py arm 'a': unknown config key config.model.head.fusoin;" in msg
    assert "fusion" in msg  # the section's keys are listed
    d = _experiment_file(tmp_path, [dict(name="a", overrides=at("eval.episodes", 3))])
    with pytest.raises(ConfigError, match="overrides eval; every arm runs the experiment's eval"):
        spec.load_experiment("probe", "tiny", config_dir=d)
    rgb = [dict(name="rgb", overrides=at("model.esm_depth", False), test_inputs="depth")]
    d = _experiment_file(tmp_path, rgb)
    with pytest.raises(ConfigError, match="test_inputs 'depth' feeds depth=True camera=False"):
        spec.load_experiment("probe", "tiny", config_dir=d)
    d = _experiment_file(tmp_path, [dict(name="a"), dict(name="a")])
    with pytest.raises(ConfigError, match="every arm needs a unique name"):
        spec.load_experiment("probe", "tiny", config_dir=d)
    with pytest.raises(ConfigError, match="no experiment 'nope'"):
        spec.load_experiment("nope", "tiny", config_dir=d)


def test_bad_comparisons_fail_naming_the_file_and_the_pair(tmp_path):
    arms = [dict(name="a"), dict(name="b")]
    cases = [
        ([["a", "c"]], "comparisons\\[0\\] names no arm 'c'; arms: \\['a', 'b'\\]"),
        ([["a", "a"]], "comparisons\\[0\\] \\['a', 'a'\\] compares an arm with itself"),
        ([["a", "b"], ["a", "b"]], "comparisons\\[1\\] .* or repeats a pair"),
        ([["a"]], "comparisons\\[0\\] must be a pair \\[arm, reference\\], got \\['a'\\]"),
    ]
    for comparisons, message in cases:
        d = _experiment_file(tmp_path, arms, comparisons=comparisons)
        with pytest.raises(ConfigError, match=f"{tmp_path}/probe.py: {message}"):
            spec.load_experiment("probe", "tiny", config_dir=d)
    d = _experiment_file(tmp_path, arms, comparisons=[["b", "a"]])
    assert spec.load_experiment("probe", "tiny", config_dir=d).comparisons == (("b", "a"),)


# ----------------------------------------------------------------------------- keys and reuse


def test_stage_keys_follow_what_each_stage_reads():
    fusion = spec.load_experiment("fusion", "tiny")
    plans = {
        a.name: {p.name: p.key for p in runner.plan_stages(a.config, "/w", "tok")}
        for a in fusion.arms
    }
    # one ESM and one 2D model serve every fusion; stages 1 and 2 differ per fusion
    assert len({p["esm_pretrain"] for p in plans.values()}) == 1
    assert len({p["vla_2d"] for p in plans.values()}) == 1
    assert len({p["stage1"] for p in plans.values()}) == 5
    base = fusion.arms[0].config
    keys = {p.name: p.key for p in runner.plan_stages(base, "/w", "tok")}
    for path, value, changed in [
        ("seed", 1, {"esm_pretrain", "vla_2d", "stage1", "stage2"}),
        ("model.esm.depth", 3, {"esm_pretrain", "stage1", "stage2"}),
        ("stages.vla_2d.lr", 5e-4, {"vla_2d", "stage1", "stage2"}),  # downstream follows
        ("stages.stage2.steps", 7, {"stage2"}),
        ("model.esm_camera", False, {"stage1", "stage2"}),
        ("stages.stage1.condition_scheme", "bernoulli", {"stage1", "stage2"}),  # a key not set
    ]:
        c = copy.deepcopy(base)
        spec.apply_tree(c, at(path, value), "test")
        other = {p.name: p.key for p in runner.plan_stages(c, "/w", "tok")}
        assert {k for k in keys if keys[k] != other[k]} == changed, path
    assert {p.name: p.key for p in runner.plan_stages(base, "/w", "tok2")} != keys
    with pytest.raises(
        ConfigError, match="unknown config key config.stages.stage1.condition_schem;"
    ):
        spec.apply_tree(copy.deepcopy(base), at("stages.stage1.condition_schem", "x"), "test")


def test_init_from_sources_resolve_as_the_recipe_resolves_them():
    c = spec.load_experiment("main", "tiny").arm("vla_2d").config  # run_stages: vla_2d only
    assert runner._upstream_stage("stage:vla_2d", c) == "vla_2d"
    assert runner._upstream_stage("stage:esm_pretrain|/ckpt/esm", c) is None  # not run: the path
    assert runner._upstream_stage("/ckpt/esm", c) is None
    c.run_stages = ("stage1",)
    with pytest.raises(ValueError, match="init_from\\[0\\] reads stage 'vla_2d', which does not"):
        runner.plan_stages(c, "/w", "tok")


def test_shared_stages_train_once_per_seed_and_across_experiments(tmp_path):
    backend = ScriptedBackend()
    counts = runner.RunCounts()
    fusion = spec.load_experiment("fusion", "tiny")
    runner.run_experiment(fusion, [0, 1], str(tmp_path), backend=backend, counts=counts)
    trained = _trained_stages(backend)
    for seed in (0, 1):
        assert trained.count(("esm_pretrain", seed)) == 1
        assert trained.count(("vla_2d", seed)) == 1
        assert trained.count(("stage1", seed)) == 5  # one per fusion arm
        assert trained.count(("stage2", seed)) == 5
    assert len(trained) == 24 and len(counts.trained) == 24  # 2 seeds × (1 + 1 + 5 + 5)
    assert backend.calls["prepare"] == 1 and backend.calls["tokenizer"] == 1
    assert len(backend.calls["evaluate"]) == 10  # 5 arms × 2 seeds
    # main's falcon arm is fusion's "add" arm and its 2D arm the shared vla_2d stage: no training
    main = spec.load_experiment("main", "tiny")
    again = ScriptedBackend()
    runner.run_experiment(main, [0, 1], str(tmp_path), backend=again)
    assert again.calls["train"] == []
    assert len(again.calls["evaluate"]) == 4  # main's grid differs from fusion's
    # the 2D arm evaluates the very vla_2d checkpoint FALCON's stage 1 started from
    falcon_stage1 = [c for c in again.calls["evaluate"] if c[0] == "vla_2d"][0][1]
    assert "/stages/vla_2d-" in falcon_stage1


def test_modality_arms_that_train_alike_share_every_stage_and_differ_at_test(tmp_path):
    backend = ScriptedBackend()
    e = spec.load_experiment("modality", "tiny")
    runner.run_experiment(e, [0], str(tmp_path), backend=backend)
    # four training conditions: one ESM, one 2D model, four stage 1 / stage 2 pairs
    assert sorted(s for s, _ in _trained_stages(backend)) == sorted(
        ["esm_pretrain", "vla_2d"] + ["stage1"] * 4 + ["stage2"] * 4
    )
    tests = [(name, inputs) for name, _, inputs in backend.calls["evaluate"]]
    assert ("train_depth_pose/test_rgb", "rgb") in tests and len(tests) == 8
    dropout = e.arm("train_depth_dropout/test_rgb").config.stages
    assert dropout.stage1.condition_scheme == dropout.stage2.condition_scheme == "bernoulli"
    assert "condition_scheme" not in e.arm("train_depth/test_rgb").config.stages.stage1


def test_the_spatial_path_is_measured_once_per_trained_policy_and_tabled(tmp_path):
    """``spatial`` on a finished run: every FALCON arm and seed gets its last stage's measurement
    with its own test inputs (modality: 8 arms, 4 policies per seed), a rerun reads the stored
    ones, the table has each arm's seed interval; an untrained stage is a named error."""
    from falcon_jax.experiments import spatial_use

    e = spec.load_experiment("modality", "tiny")
    runner.run_experiment(e, [0, 1], str(tmp_path), backend=ScriptedBackend())
    calls = []

    def measure(checkpoint, config, stage, test_inputs):
        assert stage == "stage2" and os.path.isdir(checkpoint)
        calls.append((checkpoint, test_inputs))
        seed = int(config.seed)
        metrics = dict.fromkeys(spatial_use.METRICS, 0.5)
        return {**metrics, "mse": 0.1 * (seed + 1), "feature_ratio": None}

    doc = spatial_use.measure_experiment(e, [0, 1], str(tmp_path), measure=measure)
    # 4 policies per seed, each with the test inputs of its arms: 8 (policy, inputs) per seed
    assert len(calls) == 16 and len(set(calls)) == 16
    assert len({c for c, _ in calls}) == 8
    assert {t for _, t in calls} == {"rgb", "depth", "depth_pose"}
    assert sorted(doc["per_seed"]) == sorted(a.name for a in e.arms)
    mse = doc["summary"]["train_depth/test_rgb"]["mse"]
    assert mse["mean"] == pytest.approx(0.15) and mse["seeds"] == 2
    # two seeds: t(0.975, 1) = 12.706, s = 0.0707, half width 12.706 * 0.0707 / sqrt(2)
    assert mse["half_width"] == pytest.approx(12.706 * 0.05, rel=1e-4)
    assert "feature_ratio" not in doc["summary"]["train_rgb/test_rgb"]  # None: no pooled feature
    table = (tmp_path / "modality" / "spatial.md").read_text()
    assert "| train_depth/test_rgb | – | 0.1500 ± 0.6353 |" in table
    spatial_use.measure_experiment(e, [0, 1], str(tmp_path), measure=measure)
    assert len(calls) == 16  # stored measurements are reused
    with pytest.raises(
        ValueError, match=r"arm 'train_rgb/test_rgb' seed 2: stage stage2 .* is not trained"
    ):
        spatial_use.measure_experiment(e, [2], str(tmp_path), measure=measure)


# ----------------------------------------------------------------------------- resume


def test_a_killed_run_resumes_with_only_the_remaining_stages(tmp_path):
    e = spec.load_experiment("main", "tiny")
    killed = ScriptedBackend(kill_after=3)
    with pytest.raises(Killed):
        runner.run_experiment(e, [0, 1], str(tmp_path), backend=killed)
    assert _trained_stages(killed) == [("esm_pretrain", 0), ("vla_2d", 0), ("stage1", 0)]
    assert killed.calls["evaluate"] == []
    rerun = ScriptedBackend()
    counts = runner.RunCounts()
    runner.run_experiment(e, [0, 1], str(tmp_path), backend=rerun, counts=counts)
    assert _trained_stages(rerun) == [
        ("stage2", 0),
        ("esm_pretrain", 1),
        ("vla_2d", 1),
        ("stage1", 1),
        ("stage2", 1),
    ]
    assert len(rerun.calls["evaluate"]) == 4
    # a third run trains and evaluates nothing
    third = ScriptedBackend()
    doc = runner.run_experiment(e, [0, 1], str(tmp_path), backend=third)
    assert third.calls["train"] == [] and third.calls["evaluate"] == []
    assert doc["arm_order"] == ["falcon", "vla_2d"]


def test_a_torn_marker_or_evaluation_is_redone(tmp_path):
    e = spec.load_experiment("main", "tiny")
    runner.run_experiment(e, [0], str(tmp_path), backend=ScriptedBackend())
    stage2 = [d for d in os.listdir(tmp_path / "stages") if d.startswith("stage2-")][0]
    (tmp_path / "stages" / stage2 / store.COMPLETE).write_text('{"stage": "sta')  # torn
    evals = sorted(os.listdir(tmp_path / "evals"))
    (tmp_path / "evals" / evals[0]).unlink()
    (tmp_path / "evals" / f"{evals[0]}.tmp123").write_text("{")  # a rename that never happened
    rerun = ScriptedBackend()
    runner.run_experiment(e, [0], str(tmp_path), backend=rerun)
    assert _trained_stages(rerun) == [("stage2", 0)]
    assert len(rerun.calls["evaluate"]) == 1
    assert json.loads((tmp_path / "stages" / stage2 / store.COMPLETE).read_text())["stage"] == (
        "stage2"
    )


# ----------------------------------------------------------------------------- statistics


def test_t_quantiles_match_the_tables():
    assert stats.t_quantile_975(2) == pytest.approx(4.302653, abs=1e-6)
    assert stats.t_quantile_975(4) == pytest.approx(2.776445, abs=1e-6)
    # Cornish-Fisher beyond the table: t_{0.975, 60} = 2.000298, t_{0.975, 120} = 1.979930
    assert stats.t_quantile_975(60) == pytest.approx(2.000298, abs=1e-5)
    assert stats.t_quantile_975(120) == pytest.approx(1.979930, abs=1e-5)
    with pytest.raises(ValueError, match="df must be >= 1, got 0"):
        stats.t_quantile_975(0)


def _result(rows):
    return dict(rows=[dict(task=t, variation=v, success=s, episodes=n) for t, v, s, n in rows])


def test_intervals_on_scripted_outcomes():
    # three seeds, lift: 2/4, 3/4, 4/4; push: 0/4, 0/4, 1/4
    per_seed = {
        0: _result([("lift", "default", 0.5, 4), ("push", "default", 0.0, 4)]),
        1: _result([("lift", "default", 0.75, 4), ("push", "default", 0.0, 4)]),
        2: _result([("lift", "default", 1.0, 4), ("push", "default", 0.25, 4)]),
    }
    lift, push, overall = stats.summarise_success(per_seed)
    # lift: mean 0.75, sd 0.25, half = 4.302653 * 0.25 / sqrt(3) = 0.621034
    assert lift["per_seed"] == [0.5, 0.75, 1.0]
    assert lift["seeds"]["mean"] == pytest.approx(0.75)
    assert lift["seeds"]["half_width"] == pytest.approx(0.621034, abs=1e-6)
    assert lift["seeds"]["low"] == pytest.approx(0.128966, abs=1e-6)
    # pooled 9 / 12: Wilson centre (0.75 + z²/24) / (1 + z²/12), half z/(1+z²/12)·sqrt(.1875/12 + z²/576)
    z = 1.959963984540054
    centre = (0.75 + z * z / 24) / (1 + z * z / 12)
    half = z / (1 + z * z / 12) * math.sqrt(0.75 * 0.25 / 12 + z * z / 576)
    assert lift["pooled"]["successes"] == 9 and lift["pooled"]["episodes"] == 12
    assert lift["pooled"]["low"] == pytest.approx(centre - half, abs=1e-12)
    assert lift["pooled"]["high"] == pytest.approx(centre + half, abs=1e-12)
    assert (lift["pooled"]["low"], lift["pooled"]["high"]) == pytest.approx(
        (0.4677, 0.9111), abs=1e-4
    )
    # push: mean 1/12, sd = sqrt(((1/12)²·2 + (1/6)²) / 2) = 0.144338
    assert push["seeds"]["half_width"] == pytest.approx(
        4.302653 * 0.1443376 / math.sqrt(3), abs=1e-6
    )
    # overall per seed: 2/8, 3/8, 5/8
    assert overall["task"] == "all" and overall["per_seed"] == [0.25, 0.375, 0.625]
    assert overall["pooled"]["successes"] == 10 and overall["pooled"]["episodes"] == 24
    single = stats.seed_interval([0.4])
    assert single == dict(mean=0.4, half_width=None, low=None, high=None, seeds=1)


def test_paired_differences_on_scripted_outcomes():
    # d = 0.2, 0.1, 0.5: mean 0.266667, sd 0.208167, half = 4.302653 * 0.208167 / sqrt 3
    d = stats.paired_difference([0.5, 0.6, 0.9], [0.3, 0.5, 0.4])
    assert d["per_seed"] == pytest.approx([0.2, 0.1, 0.5])
    assert d["seeds"]["mean"] == pytest.approx(0.266667, abs=1e-6)
    assert d["seeds"]["half_width"] == pytest.approx(0.517115, abs=1e-6)
    assert d["resolved"] is False and (d["above"], d["below"]) == (3, 0)
    # d = 0.10, 0.12, 0.14: half = 4.302653 * 0.02 / sqrt 3 = 0.049683 -> [0.0703, 0.1697]
    d = stats.paired_difference([0.3, 0.32, 0.34], [0.2, 0.2, 0.2])
    assert d["seeds"]["low"] == pytest.approx(0.070317, abs=1e-6) and d["resolved"] is True
    d = stats.paired_difference([0.1, 0.1, 0.1], [0.3, 0.35, 0.4])  # all below: resolved
    assert d["resolved"] is True and (d["above"], d["below"]) == (0, 3)
    assert stats.paired_difference([0.5], [0.25])["resolved"] is None
    with pytest.raises(ValueError, match="equal-length, non-empty per-seed lists, got shapes"):
        stats.paired_difference([0.5, 0.6], [0.5])


def test_the_report_tables_the_declared_paired_differences(tmp_path):
    e = spec.load_experiment("main", "tiny")
    rates = {"falcon": (0.5, 0.6, 0.9), "vla_2d": (0.3, 0.5, 0.4)}
    per_arm = {
        arm: {s: _result([("lift", "default", r, 10)]) for s, r in enumerate(values)}
        for arm, values in rates.items()
    }
    keys = {a: {s: {} for s in range(3)} for a in per_arm}
    doc = report.write_experiment_results(e, [0, 1, 2], per_arm, keys, str(tmp_path), seconds=1.0)
    (row,) = doc["comparisons"]
    assert (row["arm"], row["reference"], row["metric"]) == ("falcon", "vla_2d", "all")
    md = (tmp_path / "main" / "results.md").read_text()
    assert (
        "| falcon − vla_2d | +20.0, +10.0, +50.0 | +26.7 ± 51.7 points "
        "| no (3 of 3 seeds above 0, 0 below) |"
    ) in md
    # the chain experiment compares average lengths, in chain-length units
    from falcon_jax.policy.metrics import chain_metrics

    e = spec.load_experiment("long_horizon", "tiny")
    lengths = {"falcon": ([1, 2, 2, 3], [2, 2, 3, 3]), "vla_2d": ([1, 1, 1, 1], [1, 1, 2, 2])}
    per_arm = {
        arm: {s: dict(chains=chain_metrics(np.array(c))) for s, c in enumerate(chains)}
        for arm, chains in lengths.items()
    }
    keys = {a: {0: {}, 1: {}} for a in per_arm}
    report.write_experiment_results(e, [0, 1], per_arm, keys, str(tmp_path), seconds=1.0)
    md = (tmp_path / "long_horizon" / "results.md").read_text()
    # differences 2.0 - 1.0 and 2.5 - 1.5: mean 1.0, sd 0 -> half 0, the interval [1, 1]
    assert "| falcon − vla_2d | +1.00, +1.00 | +1.00 ± 0.00 | yes: above 0 |" in md
    assert "Paired by seed (average chain length)" in md


def test_chain_intervals_on_scripted_outcomes():
    from falcon_jax.policy.metrics import chain_metrics

    per_seed = {
        0: dict(chains=chain_metrics(np.array([0, 1, 2, 5]))),
        1: dict(chains=chain_metrics(np.array([1, 1, 3, 3]))),
    }
    rows = stats.summarise_chains(per_seed)
    one, two = rows[0], rows[1]
    assert one["per_seed"] == [0.75, 1.0] and one["pooled"]["successes"] == 7
    # two seeds: half = t_{0.975,1} · sd / sqrt 2 = 12.706205 · 0.176777 / 1.414214 = 1.588276
    assert one["seeds"]["half_width"] == pytest.approx(12.706205 * 0.125, abs=1e-6)
    assert two["per_seed"] == [0.5, 0.5] and two["seeds"]["half_width"] == 0.0
    length = rows[-1]
    assert length["task"] == "avg. len" and length["per_seed"] == [2.0, 2.0]
    assert "pooled" not in length


def test_chain_plot_draws_pooled_rates_wilson_bars_and_the_average_length(tmp_path):
    from falcon_jax.policy.metrics import chain_metrics, wilson_interval

    falcon = {
        0: dict(chains=chain_metrics(np.array([0, 1, 2, 5]))),
        1: dict(chains=chain_metrics(np.array([1, 1, 3, 3]))),
    }
    flat = {s: dict(chains=chain_metrics(np.array([1, 1, 1, 1]))) for s in (0, 1)}
    fig = report.chain_figure(
        {"falcon": stats.summarise_chains(falcon), "vla_2d": stats.summarise_chains(flat)}, "t"
    )
    ax = fig.axes[0]
    # pooled over both seeds' 8 chains: 7, 4, 3, 1, 1 reach k = 1..5; the flat arm 8, 0, 0, 0, 0
    for container, counts in zip(ax.containers, ([7, 4, 3, 1, 1], [8, 0, 0, 0, 0])):
        line, _, (bars,) = container
        np.testing.assert_allclose(line.get_ydata(), [100 * c / 8 for c in counts])
        for segment, c in zip(bars.get_segments(), counts):
            low, high = wilson_interval(c, 8)
            np.testing.assert_allclose(segment[:, 1], [100 * low, 100 * high], atol=1e-9)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[0].endswith("(avg. len 2.00 ± 0.00)") and labels[1].endswith(
        "(avg. len 1.00 ± 0.00)"
    )
    # a chain experiment's results come with the plot
    e = spec.load_experiment("long_horizon", "tiny")
    per_arm = {"falcon": falcon, "vla_2d": flat}
    keys = {a: {0: {}, 1: {}} for a in per_arm}
    report.write_experiment_results(e, [0, 1], per_arm, keys, str(tmp_path), seconds=1.0)
    assert (tmp_path / "long_horizon" / "success.png").stat().st_size > 0
    assert "![long_horizon](success.png)" in (tmp_path / "long_horizon" / "results.md").read_text()


# ----------------------------------------------------------------------------- reports


def test_results_files_and_docs_sections_are_rebuilt_from_stored_results(tmp_path, capsys):
    e = spec.load_experiment("main", "tiny")
    runner.run_experiment(e, [0, 1], str(tmp_path), backend=ScriptedBackend())
    out = tmp_path / "main"
    doc = json.loads((out / "results.json").read_text())
    assert doc["seeds"] == [0, 1] and doc["size"] == "tiny"
    overall = doc["arms"]["falcon"]["summary"][-1]
    assert overall["seeds"]["half_width"] == 0.0 and overall["pooled"]["rate"] == 0.5
    assert (out / "success.png").stat().st_size > 0
    md = (out / "results.md").read_text()
    assert "| all | all | 50.0 ± 0.0 % [" in md
    # columns follow the arms: 2 seeds x 16 episodes; 24 / 32 pooled -> Wilson [57.9, 86.7] %,
    # 8 / 32 -> [13.3, 42.1] %
    scripted = ScriptedBackend(success={"falcon": 0.75, "vla_2d": 0.25})
    runner.run_experiment(e, [0, 1], str(tmp_path / "scripted"), backend=scripted)
    md = (tmp_path / "scripted" / "main" / "results.md").read_text()
    assert "| lift | height_3cm | 75.0 ± 0.0 % [58–87] | 25.0 ± 0.0 % [13–42] |" in md
    docs = tmp_path / "results.md"
    begin, end = report.section_markers("main")
    lines = ["# Results", "kept", ""]
    for name in spec.EXPERIMENTS:
        b, en = report.section_markers(name)
        lines += [b, "old", en]
    docs.write_text("\n".join(lines) + "\n")
    text = report.rebuild_docs(str(tmp_path), str(docs), figure_dir=str(tmp_path / "fig"))
    assert "kept" in text and "old" not in text
    section = text.split(begin)[1].split(end)[0]
    assert "| lift | default | 50.0 ± 0.0 % [" in section
    assert "![main](fig/main.png)" in section and (tmp_path / "fig" / "main.png").exists()
    fusion = text.split(report.section_markers("fusion")[0])[1]
    assert fusion.startswith("\n" + report.NOT_RUN)
    # `report NAME`: only the named sections are rebuilt; the others keep their text
    from falcon_jax.experiments.__main__ import main as cli

    docs.write_text("\n".join(lines) + "\n")
    assert cli(["report", "main", "--workdir", str(tmp_path), "--doc", str(docs)]) == 0
    text = docs.read_text()
    assert "| lift | default | 50.0 ± 0.0 % [" in text.split(begin)[1].split(end)[0]
    assert text.split(report.section_markers("fusion")[0])[1].startswith("\nold\n")
    assert (tmp_path / "results" / "main.png").exists()  # beside the page, not in the repo
    assert cli(["report", "mian", "--workdir", str(tmp_path), "--doc", str(docs)]) == 1
    assert "report: no experiment 'mian'; experiments: ['main'," in capsys.readouterr().err
    docs.write_text("# no markers\n")
    with pytest.raises(ValueError, match="no section markers for experiment 'main'"):
        report.rebuild_docs(str(tmp_path), str(docs))


def test_the_esm_is_measured_once_per_pretrained_esm_and_tabled(tmp_path):
    e = spec.load_experiment("esm", "tiny")
    assert e.esm_quality == dict(
        episodes=4,
        seed=1000,
        batch_size=16,
        batches=4,
        inputs=["rgb", "depth", "depth_pose"],
        prior=True,
    )
    backend = ScriptedBackend()
    counts = runner.RunCounts()
    runner.run_experiment(e, [0, 1], str(tmp_path), backend=backend, counts=counts)
    # esm_none pre-trains no ESM; the three lengths are three ESM stages per seed
    assert len(backend.calls["esm"]) == 6 and len(set(backend.calls["esm"])) == 6
    assert all(stage.startswith("esm_pretrain-") for stage, _ in backend.calls["esm"])
    doc = json.loads((tmp_path / "esm" / "results.json").read_text())
    assert sorted(doc["esm_quality"]) == ["esm_x0.25", "esm_x1", "esm_x4"]
    rgb = doc["esm_quality"]["esm_x1"]["summary"]["rgb"]["abs_rel"]
    # seeds give 0.1 and 0.2: mean 0.15, half-width t(0.975, 1) * 0.0707 / sqrt(2) = 12.706 * 0.05
    assert rgb["mean"] == pytest.approx(0.15) and rgb["half_width"] == pytest.approx(0.6353, 1e-3)
    md = (tmp_path / "esm" / "results.md").read_text()
    assert "| esm_x1 | rgb | 0.150 ± 0.635 | 90.0 ± 0.0 | 2.00 ± 0.00 |" in md
    assert "| esm_x1 | depth | 0.075 ± 0.318 |" in md and "| esm_none | rgb |" not in md
    assert f"| esm_x1 | {report.PRIOR_LABEL} | 0.020 ± 0.000 | 99.0 ± 0.0 | – |" in md
    assert "one constant prediction, the per-pixel mean" in md
    # a rerun measures nothing again; main's FALCON arm has the very ESM of esm_x1
    again = ScriptedBackend()
    runner.run_experiment(e, [0, 1], str(tmp_path), backend=again)
    runner.run_experiment(
        spec.load_experiment("main", "tiny"), [0, 1], str(tmp_path), backend=again
    )
    assert again.calls["esm"] == [] and again.calls["train"] == []
    with pytest.raises(
        ConfigError, match=r"esm_quality: unknown keys \['frames'\]; known keys: \['batch_size'"
    ):
        spec.load_experiment(
            "probe",
            config_dir=_experiment_file(tmp_path, [dict(name="a")], esm_quality=dict(frames=3)),
        )
    with pytest.raises(ConfigError, match=r"esm_quality.prior must be true or false, got 'yes'"):
        spec.load_experiment(
            "probe",
            config_dir=_experiment_file(tmp_path, [dict(name="a")], esm_quality=dict(prior="yes")),
        )


def test_the_depth_prior_is_the_per_pixel_mean_of_valid_depth():
    from falcon_jax.experiments.esm_quality import mean_depth_map

    depths = [np.array([[[1.0, 2.0]], [[3.0, 9.0]]]), np.array([[[5.0, 4.0]]])]
    masks = [np.array([[[True, False]], [[True, False]]]), np.array([[[True, False]]])]
    # pixel 0: (1 + 3 + 5) / 3; pixel 1 never valid: the mean of every valid pixel, also 3
    np.testing.assert_allclose(mean_depth_map(depths, masks), [[3.0, 3.0]])
    masks[1] = np.array([[[True, True]]])
    np.testing.assert_allclose(mean_depth_map(depths, masks), [[3.0, 4.0]])
    with pytest.raises(ValueError, match="no valid depth pixel"):
        mean_depth_map(depths, [np.zeros_like(m) for m in masks])


def test_the_docs_page_has_a_section_per_experiment_written_by_the_report():
    """Each section is the report's text: "not run", or a stored run with its provenance line
    and its table (numbers reach the page only through ``report``)."""
    text = open(report.RESULTS_DOC).read()
    for name in spec.EXPERIMENTS:
        begin, end = report.section_markers(name)
        body = text.split(begin)[1].split(end)[0].strip()
        if body == report.NOT_RUN:
            continue
        assert body.startswith("Size `"), name
        assert f"`python -m falcon_jax.experiments run {name} --seeds " in body, name
        assert "| task | variation |" in body, name


# ----------------------------------------------------------------------------- end to end


def _tiny_arm_config(tmp_path):
    """configs/demo.py at the micro size of falcon_jax.models.sizes, 28² images, one step per
    stage, on a tiny random store (no simulator collection: its expert compile alone takes
    minutes)."""
    from test_train_falcon import load_config, make_store

    from falcon_jax.models.components import VLA_2D
    from falcon_jax.models.sizes import model_configs
    from falcon_jax.recipe.configs_lib import load_config_file, model_section

    make_store(tmp_path / "data" / "store")  # where runner.seeded points data.data_dir
    tiny = load_config("tiny")
    demo = load_config_file(os.path.join(spec.CONFIG_DIR, "demo.py"))
    c = copy.deepcopy(demo)
    del c["prepare"]
    # the micro size (one layer per stack): what is tested is the runner, and compiling is most
    # of this test's time
    vlm, esm, head = model_configs("micro", head=dict(chunk=demo.model.head.chunk))
    c.model = model_section(vlm, esm, head, esm_depth=True, esm_camera=True)
    c.data = tiny.data  # depth and cameras load because the model reads them
    c.data.text_length = 24  # the suite's prompts (configs/tiny.py's 16 fits its store only)
    c.tokenizer.corpus = ["pick up the red block"]
    # No ESM pre-training (its compile alone is 1-2 min here): stage 1 starts from the 2D model
    # and a fresh ESM; the shared ESM is covered by the scripted-backend tests.
    c.run_stages = ("vla_2d", "stage1", "stage2")
    c.stages.stage1.init_from = [dict(source="stage:vla_2d", components=list(VLA_2D))]
    for stage in c.stages.values():
        stage.steps = 1
        stage.batch_size = 4  # the test process has 4 CPU devices (conftest)
    c.progress_bar = False
    c.eval.tasks = ["lift"]
    c.eval.variations = ["default"]
    c.eval.episodes = 2
    c.eval.batch_size = 2
    c.eval.resolution = 28
    c.eval.baselines = []
    c.eval.videos = 0
    return c


@pytest.mark.slow
def test_end_to_end_at_the_smallest_size(tmp_path):
    """Trains each stage one step and evaluates 2 episodes, for FALCON and the 2D arm sharing
    the vla_2d stage; a rerun does nothing."""
    c = _tiny_arm_config(tmp_path)
    two_d = copy.deepcopy(c)
    two_d.run_stages = ("vla_2d",)
    arms = (Arm("falcon", {}, c, "as_trained"), Arm("vla_2d", {}, two_d, "as_trained"))
    e = Experiment("smoke", "test", "", "tiny", "success", to_jsonable(c.eval), arms)
    counts = runner.RunCounts()
    doc = runner.run_experiment(
        e, [0], str(tmp_path), backend=runner.RecipeBackend(progress=False), counts=counts
    )
    assert len(counts.trained) == 3 and len(counts.evaluated) == 2  # vla_2d trained once
    for arm in ("falcon", "vla_2d"):
        result = doc["arms"][arm]["per_seed"]["0"]
        assert result["episodes"] == 2 and 0.0 <= result["success"] <= 1.0
    again = runner.RunCounts()
    runner.run_experiment(e, [0], str(tmp_path), backend=runner.RecipeBackend(), counts=again)
    assert again.trained == [] and again.evaluated == []
