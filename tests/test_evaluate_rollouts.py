"""The closed-loop evaluator's jitted rollouts on a scripted environment and actor.

``make_episode_rollout`` and ``make_chain_rollout`` only need an environment with ``reset`` /
``reset_chain`` / ``step`` / ``next_subtask`` and an actor with ``init_state`` / ``step``; the
scripted ones here make every outcome known in advance, so the rollouts' success flags, the
frozen state of finished worlds, the per-sub-task actor reset and the "in a row" chain count are
checked against hand-computed values. :class:`EpisodeGrid` (the episodes and result bookkeeping
the in-process and the remote evaluator share) is checked on a stand-in environment.
"""

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax.envs import tasks as task_defs
from falcon_jax.policy.evaluate import (
    EpisodeGrid,
    EvalConfig,
    make_chain_rollout,
    make_episode_rollout,
)

# SCRIPT[world, subtask]: whether that world's sub-task can succeed. World 2 fails sub-task 1
# but could succeed at sub-task 2: a chain counts only the sub-tasks done in a row.
SCRIPT = np.array(
    [
        [1, 1, 1, 1],
        [1, 1, 0, 1],
        [1, 0, 1, 1],
        [0, 1, 1, 1],
    ],
    bool,
)
# A scripted success happens at exactly the 3rd env step of a sub-task and would be gone at the
# 4th: only the evaluator's freezing of finished worlds keeps it.
SUCCESS_STEP = 3
TIME_LIMIT = 5  # env steps per sub-task before it is done as a failure


@flax.struct.dataclass
class Episode:
    instruction: jax.Array  # () int32


@flax.struct.dataclass
class State:
    world: jax.Array
    subtask: jax.Array
    steps: jax.Array
    done: jax.Array
    episode: Episode
    obs: dict
    info: dict


class ScriptedEnv:
    instructions = ("do a", "do b", "do c", "do d")

    def _state(self, world, subtask):
        return State(
            world=world,
            subtask=subtask,
            steps=jnp.int32(0),
            done=jnp.bool_(False),
            episode=Episode(instruction=subtask),
            obs={"proprio": jnp.zeros((2,), jnp.float32)},
            info={"success": jnp.bool_(False), "error": jnp.float32(0.0)},
        )

    def reset(self, key, task, variation, object_id):
        del key, object_id
        return self._state(variation, task)  # the world id rides in the variation

    def reset_chain(self, key, variation, object_id):
        del key, object_id
        return self._state(variation, jnp.int32(0))

    def step(self, s, action):
        steps = s.steps + 1
        # the actor's action carries its own call counter: it must restart at every sub-task
        # (a counter that kept running across sub-tasks would reach TIME_LIMIT and fail)
        fresh = action[0] < TIME_LIMIT
        can = jnp.asarray(SCRIPT)[s.world, jnp.minimum(s.subtask, SCRIPT.shape[1] - 1)]
        success = can & fresh & (steps == SUCCESS_STEP)
        return s.replace(
            steps=steps,
            done=success | (steps >= TIME_LIMIT),
            obs={"proprio": s.obs["proprio"] + action[:2]},
            info={"success": success, "error": jnp.float32(0.0)},
        )

    def next_subtask(self, s):
        nxt = self._state(s.world, s.subtask + 1)
        return nxt


class ScriptedActor:
    """Two env steps per call; action[0] = calls since init_state (the policy-reset probe)."""

    def init_state(self, batch):
        return jnp.zeros((batch,), jnp.int32)

    def step(self, params, state, obs, ids, mask, key):
        del params, obs, ids, mask, key
        a = jnp.stack([state.astype(jnp.float32), jnp.ones_like(state, jnp.float32)], -1)
        return state + 1, jnp.repeat(a[:, None], 2, axis=1)  # (B, 2, 2)


def _text_table():
    ids = jnp.arange(4 * 3, dtype=jnp.int32).reshape(4, 3)
    return ids, jnp.ones_like(ids, bool)


def test_episode_rollout_success_and_finished_worlds_stay_frozen():
    env, actor = ScriptedEnv(), ScriptedActor()
    rollout = jax.jit(make_episode_rollout(env, actor, _text_table(), num_calls=4, record=0))
    worlds = jnp.arange(4, dtype=jnp.int32)
    task = jnp.zeros((4,), jnp.int32)  # sub-task 0 of each world's script
    success, error, frames = rollout(None, jax.random.key(0, impl="rbg"), task, worlds)
    assert frames is None
    np.testing.assert_array_equal(np.asarray(success), SCRIPT[:, 0])
    np.testing.assert_array_equal(np.asarray(error), 0.0)
    # sub-task 2: world 1 cannot succeed there
    success, _, _ = rollout(None, jax.random.key(0, impl="rbg"), task + 2, worlds)
    np.testing.assert_array_equal(np.asarray(success), SCRIPT[:, 2])


