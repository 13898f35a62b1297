"""Batched closed-loop evaluation: policy and simulator in one jitted ``lax.scan``.

For every (task, variation) of the grid, ``episodes`` episodes run in batches of ``batch_size``
worlds: each policy call yields ``k`` actions (``ExecutionConfig``) that the vmapped environment
executes; a finished world (success, time limit, error) is frozen, so late luck never counts.
CALVIN-style chains reset a chain scene, run 5 feasible sub-tasks in a row (the policy's memory
is cleared at every instruction change, as the official evaluator does) and stop a sequence at its
first failure. Baselines (no-op, uniform random) run through the same loop.

Results: ``<out>/results.json``, ``<out>/results.md``, ``<out>/success.png`` and a few rollout
videos ``<out>/videos/*.gif`` (side view | depth | wrist).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.policy.executor import ExecutionConfig
from falcon_jax.policy.metrics import (
    chain_metrics,
    chain_table,
    plot_success,
    success_table,
    write_json,
)

BASELINES = ("noop", "random")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What to evaluate.

    Attributes:
      tasks: task families (``env.task_names``; empty = all).
      variations: variation names (``env.variation_names``).
      episodes: episodes per (task, variation).
      batch_size: simulated worlds per jitted batch.
      chains: number of 5-instruction sequences (0 = no chain evaluation).
      chain_variation: variation of the chain scenes.
      resolution: rendered image size (the policy resizes to its own input size otherwise).
      execution: chunk execution mode of the policy.
      baselines: subset of ("noop", "random") evaluated on the same grid for comparison.
      videos: rollout videos to save (first worlds of the first batches).
      seed: base seed of the episode initial states.
    """

    tasks: tuple = ()
    variations: tuple = ("default",)
    episodes: int = 16
    batch_size: int = 16
    chains: int = 0
    chain_variation: str = "default"
    resolution: int = 224
    execution: ExecutionConfig = ExecutionConfig()
    baselines: tuple = ("noop",)
    videos: int = 2
    seed: int = 1234

    def __post_init__(self):
        if isinstance(self.execution, Mapping):
            object.__setattr__(self, "execution", ExecutionConfig(**dict(self.execution)))
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "variations", tuple(self.variations))
        object.__setattr__(self, "baselines", tuple(self.baselines))
        bad = [b for b in self.baselines if b not in BASELINES]
        if bad:
            raise ValueError(f"unknown baselines {bad}; expected a subset of {BASELINES}")
        if self.episodes < 1 or self.batch_size < 1:
            raise ValueError(
                f"episodes and batch_size must be >= 1, got {self.episodes}, {self.batch_size}"
            )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EvalConfig:
        d = dict(d)
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown eval config keys {unknown}")
        return cls(**d)


# ----------------------------------------------------------------------------- actors


def _where_done(done: jax.Array, old, new):
    """Keeps ``old`` for the worlds that were already done (B,) — leaf by leaf."""

    def sel(o, n):
        return jnp.where(done.reshape(done.shape + (1,) * (n.ndim - 1)), o, n)

    return jax.tree_util.tree_map(sel, old, new)


class BaselineActor:
    """No-op (zero motion, gripper open) or uniform random actions, one per environment step."""

    def __init__(self, kind: str):
        if kind not in BASELINES:
            raise ValueError(f"unknown baseline {kind!r}; expected one of {BASELINES}")
        self.kind = kind
        self.steps_per_call = 1

    def init_state(self, batch: int):
        return jnp.zeros((batch,), jnp.int32)

    def reset(self, state, done):
        return state

    def step(self, params, state, obs, text_ids, text_mask, rng):
        b = text_ids.shape[0]
        if self.kind == "noop":
            a = jnp.zeros((b, 1, 7), jnp.float32).at[..., 6].set(1.0)
        else:
            a = jax.random.uniform(rng, (b, 1, 7), minval=-1.0, maxval=1.0)
            a = a.at[..., 6].set(jnp.where(a[..., 6] > 0, 1.0, -1.0))
        return state + 1, a


