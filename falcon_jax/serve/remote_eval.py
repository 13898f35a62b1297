"""The MJX closed-loop evaluation against a remote policy server (``eval.py --server ws://...``).

The in-process evaluator (:mod:`falcon_jax.policy.evaluate`) runs policy and simulator in one
jitted loop; here the simulator stays jitted (``vmap``-ed reset / step) and the policy is a
websocket round trip per control call, in a host-side loop over *the same episodes*
(:class:`~falcon_jax.policy.evaluate.EpisodeGrid`, which also counts the results for both): the
same (task × variation) grid, batches of ``batch_size`` worlds, initial states from
``episode_batch_rng(seed, batch)`` split exactly as the in-process evaluator splits it, frozen
worlds once done, CALVIN-style chains with the policy's memory cleared at every sub-task. One
:class:`~falcon_jax.serve.client.PolicyClient` per world (the server keeps one state per
connection); every call sends all live worlds' observations before reading any answer, so the
server batches them. Given the same checkpoint the episodes end as in-process
(tests/test_serve.py). Baselines and videos are in-process only; ``worlds=`` takes another policy
side with :class:`RemoteWorlds`' interface (the tests pass the in-process policy).
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.policy.evaluate import (
    CHAIN_LENGTH,
    EpisodeGrid,
    chain_batch_rng,
    chain_reset,
    chain_time_limit,
    check_chains_feasible,
    episode_batch_rng,
    where_done,
)
from falcon_jax.serve.client import PolicyClient

_PROGRAMS: dict = {}


def env_programs(env, chain_tasks: tuple = ()) -> dict:
    """The jitted vmapped simulator functions of ``env`` (compiled once per env object):
    ``reset(keys, task, variation, minus_one)``, ``step(state, actions (B, 7))`` (finished worlds
    frozen), ``next_subtask(state)``, and ``reset_chain(keys, variation, minus_one)`` drawing
    sub-tasks from ``chain_tasks`` (evaluate.chain_reset; one program per family set)."""
    key = id(env)
    if key not in _PROGRAMS or _PROGRAMS[key][0] is not env:
        programs = {
            "reset": jax.jit(jax.vmap(env.reset)),
            "step": jax.jit(lambda es, a: where_done(es.done, es, jax.vmap(env.step)(es, a))),
            "next_subtask": jax.jit(jax.vmap(env.next_subtask)),
        }
        _PROGRAMS[key] = (env, programs, {})
    _, programs, chain_resets = _PROGRAMS[key]
    families = tuple(chain_tasks)
    if families not in chain_resets:
        chain_resets[families] = jax.jit(jax.vmap(chain_reset(env, families)))
    return {**programs, "reset_chain": chain_resets[families]}


class RemoteWorlds:
    """B worlds, each driven by its own server connection: the policy side of
    :func:`evaluate_remote` (``steps_per_call``, ``execution_mode``, ``act``, ``close``)."""

    def __init__(self, uri: str, batch: int, env, timeout_s: float = 600.0):
        self.clients = [PolicyClient(uri, timeout_s=timeout_s) for _ in range(batch)]
        meta = self.clients[0].metadata
        self.steps_per_call = int(meta["actions_per_call"])
        self.execution_mode = meta["execution_mode"]
        self.keys = list(meta["required_keys"])
        self.env = env
        self.uri = uri
        self.calls = 0

    def act(self, es, live: np.ndarray, new_episode: bool) -> np.ndarray:
        """One policy call of every live world → actions (B, k, 7) (zeros for the others)."""
        obs = jax.device_get({k: es.obs[k] for k in self.keys})
        instr = np.asarray(es.episode.instruction)
        b = live.shape[0]
        actions = np.zeros((b, self.steps_per_call, 7), np.float32)
        worlds = np.flatnonzero(live)
        for w in worlds:  # all sends first: the server batches the worlds of this call
            message = {k: np.asarray(obs[k][w]) for k in self.keys}
            if "depth_mask" in message:
                message["depth_mask"] = message["depth_mask"].astype(bool)
            message["instruction"] = self.env.instructions[int(instr[w])]
            message["reset"] = bool(new_episode)
            self.clients[w].send(message)
        for w in worlds:
            actions[w] = self.clients[w].receive()["actions"]
        self.calls += len(worlds)
        return actions

    def close(self):
        for c in self.clients:
            c.close()


def evaluate_remote(
    uri: str,
    config,
    *,
    env=None,
    name: str = "falcon (remote)",
    timeout_s: float = 600.0,
    progress: bool = False,
    keep_states: bool = False,
    worlds=None,
) -> dict:
    """Runs ``config`` (an :class:`~falcon_jax.policy.evaluate.EvalConfig`) against the server at
    ``uri``; returns the in-process evaluator's result dict (``rows``, ``success``, ``episodes``,
    ``seconds``, ``env_steps_per_s``, ``chains``) plus ``policy_calls``, and with
    ``keep_states`` the simulator state of every episode batch at its start and end
    (``states``: [(initial, final)], host arrays; not JSON). ``worlds``: another policy side with
    :class:`RemoteWorlds`' interface (default: ``RemoteWorlds(uri, batch_size, env)``)."""
    from falcon_jax.envs.env import EnvConfig, make_env
    from falcon_jax.policy.metrics import chain_metrics

    env = env or make_env(EnvConfig(resolution=config.resolution))
    episodes = EpisodeGrid.build(env, config)  # the in-process evaluator's episodes
    bs, n_batches = episodes.batch_size, episodes.n_batches
    success = np.zeros(n_batches * bs, bool)
    errors = np.zeros(n_batches * bs, np.int32)
    minus_one = jnp.full((bs,), -1, jnp.int32)
    programs = env_programs(env)

    worlds = worlds or RemoteWorlds(uri, bs, env, timeout_s)
    served = worlds.execution_mode
    if served != config.execution.mode:
        worlds.close()
        raise ValueError(
            f"the server at {uri} executes chunks in mode {served!r}, the evaluation config asks "
            f"for {config.execution.mode!r}: restart it with --execution {config.execution.mode}"
        )
    k = worlds.steps_per_call
    max_calls = int(math.ceil(episodes.max_limit / k))
    states = []
    t0 = time.time()
    try:
        for i in range(n_batches):
            sl = episodes.batch(i)
            k_reset, _ = jax.random.split(episode_batch_rng(config.seed, i))
            es = programs["reset"](
                jax.random.split(k_reset, bs),
                jnp.asarray(episodes.task_ids[sl]),
                jnp.asarray(episodes.variation_ids[sl]),
                minus_one,
            )
            initial = jax.device_get(es) if keep_states else None
            for call in range(max_calls):
                live = ~np.asarray(es.done)
                if not live.any():
                    break
                es = _run_call(programs, worlds, es, live, new_episode=call == 0)
            if keep_states:
                states.append((initial, jax.device_get(es)))
            success[sl] = np.asarray(es.info["success"])
            errors[sl] = np.asarray(es.info["error"])
            if progress:
                print(f"[{name}] batch {i + 1}/{n_batches}: {success[: sl.stop].mean():.1%}")
        seconds = time.time() - t0
        episodes.check_errors(errors, env, name)
        result: dict[str, Any] = {
            "name": name,
            "server": uri,
            **episodes.summary(success, seconds),
        }
        if config.chains:
            result["chains"] = chain_metrics(_chains(env, worlds, config, bs)[: config.chains])
        result["policy_calls"] = worlds.calls
        if keep_states:
            result["states"] = states
        return result
    finally:
        worlds.close()


