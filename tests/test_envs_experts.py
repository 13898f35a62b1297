"""Every task's scripted expert succeeds in ≥ 90 % of 20 seeded episodes (default variation).

One vmapped batch per task through a single compiled rollout: a vmapped while loop runs until its
slowest world is done, so batching a task's episodes together (instead of all tasks in one batch,
every world then paying for the longest task) keeps the test at ~1.5 min on a 2-core CPU.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax.envs import collect as C
from falcon_jax.envs import env as E
from falcon_jax.envs import tasks as T

N_EPISODES = 20


@pytest.mark.slow
def test_experts_succeed():
    env = E.make_env(E.EnvConfig(resolution=56, render=False))
    rollout = C.make_batch_rollout(env, T.MAX_TIME_LIMIT)
    report = {}
    for task, name in enumerate(T.TASK_NAMES):
        seeds = 1000 + N_EPISODES * task + np.arange(N_EPISODES)
        out = jax.device_get(
            rollout(
                jnp.asarray(seeds, jnp.int32),
                jnp.full(N_EPISODES, task, jnp.int32),
                jnp.zeros(N_EPISODES, jnp.int32),
            )
        )
        assert not np.any(out["error"]), (name, out["error"])
        report[name] = float(np.mean(out["final_success"]))
    assert all(r >= 0.9 for r in report.values()), report