def test_chain_rollout_counts_subtasks_done_in_a_row_and_resets_the_actor():
    env, actor = ScriptedEnv(), ScriptedActor()
    # 3 calls × 2 steps = 6 env steps per sub-task ≥ TIME_LIMIT: every sub-task ends
    rollout = jax.jit(
        make_chain_rollout(env, actor, _text_table(), calls_per_subtask=3, chain_len=4)
    )
    completed = rollout(None, jax.random.key(1, impl="rbg"), jnp.arange(4, dtype=jnp.int32))
    # leading successes of each row: 4, 2, 1, 0 (world 2's later successes do not count)
    np.testing.assert_array_equal(np.asarray(completed), [4, 2, 1, 0])
    # a chain of 2 stops counting at 2
    short = jax.jit(make_chain_rollout(env, actor, _text_table(), calls_per_subtask=3, chain_len=2))
    np.testing.assert_array_equal(
        np.asarray(short(None, jax.random.key(1, impl="rbg"), jnp.arange(4, dtype=jnp.int32))),
        [2, 2, 1, 0],
    )


def test_chain_rollout_without_the_actor_reset_would_fail():
    """The probe is live: an actor whose counter is not reset per sub-task fails the later ones."""

    class NoReset(ScriptedActor):
        count = jnp.full((4,), 100, jnp.int32)  # as if 100 calls had already been made

        def init_state(self, batch):
            return self.count[:batch]

    rollout = jax.jit(
        make_chain_rollout(
            ScriptedEnv(), NoReset(), _text_table(), calls_per_subtask=3, chain_len=4
        )
    )
    completed = rollout(None, jax.random.key(1, impl="rbg"), jnp.arange(4, dtype=jnp.int32))
    np.testing.assert_array_equal(np.asarray(completed), 0)


class GridEnv:
    """The names and error messages of an environment with the first two registered tasks."""

    task_names = [t.name for t in task_defs.TASKS[:2]]
    variation_names = ["default", "other"]

    def task_id(self, name):
        return self.task_names.index(name)

    def variation_id(self, name):
        return self.variation_names.index(name)

    def error_message(self, bits):
        return f"error bits {bits}"


def test_episode_grid_pads_the_last_batch_and_counts_only_the_real_episodes():
    env = GridEnv()
    a, b = env.task_names
    config = EvalConfig(tasks=(a, b), variations=("default", "other"), episodes=3, batch_size=5)
    grid = EpisodeGrid.build(env, config)
    # 2 tasks x 2 variations x 3 episodes = 12 in 3 batches of 5: 3 padding worlds repeat 0..2
    assert (grid.n, grid.n_batches, grid.batch(2)) == (12, 3, slice(10, 15))
    np.testing.assert_array_equal(grid.task_ids, [0] * 6 + [1] * 6 + [0] * 3)
    np.testing.assert_array_equal(grid.variation_ids, ([0] * 3 + [1] * 3) * 2 + [0] * 3)
    assert grid.task_ids.dtype == grid.variation_ids.dtype == np.int32
    # the padding worlds' outcomes (last 3) never count
    success = np.array([1, 1, 0, 0, 0, 0, 1, 1, 1, 0, 0, 1, 1, 1, 1], bool)
    summary = grid.summary(success, seconds=2.0)
    assert [(r["task"], r["variation"], r["success"], r["episodes"]) for r in summary["rows"]] == [
        (a, "default", 2 / 3, 3),
        (a, "other", 0.0, 3),
        (b, "default", 1.0, 3),
        (b, "other", 1 / 3, 3),
    ]
    assert (summary["success"], summary["episodes"], summary["seconds"]) == (0.5, 12, 2.0)
    limit = max(task_defs.TASKS[0].time_limit, task_defs.TASKS[1].time_limit)
    assert grid.max_limit == limit and summary["env_steps_per_s"] == 12 * limit / 2.0
    errors = np.zeros(15, np.int32)
    errors[12:] = 4  # a padding world's error is not an episode's
    grid.check_errors(errors, env, "falcon")
    errors[[3, 5]] = [1, 2]
    with pytest.raises(
        RuntimeError, match=r"^evaluation of falcon: simulation error in 2 episodes: error bits 3$"
    ):
        grid.check_errors(errors, env, "falcon")
    with pytest.raises(ValueError):
        EpisodeGrid.build(env, EvalConfig(tasks=("nope",)))
