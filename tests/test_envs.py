"""MJX tabletop suite: API purity, batching, variation axes, chains and input errors (CPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax.envs import env as E
from falcon_jax.envs import tasks as T


@pytest.fixture(scope="module")
def env():
    return E.make_env(E.EnvConfig(resolution=56, render=False))


@pytest.fixture(scope="module")
def jitted(env):
    return {
        "reset": jax.jit(env.reset),
        "step": jax.jit(env.step),
        "vreset": jax.jit(jax.vmap(env.reset)),
        "vstep": jax.jit(jax.vmap(env.step)),
    }


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True) for x, y in zip(la, lb))


def test_tables(env):
    assert len(env.task_names) >= 8 and len(set(env.task_names)) == len(env.task_names)
    strings, index, held = T.instruction_tables()
    assert env.instructions == strings and len(held) == len(strings)
    # every task has training and held-out paraphrases, and the held-out set is disjoint
    for t in range(T.N_TASKS):
        train_ids = {i for i in index[t, : T.N_TRAIN_PARAPHRASES].ravel() if i >= 0}
        held_ids = {i for i in index[t, T.N_TRAIN_PARAPHRASES :].ravel() if i >= 0}
        assert train_ids and held_ids and not train_ids & held_ids
        assert all(held[i] for i in held_ids) and not any(held[i] for i in train_ids)
    assert "stack the red block on the blue block" in strings


def test_reset_step_pure_and_deterministic(env, jitted):
    key = jax.random.PRNGKey(7)
    s1 = jitted["reset"](key, 2, 0)
    s2 = jitted["reset"](key, 2, 0)
    assert _leaves_equal(s1, s2)
    s3 = jitted["reset"](jax.random.PRNGKey(8), 2, 0)
    assert not np.allclose(np.asarray(s1.data.qpos), np.asarray(s3.data.qpos))
    a = jnp.array([0.3, -0.2, -0.5, 0.0, 0.1, 0.2, -1.0])
    n1, n2 = jitted["step"](s1, a), jitted["step"](s1, a)
    assert _leaves_equal(n1, n2)
    # the input state is untouched (pure function)
    assert _leaves_equal(s1, s2)
    assert int(n1.info["step"]) == 1 and int(n1.info["error"]) == 0
    # the action moved the end effector in the commanded direction
    d = np.asarray(n1.obs["state"][:3] - s1.obs["state"][:3])
    assert d[0] > 0.003 and d[1] < -0.002 and d[2] < -0.005
    assert float(n1.obs["state"][7]) == -1.0  # gripper command: close


def test_vmapped_reset_equals_single_resets(env, jitted):
    n = 8
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    tasks = jnp.arange(n) % T.N_TASKS
    variations = jnp.arange(n) % len(T.VARIATION_NAMES)
    batch = jitted["vreset"](keys, tasks, variations)
    for i in range(n):
        single = jitted["reset"](keys[i], tasks[i], variations[i])
        assert _leaves_equal(jax.tree_util.tree_map(lambda x: x[i], batch), single)


def test_vmapped_step_equals_single_steps(env, jitted):
    # A batch mixing tasks and variations (and so different parked slots per world) must evolve like
    # the same worlds stepped one at a time: per-world model fields (sizes, parked-slot gravity
    # compensation) must not leak between worlds, and parked slots must touch nothing.
    n, n_steps = 4, 5
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    tasks = jnp.array(
        [T.task_id(t) for t in ("stack", "pick_place", "push_left", "lift")], jnp.int32
    )
    variations = jnp.array(
        [T.variation_id(v) for v in ("default", "clutter", "height_6cm", "scale_large")], jnp.int32
    )
    actions = jax.random.uniform(jax.random.PRNGKey(1), (n_steps, n, 7), minval=-1.0, maxval=1.0)
    actions = actions.at[..., 2].add(-0.5)  # mostly downwards, towards the objects
    batch = jitted["vreset"](keys, tasks, variations)
    singles = [jitted["reset"](keys[i], tasks[i], variations[i]) for i in range(n)]
    idx = env.index

    def parked_qpos(s):  # (n_parked, 7) free-joint positions and quaternions of the parked slots
        adr = np.asarray(idx.obj_qpos)[~np.asarray(s.episode.active)]
        return np.stack([np.asarray(s.data.qpos)[a : a + 7] for a in adr])

    parked0 = [parked_qpos(s) for s in singles]
    for t in range(n_steps):
        batch = jitted["vstep"](batch, actions[t])
        singles = [jitted["step"](s, actions[t, i]) for i, s in enumerate(singles)]
        for i, s in enumerate(singles):
            b = jax.tree_util.tree_map(lambda x: x[i], batch)
            np.testing.assert_allclose(
                b.data.qpos, s.data.qpos, atol=1e-4, err_msg=f"step {t} world {i}"
            )
            np.testing.assert_allclose(
                b.data.qvel, s.data.qvel, atol=1e-2, err_msg=f"step {t} world {i}"
            )
            np.testing.assert_allclose(b.obs["state"], s.obs["state"], atol=1e-4)
            assert (
                bool(b.done) == bool(s.done) and int(b.info["error"]) == int(s.info["error"]) == 0
            )
    for s, p0 in zip(singles, parked0):
        # parked slots float in place, upright (gravity compensated, no contacts)
        np.testing.assert_allclose(parked_qpos(s), p0, atol=1e-5)
        np.testing.assert_allclose(
            p0[:, 3:], np.tile([1.0, 0.0, 0.0, 0.0], (len(p0), 1)), atol=1e-6
        )


def _axis_fields(env, s):
    idx = env.index
    ep = s.episode
    a = int(ep.obj_a)
    pos = np.asarray(s.data.xpos[idx.obj_body])
    return {
        "a_xy": pos[a, :2],
        "a_z": pos[a, 2],
        "a_size": np.asarray(ep.obj_half[a]),
        "a_rgba": np.asarray(ep.geom_rgba[idx.obj_visual_geom[a]]),
        "others_xy": np.stack([pos[i, :2] for i in range(E.N_OBJ) if i != a and ep.active[i]])
        if int(ep.active.sum()) > 1
        else np.zeros((0, 2)),
        "active": np.asarray(ep.active),
        "instruction": int(ep.instruction),
        "table": int(ep.table),
        "extrinsics": np.asarray(ep.extrinsics),
        "pedestal": np.asarray(s.data.mocap_pos[idx.pedestal_mocap]),
        "gripper": np.asarray(s.data.qpos[idx.gripper_qpos]),
    }


# variation → fields it may change (everything else must be identical to "default")
_CLAIMS = {
    "scale_small": {"a_size", "a_z"},
    "scale_large": {"a_size", "a_z"},
    "height_3cm": {"a_z", "pedestal"},
    "height_6cm": {"a_z", "pedestal"},
    "unseen_color": {"a_rgba", "instruction"},
    "unseen_shape": {"a_size", "a_z", "instruction"},
    "unseen_object": {"a_size", "a_z", "a_rgba", "instruction"},
    "background_1": {"table"},
    "background_2": {"table"},
    "background_3": {"table"},
    "no_distractors": {"active", "others_xy"},
    "clutter": {"active", "others_xy"},
    "paraphrase": {"instruction"},
    "camera": {"extrinsics"},
}


@pytest.mark.parametrize("task", ["pick_place", "lift"])
def test_variation_axes_change_only_what_they_claim(env, jitted, task):
    key = jax.random.PRNGKey(11)
    t = T.task_id(task)
    names = T.VARIATION_NAMES
    states = jitted["vreset"](
        jnp.stack([key] * len(names)), jnp.full(len(names), t), jnp.arange(len(names))
    )
    pick = lambda i: jax.tree_util.tree_map(lambda x: x[i], states)  # noqa: E731
    base = _axis_fields(env, pick(0))
    for i, name in enumerate(names[1:], start=1):
        f = _axis_fields(env, pick(i))
        changed = {
            k
            for k in base
            if np.shape(base[k]) != np.shape(f[k]) or not np.allclose(base[k], f[k], atol=1e-6)
        }
        assert changed <= _CLAIMS[name], (name, changed - _CLAIMS[name])
        assert changed, f"variation {name} changed nothing"
    # the claims are the right way round
    v = {n: _axis_fields(env, pick(i)) for i, n in enumerate(names)}
    assert v["scale_small"]["a_size"][0] < base["a_size"][0] < v["scale_large"]["a_size"][0]
    assert v["height_6cm"]["a_z"] == pytest.approx(base["a_z"] + 0.06, abs=1e-5)
    assert v["clutter"]["active"].sum() == base["active"].sum() + 2
    assert env.held_out_instruction[v["paraphrase"]["instruction"]]
    assert not env.held_out_instruction[base["instruction"]]
    assert (
        "pink" in env.instructions[v["unseen_color"]["instruction"]]
        or "cyan" in env.instructions[v["unseen_color"]["instruction"]]
        or "white" in env.instructions[v["unseen_color"]["instruction"]]
    )


def test_bad_inputs(env, jitted):
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="unknown task 'fly'"):
        env.reset(key, "fly", "default")
    with pytest.raises(ValueError, match="unknown variation 'rainy'"):
        env.reset(key, "lift", "rainy")
    with pytest.raises(ValueError, match=r"task id must be in \[0, 13\), got 99"):
        env.reset(key, 99, 0)
    s = jitted["reset"](key, 0, 0)
    with pytest.raises(ValueError, match=r"action must have shape \(7,\).*got \(6,\)"):
        env.step(s, jnp.zeros(6))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(s, jnp.array([0.0, jnp.nan, 0, 0, 0, 0, 1.0]))
    # inside jit: a flag the caller can check, the world holds still, the episode ends
    bad = jitted["step"](s, jnp.array([0.0, jnp.nan, 0, 0, 0, 0, 1.0]))
    assert int(bad.info["error"]) & E.ERR_NAN_ACTION and bool(bad.done)
    with pytest.raises(ValueError, match="non-finite action"):
        env.check(bad)
    # traced out-of-range ids are flagged too
    flagged = jitted["reset"](key, jnp.int32(42), jnp.int32(0))
    assert int(flagged.info["error"]) & E.ERR_BAD_TASK
    with pytest.raises(ValueError, match="unknown EnvConfig keys"):
        E.EnvConfig.from_dict({"resolution": 56, "fov": 3})
    with pytest.raises(ValueError, match="multiple of 14"):
        E.EnvConfig(resolution=50)


def test_chain_sampling_and_subtask_switch(env):
    rs = jax.jit(env.reset_chain)
    sw = jax.jit(env.set_subtask)
    nxt = jax.jit(env.next_subtask)
    for seed in range(3):
        s = rs(jax.random.PRNGKey(seed))
        chain = np.asarray(s.info["chain"])
        assert chain.shape == (E.CHAIN_LEN, 4) and (chain[:, 0] >= 0).all()
        assert (chain[1:, 0] != chain[:-1, 0]).all()  # no family twice in a row
        # feasibility of the drawer / light sequence
        drawer_open = float(env._drawer_opening(s.data)) > 0.05
        light = bool(s.info["light_on"])
        for t in chain[:, 0]:
            name = T.TASK_NAMES[t]
            if name == "open_drawer" or name == "drawer_place":
                assert not drawer_open
                drawer_open = True
            if name == "close_drawer":
                assert drawer_open
                drawer_open = False
            if name in ("light_on", "light_off"):
                assert light == (name == "light_off")
                light = not light
        assert int(s.episode.task) == chain[0, 0]
        s2 = nxt(s)
        assert int(s2.episode.task) == chain[1, 0] and int(s2.info["chain_index"]) == 1
        assert env.instructions[int(s2.episode.instruction)]
    # success is judged relative to the subtask start: switching on the light only succeeds once
    # the light changes from off to on after the switch (CALVIN's task oracle).
    s = sw(s, T.task_id("light_on"), -1, -1, -1, 0)
    s = s.replace(info=dict(s.info, light_on=jnp.bool_(True), start_light=jnp.bool_(True)))
    assert not bool(env.predicates(s)[T.task_id("light_on")])
    s = s.replace(info=dict(s.info, start_light=jnp.bool_(False)))
    assert bool(env.predicates(s)[T.task_id("light_on")])