class PolicyActor:
    """A :class:`FalconPolicy` behind the evaluator's actor interface."""

    def __init__(self, policy):
        self.policy = policy
        self.steps_per_call = policy.steps_per_call

    def init_state(self, batch: int):
        return self.policy.init_state(batch)

    def reset(self, state, done):
        return self.policy.reset(state, done)

    def step(self, params, state, obs, text_ids, text_mask, rng):
        del rng
        return self.policy.step(params, state, obs, text_ids, text_mask)


# ----------------------------------------------------------------------------- rollouts


def _num_calls(steps: int, k: int) -> int:
    return int(math.ceil(steps / k))


def make_episode_rollout(env, actor, text_table, *, num_calls: int, record: int):
    """A jittable ``(params, rng, task, variation) -> (success, error, frames)`` over a batch."""
    ids_table, mask_table = text_table

    def rollout(params, rng, task, variation):
        b = task.shape[0]
        k_reset, k_act = jax.random.split(rng)
        es = jax.vmap(env.reset)(
            jax.random.split(k_reset, b), task, variation, jnp.full((b,), -1, jnp.int32)
        )
        ps = actor.init_state(b)

        def call(carry, key):
            es, ps = carry
            ids = ids_table[es.episode.instruction]
            mask = mask_table[es.episode.instruction]
            ps, actions = actor.step(params, ps, es.obs, ids, mask, key)

            def env_step(es, a):
                nxt = jax.vmap(env.step)(es, a)
                nxt = _where_done(es.done, es, nxt)
                frame = _frame(nxt.obs, record)
                return nxt, frame

            es, frames = jax.lax.scan(env_step, es, jnp.swapaxes(actions, 0, 1))
            return (es, ps), frames

        (es, _), frames = jax.lax.scan(call, (es, ps), jax.random.split(k_act, num_calls))
        return es.info["success"], es.info["error"], frames

    return rollout


def make_chain_rollout(env, actor, text_table, *, calls_per_subtask: int, chain_len: int):
    """A jittable ``(params, rng, variation) -> completed (B,)`` CALVIN-style chain evaluation."""
    ids_table, mask_table = text_table

    def rollout(params, rng, variation):
        b = variation.shape[0]
        k_reset, k_act = jax.random.split(rng)
        es = jax.vmap(env.reset_chain)(
            jax.random.split(k_reset, b), variation, jnp.full((b,), -1, jnp.int32)
        )

        def subtask(carry, key):
            es, completed, alive = carry
            ps = actor.init_state(b)  # the official evaluator calls model.reset() per sub-task

            def call(carry, key):
                es, ps = carry
                ids = ids_table[es.episode.instruction]
                mask = mask_table[es.episode.instruction]
                ps, actions = actor.step(params, ps, es.obs, ids, mask, key)

                def env_step(es, a):
                    return _where_done(es.done, es, jax.vmap(env.step)(es, a)), None

                es, _ = jax.lax.scan(env_step, es, jnp.swapaxes(actions, 0, 1))
                return (es, ps), None

            (es, _), _ = jax.lax.scan(call, (es, ps), jax.random.split(key, calls_per_subtask))
            ok = es.info["success"] & alive
            completed = completed + ok.astype(jnp.int32)
            alive = ok
            es = jax.vmap(env.next_subtask)(es)
            return (es, completed, alive), None

        carry = (es, jnp.zeros((b,), jnp.int32), jnp.ones((b,), bool))
        (_, completed, _), _ = jax.lax.scan(subtask, carry, jax.random.split(k_act, chain_len))
        return completed

    return rollout


def _frame(obs, record: int):
    if not record or "image" not in obs:
        return None
    frame = {"image": obs["image"][:record]}
    for key in ("depth", "depth_mask", "wrist_image"):
        if key in obs:
            frame[key] = obs[key][:record]
    return frame


