"""The MJX closed-loop evaluation against a remote policy server (``eval.py --server ws://...``).

The in-process evaluator (:mod:`falcon_jax.policy.evaluate`) runs policy and simulator in one
jitted loop; here the simulator stays jitted (``vmap``-ed reset / step) and the policy is a
websocket round trip per control call, in a host-side loop over *the same episodes*: the same
(task × variation) grid, batches of ``batch_size`` worlds, initial states from
``PRNGKey(seed + batch)`` split exactly as the in-process evaluator splits it, frozen worlds once
done, CALVIN-style chains with the policy's memory cleared at every sub-task. One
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

from falcon_jax.serve.client import PolicyClient


def _freeze_done(done, old, new):
    """``old`` for worlds that were already done (B,), ``new`` for the rest — leaf by leaf."""

    def sel(o, n):
        return jnp.where(done.reshape(done.shape + (1,) * (n.ndim - 1)), o, n)

    return jax.tree.map(sel, old, new)


_PROGRAMS: dict = {}


def env_programs(env) -> dict:
    """The jitted vmapped simulator functions of ``env`` (compiled once per env object):
    ``reset(keys, task, variation, minus_one)``, ``reset_chain(keys, variation, minus_one)``,
    ``step(state, actions (B, 7))`` (finished worlds frozen), ``next_subtask(state)``."""
    key = id(env)
    if key not in _PROGRAMS or _PROGRAMS[key][0] is not env:
        programs = {
            "reset": jax.jit(jax.vmap(env.reset)),
            "reset_chain": jax.jit(jax.vmap(env.reset_chain)),
            "step": jax.jit(lambda es, a: _freeze_done(es.done, es, jax.vmap(env.step)(es, a))),
            "next_subtask": jax.jit(jax.vmap(env.next_subtask)),
        }
        _PROGRAMS[key] = (env, programs)
    return _PROGRAMS[key][1]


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
    from falcon_jax.envs import tasks as task_defs
    from falcon_jax.envs.env import EnvConfig, make_env
    from falcon_jax.policy.metrics import chain_metrics

    env = env or make_env(EnvConfig(resolution=config.resolution))
    tasks = list(config.tasks or env.task_names)
    for t in tasks:
        env.task_id(t)  # clear errors for unknown names
    for v in config.variations:
        env.variation_id(v)
    limits = {t.name: t.time_limit for t in task_defs.TASKS}
    max_limit = max(limits[t] for t in tasks)
    grid = [(t, v) for t in tasks for v in config.variations]
    flat_t = np.repeat([env.task_id(t) for t, _ in grid], config.episodes).astype(np.int32)
    flat_v = np.repeat([env.variation_id(v) for _, v in grid], config.episodes).astype(np.int32)
    n = flat_t.size
    bs = config.batch_size
    n_batches = int(math.ceil(n / bs))
    pad = n_batches * bs - n  # padding worlds repeat episodes, as in-process
    flat_t = np.concatenate([flat_t, flat_t[:pad]])
    flat_v = np.concatenate([flat_v, flat_v[:pad]])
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
    max_calls = int(math.ceil(max_limit / k))
    states = []
    t0 = time.time()
    try:
        for i in range(n_batches):
            sl = slice(i * bs, (i + 1) * bs)
            k_reset, _ = jax.random.split(jax.random.PRNGKey(config.seed + i))
            es = programs["reset"](
                jax.random.split(k_reset, bs),
                jnp.asarray(flat_t[sl]),
                jnp.asarray(flat_v[sl]),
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
        if errors[:n].any():
            bad = int(np.bitwise_or.reduce(errors[:n]))
            raise RuntimeError(
                f"evaluation of {name}: simulation error in {int((errors[:n] != 0).sum())} "
                f"episodes: {env.error_message(bad)}"
            )
        rows = []
        for j, (t, v) in enumerate(grid):
            s = success[j * config.episodes : (j + 1) * config.episodes]
            rows.append(dict(task=t, variation=v, success=float(s.mean()), episodes=int(s.size)))
        result: dict[str, Any] = {
            "name": name,
            "server": uri,
            "rows": rows,
            "success": float(success[:n].mean()),
            "episodes": n,
            "seconds": seconds,
            "env_steps_per_s": n * max_limit / max(seconds, 1e-9),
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
    from falcon_jax.envs import tasks as task_defs

    chain_limit = max(t.time_limit for t in task_defs.TASKS if t.chainable)
    calls = int(math.ceil(chain_limit / worlds.steps_per_call))
    var = jnp.full((bs,), env.variation_id(config.chain_variation), jnp.int32)
    minus_one = jnp.full((bs,), -1, jnp.int32)
    programs = env_programs(env)
    done = []
    for i in range(int(math.ceil(config.chains / bs))):
        k_reset, _ = jax.random.split(jax.random.PRNGKey(config.seed + 10_000 + i))
        es = programs["reset_chain"](jax.random.split(k_reset, bs), var, minus_one)
        completed = np.zeros(bs, np.int32)
        alive = np.ones(bs, bool)
        for _ in range(5):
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
    from falcon_jax.configs_lib import to_jsonable
    from falcon_jax.policy.evaluate import EvalConfig, report

    ec = EvalConfig.from_dict(to_jsonable(config.eval))
    result = evaluate_remote(server, ec, progress=True)
    text = report([result], out_dir)
    print(text)
    print(f"\nresults: {os.path.join(out_dir, 'results.md')}")
    return text
