"""FALCON's stages end to end on the generic trainer (tiny config, a tiny random store on disk):
ESM pre-training, Kosmos-VLA-2D, stage 1 and stage 2 train; freezing is bit-exact and frozen
parameters hold no optimizer state; a stage resumes exactly; rule coverage is strict."""

import importlib.util
import os

import jax
import numpy as np
import pytest

from falcon_jax.convert.common import flatten_tree
from falcon_jax.data.ingest import write_episodes
from falcon_jax.data.transforms import StandardEpisode
from falcon_jax.recipe.stages import run_recipe
from falcon_jax.recipe.task import build_task, stage_config
from falcon_jax.train import StageConfig, StageRulesError, frozen_state_paths, make_optimizer

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_config(name="tiny"):
    spec = importlib.util.spec_from_file_location(name, os.path.join(REPO, "configs", f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()


def make_store(root, n_episodes=4, n=6, hw=(28, 28)):
    rng = np.random.default_rng(0)
    eps = []
    for e in range(n_episodes):
        action = rng.uniform(-1, 1, size=(n, 7)).astype(np.float32)
        action[:, 6] = rng.integers(0, 2, n)
        k = np.array([[20.0, 0, 14], [0, 20.0, 14], [0, 0, 1]], np.float32)
        ext = np.repeat(np.eye(3, 4, dtype=np.float32)[None], n, 0)
        ext[:, 2, 3] = 0.5 + 0.01 * np.arange(n)  # the camera moves along z
        ep = StandardEpisode(
            images={"primary": rng.integers(0, 256, (n, *hw, 3), dtype=np.uint8)},
            image_formats={"primary": "raw"},
            action=action,
            proprio=rng.normal(size=(n, 8)).astype(np.float32),
            language=["pick up the red block", "open the drawer"][e % 2],
            depth={"primary": rng.uniform(0.5, 2.0, (n, *hw)).astype(np.float32)},
            depth_mask={"primary": np.ones((n, *hw), bool)},
            intrinsics={"primary": np.repeat(k[None], n, 0)},
            extrinsics={"primary": ext},
        )
        eps.append(ep)
    write_episodes(eps, str(root), "sim_tiny", "train")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("falcon_train")
    make_store(root / "store")
    cfg = load_config()
    cfg.data.data_dir = str(root / "store")
    cfg.stages.stage1.init_from = list(cfg.stages.stage1.init_from) + [
        dict(source="stage:esm_pretrain", paths=["esm"])
    ]
    cfg.run_stages = ("esm_pretrain", "vla_2d", "stage1", "stage2")
    results = run_recipe(cfg, str(root / "run"))
    return cfg, root, results


def _flat(tree):
    return {k: np.asarray(v) for k, v in flatten_tree(jax.device_get(tree)).items()}


@pytest.mark.slow
def test_every_stage_trains_and_freezes_exactly(trained):
    cfg, root, results = trained
    esm = _flat(results["esm_pretrain"].state.params)
    vla = _flat(results["vla_2d"].state.params)
    s1 = _flat(results["stage1"].state.params)
    s2 = _flat(results["stage2"].state.params)
    for res in results.values():
        assert int(res.state.step) == 4
    # stage 1: everything but the adapter and the action token is exactly what it was loaded as
    for k, v in s1.items():
        if k.startswith("head/spatial_injector") or k == "action_token":
            continue
        src = vla.get(k, esm.get(k))
        assert src is not None, k
        np.testing.assert_array_equal(v, src, err_msg=f"stage1 changed frozen {k}")
    assert np.abs(s1["head/spatial_injector/proj1_0/kernel"]).max() > 0  # left its zero init
    # stage 2: ESM and predictor untouched, VLM trained
    for k, v in s2.items():
        if k.startswith("esm/") or k.startswith(("head/mlp", "head/actions", "head/gripper")):
            np.testing.assert_array_equal(v, s1[k], err_msg=f"stage2 changed frozen {k}")
    changed = [k for k in s2 if k.startswith("vlm/") and not np.array_equal(s2[k], s1[k])]
    assert changed, "stage 2 must train the VLM"
    for name in ("stage1", "stage2"):
        res = results[name]
        mask = res.program.optimizer.mask
        assert frozen_state_paths(res.state.opt_state, res.state.params, mask) == []
    # the assets a policy needs are in every checkpoint
    assert os.path.exists(root / "run" / "tokenizer.json")


@pytest.mark.slow
def test_stage_resumes_bit_exactly(trained, tmp_path):
    cfg, root, _ = trained
    cfg = load_config()
    cfg.data.data_dir = str(root / "store")
    full = run_recipe(cfg, str(tmp_path / "a"), stages=["vla_2d"])["vla_2d"]
    cfg.stages.vla_2d.steps = 2
    run_recipe(cfg, str(tmp_path / "b"), stages=["vla_2d"])
    cfg.stages.vla_2d.steps = 4
    resumed = run_recipe(cfg, str(tmp_path / "b"), stages=["vla_2d"])["vla_2d"]
    assert resumed.resumed_from == 2
    a, b = _flat(full.state.params), _flat(resumed.state.params)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    oa = jax.tree_util.tree_leaves(jax.device_get(full.state.opt_state))
    ob = jax.tree_util.tree_leaves(jax.device_get(resumed.state.opt_state))
    assert len(oa) == len(ob) > 0
    for x, y in zip(oa, ob):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_stage_rules_cover_the_falcon_tree_exactly_once():
    """The derived rules put every leaf in one group; the trained leaves are exactly the paper's
    (stage 1: adapter + action token; stage 2: VLM + adapter + action token)."""
    cfg = load_config()
    task = build_task(cfg, "stage2")
    params = jax.eval_shape(task.init_params, jax.random.PRNGKey(0))
    paths = set(flatten_tree(params))
    expected = {
        "stage1": {p for p in paths if p.startswith(("head/spatial_injector/", "action_token"))},
        "stage2": {
            p for p in paths if p.startswith(("vlm/", "head/spatial_injector/", "action_token"))
        },
    }
    for name in ("stage1", "stage2"):
        opt = make_optimizer(StageConfig.from_dict(stage_config(name, cfg.stages[name])), params)
        trainable = {k for k, m in flatten_tree(opt.mask).items() if m}
        assert trainable == expected[name], sorted(trainable ^ expected[name])
    rules = stage_config("stage1", cfg.stages.stage1)
    missing = dict(
        rules,
        rules=[r for r in rules["rules"] if not r[0].startswith("vlm")],
        allow_unused_rules=False,
    )
    with pytest.raises(StageRulesError, match="vlm/"):
        make_optimizer(StageConfig.from_dict(missing), params)