# ----------------------------------------------------------------------------- driver


def _text_table(env, tokenize: Callable[[Sequence[str]], tuple]):
    ids, mask = tokenize(list(env.instructions))
    return jnp.asarray(ids), jnp.asarray(mask)


def evaluate(
    actor,
    params,
    config: EvalConfig,
    out_dir: str | None,
    *,
    tokenize: Callable,
    progress: bool = True,
    name: str = "policy",
    env=None,
) -> dict:
    """Runs the (task × variation) grid (+ chains) for one actor; returns the result dict."""
    from falcon_jax.envs.env import EnvConfig, make_env

    env = env or make_env(EnvConfig(resolution=config.resolution))
    tasks = list(config.tasks or env.task_names)
    for t in tasks:
        env.task_id(t)  # clear errors for unknown names
    for v in config.variations:
        env.variation_id(v)
    from falcon_jax.envs import tasks as task_defs

    text = _text_table(env, tokenize)
    limits = {t.name: t.time_limit for t in task_defs.TASKS}
    max_limit = max(limits[t] for t in tasks)
    k = actor.steps_per_call
    record = config.videos if out_dir else 0
    rollout = jax.jit(
        make_episode_rollout(
            env,
            actor,
            text,
            num_calls=_num_calls(max_limit, k),
            record=min(record, config.batch_size),
        )
    )

    grid = [(t, v) for t in tasks for v in config.variations]
    flat_t = np.repeat([env.task_id(t) for t, _ in grid], config.episodes).astype(np.int32)
    flat_v = np.repeat([env.variation_id(v) for _, v in grid], config.episodes).astype(np.int32)
    n = flat_t.size
    bs = config.batch_size
    n_batches = int(math.ceil(n / bs))
    pad = n_batches * bs - n
    flat_t = np.concatenate([flat_t, flat_t[:pad]])
    flat_v = np.concatenate([flat_v, flat_v[:pad]])
    success = np.zeros(n_batches * bs, bool)
    errors = np.zeros(n_batches * bs, np.int32)
    videos = []
    it = range(n_batches)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"eval {name}", unit="batch", dynamic_ncols=True)
    t0 = time.time()
    for i in it:
        sl = slice(i * bs, (i + 1) * bs)
        rng = jax.random.PRNGKey(config.seed + i)  # identical initial states for every actor
        s, e, frames = rollout(params, rng, jnp.asarray(flat_t[sl]), jnp.asarray(flat_v[sl]))
        success[sl] = np.asarray(s)
        errors[sl] = np.asarray(e)
        if frames is not None and len(videos) < record:
            videos.append((i, jax.device_get(frames)))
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
    result = {
        "name": name,
        "rows": rows,
        "success": float(success[:n].mean()),
        "episodes": n,
        "seconds": seconds,
        "env_steps_per_s": n * max_limit / max(seconds, 1e-9),
    }
    if config.chains:
        chain_limit = max(t.time_limit for t in task_defs.TASKS if t.chainable)
        chain = jax.jit(
            make_chain_rollout(
                env, actor, text, calls_per_subtask=_num_calls(chain_limit, k), chain_len=5
            )
        )
        var = env.variation_id(config.chain_variation)
        done = []
        for i in range(int(math.ceil(config.chains / bs))):
            c = chain(
                params,
                jax.random.PRNGKey(config.seed + 10_000 + i),
                jnp.full((bs,), var, jnp.int32),
            )
            done.append(np.asarray(c))
        result["chains"] = chain_metrics(np.concatenate(done)[: config.chains])
    if out_dir and videos:
        result["videos"] = _save_videos(
            videos,
            flat_t,
            grid_names=env.task_names,
            out_dir=out_dir,
            name=name,
            batch_size=bs,
            limit=record,
        )
    return result