def _run_call(programs, worlds, es, live: np.ndarray, new_episode: bool):
    """One policy call of the live worlds, then its k actions through the simulator."""
    actions = jnp.asarray(worlds.act(es, live, new_episode))
    for j in range(worlds.steps_per_call):
        es = programs["step"](es, actions[:, j])
    return es


def _chains(env, worlds, config, bs: int) -> np.ndarray:
    """Completed sub-tasks (N,) of CALVIN-style 5-instruction chains, as in-process."""
    calls = int(math.ceil(chain_time_limit() / worlds.steps_per_call))
    var = jnp.full((bs,), env.variation_id(config.chain_variation), jnp.int32)
    minus_one = jnp.full((bs,), -1, jnp.int32)
    programs = env_programs(env, config.chain_tasks)
    done = []
    for i in range(int(math.ceil(config.chains / bs))):
        k_reset, _ = jax.random.split(chain_batch_rng(config.seed, i))
        es = programs["reset_chain"](jax.random.split(k_reset, bs), var, minus_one)
        check_chains_feasible(es.info["chain"], config.chain_tasks)
        completed = np.zeros(bs, np.int32)
        alive = np.ones(bs, bool)
        for _ in range(CHAIN_LENGTH):
            for call in range(calls):  # a new sub-task clears the policy's memory
                live = alive & ~np.asarray(es.done)
                if not live.any():
                    break
                es = _run_call(programs, worlds, es, live, new_episode=call == 0)
            ok = np.asarray(es.info["success"]) & alive
            completed += ok
            alive = ok
            es = programs["next_subtask"](es)
        done.append(completed)
    return np.concatenate(done)


def evaluate_remote_from_config(config: Any, server: str, out_dir: str) -> str:
    """``config.eval`` against the server at ``server``; writes results.json / results.md /
    success.png under ``out_dir`` and returns (and prints) the Markdown report."""
    from falcon_jax.policy.evaluate import EvalConfig, report
    from falcon_jax.recipe.configs_lib import to_jsonable

    ec = EvalConfig.from_dict(to_jsonable(config.eval))
    result = evaluate_remote(server, ec, progress=True)
    text = report([result], out_dir)
    print(text)
    print(f"\nresults: {os.path.join(out_dir, 'results.md')}")
    return text
