"""The task registry: a family added through the registry alone works everywhere (CPU).

A throwaway family "touch" (bring the TCP within 3 cm above block A) is declared here and appended
to the default registry in a fresh env; nothing else is edited. It must reset, step, succeed under
its own expert in a vmapped batch mixed with existing tasks, enter the chain sampler, and leave
every existing task's id, instruction ids and results unchanged.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax.envs import chains as C
from falcon_jax.envs import env as E
from falcon_jax.envs import experts as X
from falcon_jax.envs import registry as G
from falcon_jax.envs.descriptors import KIND_BLOCK
from falcon_jax.envs.programs import OPEN, Program

N_STEPS = 40
CONFIG = E.EnvConfig(resolution=56, render=False)


def touch_success(v):
    top = v.pa[2] + v.ha[2]
    near_xy = jnp.linalg.norm(v.tcp[:2] - v.pa[:2]) < 0.02
    return near_xy & (v.tcp[2] > top) & (v.tcp[2] < top + 0.03)


def touch_expert(c):
    hover = jnp.concatenate([c.grasp_xy, (c.pa[2] + c.ha[2] + 0.015)[None]])
    prog = Program().add(c.above_a, c.gyaw, OPEN, tol=0.012, max_steps=30)
    return prog.add(hover, c.gyaw, OPEN, tol=0.005, max_steps=20)


TOUCH = G.TaskDef(
    name="touch",
    templates=(
        "touch the {a}",
        "reach to the {a}",
        "hover just above the {a}",
        "move the gripper over the {a}",
        "bring the hand right above the {a}",
        "go and almost touch the {a}",
    ),
    time_limit=N_STEPS,
    a_kinds=(KIND_BLOCK,),
    success=touch_success,
    expert=touch_expert,
    chain=G.ChainRule(args=C.each_object, feasible=lambda v: v.fa),
)


@pytest.fixture(scope="module")
def envs():
    base = E.make_env(CONFIG)
    return base, E.TabletopEnv(CONFIG, G.default_registry().with_task(TOUCH))


def _expert_rollout(env):
    def one(key, task):
        k_env, k_ex = jax.random.split(key)
        state = env.reset(k_env, task, 0)
        ex = X.init(k_ex)

        def body(carry, _):
            s, e = carry
            action, e = X.act(env, e, s)
            s = env.step(s, action)
            return (s, e), (action, s.info["success"], s.data.qpos)

        _, traj = jax.lax.scan(body, (state, ex), None, length=N_STEPS)
        return state, traj

    return jax.jit(jax.vmap(one))


def test_tables_append_touch_last(envs):
    base, env = envs
    n = base.registry.n
    assert env.task_names == base.task_names + ("touch",)
    assert env.task_id("touch") == n and all(
        env.task_id(name) == i for i, name in enumerate(base.task_names)
    )
    s0, i0, h0 = base.registry.instruction_tables
    s1, i1, h1 = env.registry.instruction_tables
    assert s1[: len(s0)] == s0 and np.array_equal(h1[: len(h0)], h0)
    assert np.array_equal(i1[:n], i0)  # existing instruction ids unchanged
    assert s1[i1[n, 0, 0, 0]] == "touch the red block"
    assert h1[i1[n, 4, 0, 0]] and not h1[i1[n, 0, 0, 0]]
    # the chain candidates gain touch's rows at the end (default ChainRule.order), nothing else
    c0, c1 = base.chain_candidates(), env.chain_candidates()
    assert np.array_equal(c1[: len(c0)], c0)
    assert c1[len(c0) :].tolist() == [[n, o, -1, -1] for o in C.CHAIN_OBJECTS.objects]
    with pytest.raises(ValueError, match=r"unknown task 'fly'; expected one of .*touch"):
        env.task_id("fly")
    with pytest.raises(ValueError, match=r"task id must be in \[0, 14\), got 14"):
        env.reset(jax.random.PRNGKey(0), 14, 0)


@pytest.mark.slow
def test_mixed_batch_touch_succeeds_and_existing_tasks_unchanged(envs):
    base, env = envs
    n = base.registry.n
    tasks = jnp.array([n, base.task_id("stack"), n, base.task_id("lift")], jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(2), len(tasks))
    state, (action, success, qpos) = jax.device_get(_expert_rollout(env)(keys, tasks))
    touch = np.asarray(tasks) == n
    # touch worlds: a block A, a touch instruction, not solved at reset, solved by its expert
    assert (state.episode.obj_a[touch] >= 0).all()
    touch_ids = set(env.registry.instruction_tables[1][n].ravel().tolist()) - {-1}
    assert set(state.episode.instruction[touch].tolist()) <= touch_ids
    assert not state.info["success"].any()
    assert success[touch, -1].all() and not success[touch, 0].any()  # (B, T) trajectories
    # the existing tasks' worlds give exactly what the default env gives
    # (same batch size: the touch worlds run lift in the default env and are not compared)
    keep = np.nonzero(~touch)[0]
    base_tasks = jnp.where(tasks == n, base.task_id("lift"), tasks)
    ref_state, (ref_action, ref_success, ref_qpos) = jax.device_get(
        _expert_rollout(base)(keys, base_tasks)
    )
    for got, want in ((action, ref_action), (success, ref_success), (qpos, ref_qpos)):
        np.testing.assert_array_equal(got[keep], want[keep])
    for got, want in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(ref_state)):
        np.testing.assert_array_equal(np.asarray(got)[keep], np.asarray(want)[keep])


@pytest.mark.slow
def test_chain_sampler_draws_touch(envs):
    _, env = envs
    n = env.registry.n - 1
    states = jax.jit(jax.vmap(env.reset_chain))(jax.random.split(jax.random.PRNGKey(1), 8))
    chains = np.asarray(states.info["chain"])
    assert (chains[:, 1:, 0] != chains[:, :-1, 0]).all()  # never the same family twice in a row
    rows = chains[chains[:, :, 0] == n]
    assert len(rows) > 0 and set(rows[:, 1]) <= set(C.CHAIN_OBJECTS.objects)


def test_bad_declarations():
    with pytest.raises(ValueError, match="TaskDef 'touch': expected 6 templates"):
        dataclasses.replace(TOUCH, templates=TOUCH.templates[:5])
    with pytest.raises(ValueError, match=r"template 'touch it' must name \{a\}"):
        dataclasses.replace(TOUCH, templates=("touch it",) + TOUCH.templates[1:])
    with pytest.raises(ValueError, match=r"task names registered twice: \['touch'\]"):
        G.default_registry().with_task(TOUCH).with_task(TOUCH)
    with pytest.raises(ValueError, match="Placement.push_dir must be -1, 0 or \\+1, got 2"):
        G.Placement(push_dir=2)