def _save_videos(videos, flat_t, *, grid_names, out_dir, name, batch_size, limit) -> list:
    from falcon_jax.envs.video import save_video, side_by_side

    paths = []
    os.makedirs(os.path.join(out_dir, "videos"), exist_ok=True)
    for i, frames in videos:
        # frames: leaves (calls, k, record, ...) → per world a (T, ...) sequence
        flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), frames)
        n_rec = flat["image"].shape[1]
        for w in range(n_rec):
            if len(paths) >= limit:
                return paths
            obs = {k: v[:, w] for k, v in flat.items()}
            rgb = side_by_side(obs, upscale=2)
            task = grid_names[int(flat_t[i * batch_size + w])]
            paths.append(
                save_video(rgb, os.path.join(out_dir, "videos", f"{name}_{task}_{i}_{w}.gif"))
            )
    return paths


def report(results: Sequence[dict], out_dir: str) -> str:
    """Writes results.json / results.md / success.png for a policy and its baselines; returns the
    Markdown text (also printed by eval.py)."""
    main = results[0]
    rows = []
    for r in main["rows"]:
        row = dict(r)
        for base in results[1:]:
            match = next(
                x
                for x in base["rows"]
                if x["task"] == r["task"] and x["variation"] == r["variation"]
            )
            row[f"baseline_{base['name']}"] = match["success"]
        rows.append(row)
    md = [
        f"## Closed-loop evaluation: {main['name']}",
        "",
        success_table(
            rows,
            f"success per task and variation ({main['episodes']} episodes, "
            f"{main['seconds']:.0f} s)",
        ),
        "",
    ]
    md.append(
        f"Overall success: **{100 * main['success']:.1f} %**"
        + "".join(f", {b['name']}: {100 * b['success']:.1f} %" for b in results[1:])
    )
    if "chains" in main:
        md += ["", chain_table(main["chains"])]
    os.makedirs(out_dir, exist_ok=True)
    plot_rows = [dict(r, variation=r["variation"]) for r in main["rows"]]
    for b in results[1:]:
        plot_rows += [dict(r, variation=f"{r['variation']} ({b['name']})") for r in b["rows"]]
    png = plot_success(
        plot_rows, os.path.join(out_dir, "success.png"), title=f"{main['name']} vs baselines"
    )
    md += ["", f"Plot: {png}"]
    if main.get("videos"):
        md += ["Videos: " + ", ".join(main["videos"])]
    text = "\n".join(md)
    with open(os.path.join(out_dir, "results.md"), "w") as f:
        f.write(text + "\n")
    write_json({"results": list(results)}, os.path.join(out_dir, "results.json"))
    return text


def evaluate_checkpoint(
    checkpoint: str,
    config: EvalConfig,
    out_dir: str,
    *,
    dataset: str | None = None,
    progress: bool = True,
) -> str:
    """Evaluates a trained (or converted) checkpoint and its baselines; writes and returns the report."""
    from falcon_jax.policy.policy import FalconPolicy

    policy = FalconPolicy.from_checkpoint(checkpoint, dataset=dataset, execution=config.execution)
    results = [
        evaluate(
            PolicyActor(policy),
            policy.params,
            config,
            out_dir,
            tokenize=policy.tokenize,
            progress=progress,
            name="falcon",
        )
    ]
    for b in config.baselines:
        results.append(
            evaluate(
                BaselineActor(b),
                None,
                dataclasses.replace(config, chains=config.chains),
                None,
                tokenize=policy.tokenize,
                progress=progress,
                name=b,
            )
        )
    return report(results, out_dir)


def evaluate_from_config(config: Any, checkpoint: str, out_dir: str) -> str:
    """``config.eval`` of an ml_collections config → :func:`evaluate_checkpoint`; prints the table."""
    from falcon_jax.configs_lib import to_jsonable

    ec = EvalConfig.from_dict(to_jsonable(config.eval))
    text = evaluate_checkpoint(checkpoint, ec, out_dir)
    print(text)
    print(
        f"\nresults: {os.path.join(out_dir, 'results.md')} (json: results.json, plot: success.png, videos: videos/)"
    )
    return text
