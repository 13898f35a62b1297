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
import functools
import logging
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
    policy_label,
    success_table,
    wilson_interval,
    write_json,
)

log = logging.getLogger("falcon_jax.eval")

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
      chain_tasks: the task families chains draw their sub-tasks from (empty = every chainable
        family); an evaluation of a policy trained on some families should name them, as CALVIN
        draws its sequences from the tasks it trains on.
      resolution: rendered image size (the policy resizes to its own input size otherwise).
      execution: chunk execution mode of the policy.
      baselines: subset of ("noop", "random") evaluated on the same grid for comparison.
      videos: captioned rollout videos to save per task and outcome (a success and a failure of
        every task, where the evaluation has one; 0 = none).
      seed: base seed of the episode initial states.
      compare_stages: stages of the same run (siblings of the evaluated checkpoint's stage
        directory, ``<workdir>/<stage>/checkpoints``) evaluated beside it on the same episodes,
        e.g. ``("vla_2d",)``: the Kosmos-VLA-2D baseline the FALCON stages start from.
      force: evaluate even if ``<out>/results.json`` holds a finished evaluation of the same
        checkpoint and settings (otherwise that one is reused).
    """

    tasks: tuple = ()
    variations: tuple = ("default",)
    episodes: int = 16
    batch_size: int = 16
    chains: int = 0
    chain_variation: str = "default"
    chain_tasks: tuple = ()
    resolution: int = 224
    execution: ExecutionConfig = ExecutionConfig()
    baselines: tuple = ("noop",)
    videos: int = 1
    seed: int = 1234
    compare_stages: tuple = ()
    force: bool = False

    def __post_init__(self):
        if isinstance(self.execution, Mapping):
            object.__setattr__(self, "execution", ExecutionConfig(**dict(self.execution)))
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "variations", tuple(self.variations))
        object.__setattr__(self, "baselines", tuple(self.baselines))
        object.__setattr__(self, "compare_stages", tuple(self.compare_stages))
        object.__setattr__(self, "chain_tasks", tuple(self.chain_tasks))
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


def where_done(done: jax.Array, old, new):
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


def _policy_call(actor, params, policy_state, es, text_table, key):
    """One policy call of every world on its observation and its episode's instruction tokens
    (``text_table``: (ids, mask) per instruction) → (policy state, actions (B, k, 7))."""
    ids_table, mask_table = text_table
    instruction = es.episode.instruction
    return actor.step(
        params, policy_state, es.obs, ids_table[instruction], mask_table[instruction], key
    )


def make_episode_segments(env, actor, text_table, *, record: bool):
    """An episode batch as ``start`` + repeated ``advance`` calls (both jittable), so the host can
    report progress and stop once every world is done.

    ``start(params, rng, task, variation) -> (carry, act_key)`` resets ``B`` worlds;
    ``advance(params, carry, keys, record_idx) -> (carry, frames, (success, error, done))`` runs
    one policy call per key in ``keys`` (n,) and returns, with ``record``, the frames of the
    worlds ``record_idx`` (R,) int32: leaves (n, k, R, ...), with ``success`` / ``done`` (n, k, R)
    per control step; ``None`` without ``record``.
    """

    def start(params, rng, task, variation):
        del params
        b = task.shape[0]
        k_reset, k_act = jax.random.split(rng)
        es = jax.vmap(env.reset)(
            jax.random.split(k_reset, b), task, variation, jnp.full((b,), -1, jnp.int32)
        )
        ps = actor.init_state(b)
        return (es, ps), k_act

    def advance(params, carry, keys, record_idx):
        def call(carry, key):
            es, ps = carry
            ps, actions = _policy_call(actor, params, ps, es, text_table, key)

            def env_step(es, a):
                nxt = jax.vmap(env.step)(es, a)
                nxt = where_done(es.done, es, nxt)
                frame = _frame(nxt, record_idx) if record else None
                return nxt, frame

            es, frames = jax.lax.scan(env_step, es, jnp.swapaxes(actions, 0, 1))
            return (es, ps), frames

        carry, frames = jax.lax.scan(call, carry, keys)
        es = carry[0]
        return carry, frames, (es.info["success"], es.info["error"], es.done)

    return start, advance


def make_episode_rollout(env, actor, text_table, *, num_calls: int, record: int):
    """A jittable ``(params, rng, task, variation) -> (success, error, frames)`` over a batch: the
    whole episode in one call (``make_episode_segments`` run end to end); ``frames`` are those of
    the first ``record`` worlds (``None`` for 0)."""
    start, advance = make_episode_segments(env, actor, text_table, record=bool(record))

    def rollout(params, rng, task, variation):
        carry, k_act = start(params, rng, task, variation)
        idx = jnp.arange(min(record, task.shape[0]), dtype=jnp.int32)
        keys = jax.random.split(k_act, num_calls)
        _, frames, (success, error, _) = advance(params, carry, keys, idx)
        return success, error, frames

    return rollout


def chain_reset(env, families: Sequence[str] = ()):
    """``env.reset_chain`` drawing sub-tasks from ``families`` (empty: every chainable family)."""
    if not families:
        return env.reset_chain
    env.registry.chain_family_mask(families)  # a bad name fails here, naming it
    return functools.partial(env.reset_chain, families=tuple(families))


def check_chains_feasible(chains: np.ndarray, families: Sequence[str] = ()) -> None:
    """Refuses chain scenes (``info["chain"]``, (B, CHAIN_LEN, 4)) in which some step found no
    feasible sub-task among ``families`` (``chains.NO_FEASIBLE_ROW``).

    Raises:
      ValueError: naming the families, how many chains failed and at which step first.
    """
    bad = np.asarray(chains)[..., 0] < 0
    if bad.any():
        step = int(np.argmax(bad.any(0)))
        raise ValueError(
            f"eval.chain_tasks {list(families) or 'every chainable family'}: {int(bad.any(1).sum())}"
            f" of {bad.shape[0]} chains found no feasible sub-task (first at step {step + 1} of "
            f"{bad.shape[1]}); add families that are always feasible in turn, e.g. both light_on and "
            "light_off, or both open_drawer and close_drawer"
        )


def make_chain_segments(
    env, actor, text_table, *, calls_per_subtask: int, chain_len: int, families=()
):
    """CALVIN-style chains as ``start`` + one ``subtask`` call per instruction (both jittable), so
    the host can report progress per sub-task.

    ``start(params, rng, variation) -> (carry, keys)`` resets ``B`` chain scenes (``keys``:
    (chain_len,) one per sub-task) drawing sub-tasks from ``families`` (:func:`chain_reset`);
    ``subtask(params, carry, key) -> carry`` runs one sub-task; ``completed(carry)`` (B,) counts
    the sub-tasks done in a row.
    """
    reset_chain = chain_reset(env, families)

    def start(params, rng, variation):
        del params
        b = variation.shape[0]
        k_reset, k_act = jax.random.split(rng)
        es = jax.vmap(reset_chain)(
            jax.random.split(k_reset, b), variation, jnp.full((b,), -1, jnp.int32)
        )
        carry = (es, jnp.zeros((b,), jnp.int32), jnp.ones((b,), bool))
        return carry, jax.random.split(k_act, chain_len)

    def subtask(params, carry, key):
        es, completed, alive = carry
        ps = actor.init_state(completed.shape[0])  # the official evaluator resets per sub-task

        def call(carry, key):
            es, ps = carry
            ps, actions = _policy_call(actor, params, ps, es, text_table, key)

            def env_step(es, a):
                return where_done(es.done, es, jax.vmap(env.step)(es, a)), None

            es, _ = jax.lax.scan(env_step, es, jnp.swapaxes(actions, 0, 1))
            return (es, ps), None

        (es, _), _ = jax.lax.scan(call, (es, ps), jax.random.split(key, calls_per_subtask))
        ok = es.info["success"] & alive
        completed = completed + ok.astype(jnp.int32)
        alive = ok
        es = jax.vmap(env.next_subtask)(es)
        return es, completed, alive

    def completed(carry):
        return carry[1]

    return start, subtask, completed


def make_chain_rollout(env, actor, text_table, *, calls_per_subtask: int, chain_len: int):
    """A jittable ``(params, rng, variation) -> completed (B,)`` CALVIN-style chain evaluation
    (``make_chain_segments`` run end to end)."""
    start, subtask, completed = make_chain_segments(
        env, actor, text_table, calls_per_subtask=calls_per_subtask, chain_len=chain_len
    )

    def rollout(params, rng, variation):
        carry, keys = start(params, rng, variation)
        carry, _ = jax.lax.scan(lambda c, k: (subtask(params, c, k), None), carry, keys)
        return completed(carry)

    return rollout


def _frame(state, record_idx):
    """The recorded worlds' views after a control step (+ their success / done flags)."""
    obs = state.obs
    if "image" not in obs:
        return None
    frame = {
        k: obs[k][record_idx] for k in ("image", "depth", "depth_mask", "wrist_image") if k in obs
    }
    frame["success"] = state.info["success"][record_idx]
    frame["done"] = state.done[record_idx]
    return frame


# ----------------------------------------------------------------------------- driver


def _text_table(env, tokenize: Callable[[Sequence[str]], tuple]):
    ids, mask = tokenize(list(env.instructions))
    return jnp.asarray(ids), jnp.asarray(mask)


# Worlds of a batch whose frames are brought back for videos (gathered on the device, so the
# transfer stays small at 1024 worlds): enough to find a success and a failure of every task
# in the batch.
MAX_RECORDED_WORLDS = 16
# Policy calls per jitted segment of an episode batch: the progress bar ticks (and a finished
# batch stops) at this granularity, about 8 control steps.
CONTROL_STEPS_PER_SEGMENT = 8


def _compile(fn, *args, what: str):
    """``jax.jit(fn)`` compiled ahead of time for ``args``, saying so (XLA takes minutes on a CPU)."""
    log.info("compiling %s (first call) ...", what)
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    log.info("compiled %s in %.1f s", what, time.perf_counter() - t0)
    return compiled


def video_targets(tasks: Sequence[str], per_outcome: int) -> dict:
    """``{(task, "success" | "failure"): per_outcome}``: how many videos each task and outcome
    still needs."""
    return {(t, o): per_outcome for t in tasks for o in ("success", "failure")}


def pick_recorded_worlds(batch_tasks: Sequence[str], needed: Mapping, limit: int) -> list[int]:
    """Worlds of a batch to record: round-robin over the tasks that still need a success or a
    failure video, at most ``limit`` worlds (the outcome is known only at the end, so every task
    that needs either gets worlds).

    Args:
      batch_tasks: (B,) task name of every world of the batch.
      needed: from :func:`video_targets`, decremented as videos are kept.
    """
    by_task: dict[str, list[int]] = {}
    for w, t in enumerate(batch_tasks):
        if needed.get((t, "success"), 0) > 0 or needed.get((t, "failure"), 0) > 0:
            by_task.setdefault(t, []).append(w)
    picked: list[int] = []
    queues = list(by_task.values())
    while queues and len(picked) < limit:
        for q in list(queues):
            if len(picked) >= limit:
                break
            picked.append(q.pop(0))
            if not q:
                queues.remove(q)
    return sorted(picked)


def keep_videos(recorded: Sequence[Mapping], needed: dict) -> list[dict]:
    """The recorded episodes (``{"task", "success", ...}``) that fill a still-needed
    (task, outcome) slot, in order; decrements ``needed``."""
    kept = []
    for ep in recorded:
        slot = (ep["task"], "success" if ep["success"] else "failure")
        if needed.get(slot, 0) > 0:
            needed[slot] -= 1
            kept.append(ep)
    return kept


def _episode_views(frames: Mapping[str, np.ndarray], world: int) -> tuple[dict, int, int | None]:
    """One recorded world's trajectory: views (T, ...) up to its end, its length and the control
    step (1-based) of its success (``None`` for a failure). ``frames``: leaves (T_all, R, ...)."""
    done = np.asarray(frames["done"][:, world])
    success = np.asarray(frames["success"][:, world])
    length = int(np.argmax(done)) + 1 if done.any() else done.shape[0]
    success_step = int(np.argmax(success)) + 1 if success.any() else None
    views = {
        k: np.asarray(v[:length, world])
        for k, v in frames.items()
        if k in ("image", "depth", "depth_mask", "wrist_image")
    }
    return views, length, success_step


CHAIN_LENGTH = 5  # sub-tasks per CALVIN-style chain
CHAIN_SEED_OFFSET = 10_000  # chain batches' seeds, apart from the episode batches'


def episode_batch_rng(seed: int, batch: int) -> jax.Array:
    """The key of episode batch ``batch``'s initial states and actions: the same episodes for
    every actor and for the remote evaluator."""
    return jax.random.PRNGKey(seed + batch)


def chain_batch_rng(seed: int, batch: int) -> jax.Array:
    """The key of chain batch ``batch``'s scenes and actions (as :func:`episode_batch_rng`)."""
    return jax.random.PRNGKey(seed + CHAIN_SEED_OFFSET + batch)


def chain_time_limit() -> int:
    """Control steps each sub-task of a chain may take: the longest limit of the chainable tasks."""
    from falcon_jax.envs import tasks as task_defs

    return max(t.time_limit for t in task_defs.TASKS if t.chainable)


@dataclasses.dataclass(frozen=True)
class EpisodeGrid:
    """The episodes of an evaluation and their bookkeeping, shared by the in-process and the
    remote evaluator: ``episodes`` per (task, variation) of ``grid``, run in batches of
    ``batch_size`` worlds whose initial states come from :func:`episode_batch_rng`; the last batch
    is padded with repeats of the first episodes (run, never counted).

    ``task_ids`` / ``variation_ids``: (n_batches · batch_size,) int32 env ids of every world;
    ``time_limits``: control steps per task; ``max_limit``: the longest of the grid's tasks.
    """

    tasks: tuple
    grid: tuple
    episodes: int
    batch_size: int
    task_ids: np.ndarray
    variation_ids: np.ndarray
    time_limits: Mapping[str, int]

    @classmethod
    def build(cls, env, config: EvalConfig) -> EpisodeGrid:
        """The grid of ``config`` on ``env`` (clear errors for unknown task / variation names)."""
        from falcon_jax.envs import tasks as task_defs

        tasks = tuple(config.tasks or env.task_names)
        for t in tasks:
            env.task_id(t)
        for v in config.variations:
            env.variation_id(v)
        grid = tuple((t, v) for t in tasks for v in config.variations)
        task_ids = np.repeat([env.task_id(t) for t, _ in grid], config.episodes).astype(np.int32)
        variation_ids = np.repeat([env.variation_id(v) for _, v in grid], config.episodes)
        pad = -task_ids.size % config.batch_size
        return cls(
            tasks=tasks,
            grid=grid,
            episodes=config.episodes,
            batch_size=config.batch_size,
            task_ids=np.concatenate([task_ids, task_ids[:pad]]),
            variation_ids=np.concatenate([variation_ids, variation_ids[:pad]]).astype(np.int32),
            time_limits={t.name: t.time_limit for t in task_defs.TASKS},
        )

    @property
    def n(self) -> int:
        """Episodes counted (padding excluded)."""
        return len(self.grid) * self.episodes

    @property
    def n_batches(self) -> int:
        return self.task_ids.size // self.batch_size

    @property
    def max_limit(self) -> int:
        return max(self.time_limits[t] for t in self.tasks)

    def batch(self, i: int) -> slice:
        """The worlds of batch ``i`` in ``task_ids`` / ``variation_ids`` / per-world results."""
        return slice(i * self.batch_size, (i + 1) * self.batch_size)

    def check_errors(self, errors: np.ndarray, env, name: str) -> None:
        """RuntimeError naming the simulation errors of any counted episode (``errors``: the
        env's error bits per world)."""
        counted = errors[: self.n]
        if counted.any():
            raise RuntimeError(
                f"evaluation of {name}: simulation error in {int((counted != 0).sum())} "
                f"episodes: {env.error_message(int(np.bitwise_or.reduce(counted)))}"
            )

    def summary(self, success: np.ndarray, seconds: float) -> dict:
        """The result keys of the episodes: ``rows`` (success per task and variation),
        ``success``, ``episodes``, ``seconds``, ``env_steps_per_s`` (``success``: per world)."""
        rows = []
        for j, (t, v) in enumerate(self.grid):
            s = success[j * self.episodes : (j + 1) * self.episodes]
            rows.append(dict(task=t, variation=v, success=float(s.mean()), episodes=int(s.size)))
        return {
            "rows": rows,
            "success": float(success[: self.n].mean()),
            "episodes": self.n,
            "seconds": seconds,
            "env_steps_per_s": self.n * self.max_limit / max(seconds, 1e-9),
        }


def _progress_bar(progress: bool, total: int, desc: str, unit: str):
    """A tqdm bar (None without ``progress``)."""
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True)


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
    """Runs the (task × variation) grid (+ chains) for one actor; returns the result dict.

    With ``out_dir`` and ``config.videos`` it also writes up to ``config.videos`` captioned videos
    per task and outcome (success / failure, where the evaluation has one).
    """
    from falcon_jax.envs.env import EnvConfig, make_env

    env = env or make_env(EnvConfig(resolution=config.resolution))
    grid = EpisodeGrid.build(env, config)
    tasks, limits = grid.tasks, grid.time_limits
    flat_t, flat_v, n = grid.task_ids, grid.variation_ids, grid.n
    bs, n_batches = grid.batch_size, grid.n_batches
    text = _text_table(env, tokenize)
    k = actor.steps_per_call
    record = bool(out_dir and config.videos)
    start, advance = make_episode_segments(env, actor, text, record=record)
    success = np.zeros(n_batches * bs, bool)
    errors = np.zeros(n_batches * bs, np.int32)

    calls_per_segment = max(1, CONTROL_STEPS_PER_SEGMENT // k)
    n_segments = int(math.ceil(_num_calls(grid.max_limit, k) / calls_per_segment))
    steps_per_batch = n_segments * calls_per_segment * k
    n_record = min(MAX_RECORDED_WORLDS, bs)
    needed = video_targets(tasks, config.videos) if record else {}
    videos: list[dict] = []

    task0, var0 = jnp.asarray(flat_t[:bs]), jnp.asarray(flat_v[:bs])
    rng0 = episode_batch_rng(config.seed, 0)
    start_c = _compile(start, params, rng0, task0, var0, what=f"evaluation reset of {name}")
    carry0, k0 = jax.eval_shape(start, params, rng0, task0, var0)
    seg_keys = jax.ShapeDtypeStruct((calls_per_segment,) + k0.shape, k0.dtype)
    idx0 = jax.ShapeDtypeStruct((n_record,), jnp.int32)
    advance_c = _compile(
        advance, params, carry0, seg_keys, idx0, what=f"evaluation rollout of {name}"
    )

    pbar = _progress_bar(progress, n_batches * steps_per_batch, f"eval {name}", "step")
    t0 = time.time()
    finished = 0
    for i in range(n_batches):
        sl = grid.batch(i)
        rng = episode_batch_rng(config.seed, i)  # identical initial states for every actor
        carry, k_act = start_c(params, rng, jnp.asarray(flat_t[sl]), jnp.asarray(flat_v[sl]))
        keys = jax.random.split(k_act, n_segments * calls_per_segment).reshape(
            (n_segments, calls_per_segment) + k_act.shape
        )
        batch_tasks = [env.task_names[int(t)] for t in flat_t[sl]]
        recorded = pick_recorded_worlds(batch_tasks, needed, n_record) if record else []
        idx = np.zeros(n_record, np.int32)
        idx[: len(recorded)] = recorded
        idx = jnp.asarray(idx)
        chunks = []
        for seg in range(n_segments):
            carry, frames, (s, e, d) = advance_c(params, carry, keys[seg], idx)
            if recorded:
                # (calls, k, R, ...) -> (calls * k, R, ...)
                chunks.append(
                    {key: np.asarray(v).reshape((-1,) + v.shape[2:]) for key, v in frames.items()}
                )
            done = np.asarray(d)
            if pbar is not None:
                pbar.update(calls_per_segment * k)
            if done.all():  # frozen worlds change nothing: skip the rest of the time limit
                if pbar is not None:
                    pbar.update((n_segments - seg - 1) * calls_per_segment * k)
                break
        success[sl] = np.asarray(s)
        errors[sl] = np.asarray(e)
        finished = min(n, (i + 1) * bs)
        if pbar is not None:
            pbar.set_postfix(
                episodes=f"{finished}/{n}", success=f"{100 * success[:finished].mean():.0f}%"
            )
        if recorded:
            frames = {key: np.concatenate([c[key] for c in chunks]) for key in chunks[0]}
            instructions = np.asarray(jax.device_get(carry[0].episode.instruction))
            episodes = []
            for r, w in enumerate(recorded):
                if i * bs + w >= n:
                    continue  # a padding world repeats an episode already run
                views, length, success_step = _episode_views(frames, r)
                episodes.append(
                    dict(
                        task=batch_tasks[w],
                        variation=env.variation_names[int(flat_v[i * bs + w])],
                        instruction=env.instructions[int(instructions[w])],
                        episode=i * bs + w,
                        success=bool(success[i * bs + w]),
                        success_step=success_step,
                        length=length,
                        time_limit=limits[batch_tasks[w]],
                        views=views,
                    )
                )
            videos += keep_videos(episodes, needed)
    if pbar is not None:
        pbar.close()
    seconds = time.time() - t0
    grid.check_errors(errors, env, name)
    result = {"name": name, **grid.summary(success, seconds)}
    if config.chains:
        c_start, c_subtask, c_completed = make_chain_segments(
            env,
            actor,
            text,
            calls_per_subtask=_num_calls(chain_time_limit(), k),
            chain_len=CHAIN_LENGTH,
            families=config.chain_tasks,
        )
        var = env.variation_id(config.chain_variation)
        variation = jnp.full((bs,), var, jnp.int32)
        n_chain_batches = int(math.ceil(config.chains / bs))
        rng0 = chain_batch_rng(config.seed, 0)
        start_c = _compile(c_start, params, rng0, variation, what=f"chain reset of {name}")
        carry0, keys0 = jax.eval_shape(c_start, params, rng0, variation)
        key0 = jax.ShapeDtypeStruct(keys0.shape[1:], keys0.dtype)
        subtask_c = _compile(c_subtask, params, carry0, key0, what=f"chain sub-task of {name}")
        cbar = _progress_bar(progress, n_chain_batches * CHAIN_LENGTH, f"chains {name}", "sub-task")
        done = []
        for i in range(n_chain_batches):
            carry, keys = start_c(params, chain_batch_rng(config.seed, i), variation)
            check_chains_feasible(carry[0].info["chain"], config.chain_tasks)
            for j in range(CHAIN_LENGTH):
                carry = subtask_c(params, carry, keys[j])
                if cbar is not None:
                    cbar.update(1)
            done.append(np.asarray(c_completed(carry)))
        if cbar is not None:
            cbar.close()
        result["chains"] = chain_metrics(np.concatenate(done)[: config.chains])
    if out_dir and record:
        result["videos"] = _save_videos(videos, out_dir=out_dir, name=name)
    return result


def _save_videos(videos: Sequence[Mapping], *, out_dir: str, name: str) -> list:
    """Captioned GIFs ``<out>/videos/<name>_<task>_<outcome>_ep<i>.gif`` (side | depth | wrist);
    earlier videos of ``name`` are removed first, so the folder shows this evaluation only."""
    from falcon_jax.envs.video import caption_frames, episode_caption, save_video, side_by_side

    folder = os.path.join(out_dir, "videos")
    os.makedirs(folder, exist_ok=True)
    for old in os.listdir(folder):
        if old.startswith(f"{name}_") and old.endswith((".gif", ".mp4")):
            os.remove(os.path.join(folder, old))
    paths = []
    for ep in videos:
        rgb = side_by_side(ep["views"], upscale=2)
        captions = [
            episode_caption(
                task=ep["task"],
                variation=ep["variation"],
                instruction=ep["instruction"],
                step=t + 1,
                length=ep["length"],
                time_limit=ep["time_limit"],
                success_step=ep["success_step"],
            )
            for t in range(rgb.shape[0])
        ]
        outcome = "success" if ep["success"] else "failure"
        path = os.path.join(folder, f"{name}_{ep['task']}_{outcome}_ep{ep['episode']}.gif")
        paths.append(save_video(caption_frames(rgb, captions), path))
    return paths


def report(results: Sequence[dict], out_dir: str, fingerprint: Mapping | None = None) -> str:
    """Writes results.json / results.md / success.png for a policy and its baselines; returns the
    Markdown text (also printed by eval.py). ``fingerprint`` (:func:`evaluation_fingerprint`) is
    stored in results.json, so a rerun can reuse the evaluation."""
    main = results[0]
    rows = []
    for r in main["rows"]:
        row = dict(r)
        lo, hi = wilson_interval(round(r["success"] * r["episodes"]), r["episodes"])
        row["95 % CI"] = f"{100 * float(lo):.0f}–{100 * float(hi):.0f} %"
        for base in results[1:]:
            match = [
                x
                for x in base["rows"]
                if x["task"] == r["task"] and x["variation"] == r["variation"]
            ]
            if match:
                row[f"baseline_{base['name']}"] = match[0]["success"]
        rows.append(row)
    md = [
        f"## Closed-loop evaluation: {policy_label(main['name'])}",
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
        + "".join(f", {policy_label(b['name'])}: {100 * b['success']:.1f} %" for b in results[1:])
    )
    if "chains" in main:
        md += ["", chain_table(main["chains"])]
    os.makedirs(out_dir, exist_ok=True)
    png = plot_success(
        {r["name"]: r["rows"] for r in results},
        os.path.join(out_dir, "success.png"),
        title=f"{policy_label(main['name'])} vs baselines ({main['episodes']} episodes)",
    )
    md += ["", f"Plot: {png}"]
    if main.get("videos"):
        md += ["Videos: " + ", ".join(main["videos"])]
    text = "\n".join(md)
    md_path = os.path.join(out_dir, "results.md")
    with open(md_path + ".tmp", "w") as f:
        f.write(text + "\n")
    os.replace(md_path + ".tmp", md_path)
    # results.json last: its fingerprint marks the evaluation finished (see finished_evaluation).
    doc = {"results": list(results)}
    if fingerprint is not None:
        doc["fingerprint"] = dict(fingerprint)
    write_json(doc, os.path.join(out_dir, "results.json"))
    return text


def _checkpoint_fingerprint(checkpoint: str) -> dict:
    """A checkpoint directory's path, its step directories and their newest modification time
    (so a resumed or retrained stage counts as new)."""
    path = os.path.realpath(checkpoint)
    entries = sorted(os.listdir(path)) if os.path.isdir(path) else []
    # A stage's checkpoints/ holds one directory per saved step: only those count (a manager
    # opened on a finished stage may touch its metadata without saving anything new).
    steps = [e for e in entries if e.isdigit()]
    entries = steps or entries
    mtime = max((os.stat(os.path.join(path, e)).st_mtime for e in entries), default=0.0)
    return dict(checkpoint=path, checkpoint_entries=entries, checkpoint_mtime=mtime)


def compared_checkpoints(checkpoint: str, config: EvalConfig) -> dict[str, str]:
    """``config.compare_stages`` → {stage: its checkpoints directory}, the siblings of
    ``checkpoint``'s stage directory. Raises FileNotFoundError naming a missing one."""
    run_dir = os.path.dirname(os.path.dirname(os.path.abspath(checkpoint)))
    out = {}
    for stage in config.compare_stages:
        path = os.path.join(run_dir, stage, "checkpoints")
        if not os.path.isdir(path):
            raise FileNotFoundError(
                f"eval.compare_stages has {stage!r}, but {path} does not exist (compared stages "
                f"are siblings of the evaluated checkpoint's stage directory in {run_dir})"
            )
        out[stage] = path
    return out


def evaluation_fingerprint(checkpoint: str, config: EvalConfig, dataset: str | None) -> dict:
    """What an evaluation's result depends on: the checkpoint and every compared one
    (:func:`_checkpoint_fingerprint`) and every setting of ``config`` but ``force``;
    JSON-normalised (tuples become lists)."""
    import json

    settings = dataclasses.asdict(config)
    settings.pop("force")
    fp = dict(
        **_checkpoint_fingerprint(checkpoint),
        compared={
            s: _checkpoint_fingerprint(p)
            for s, p in compared_checkpoints(checkpoint, config).items()
        },
        dataset=dataset,
        eval=settings,
    )
    return json.loads(json.dumps(fp))


def finished_evaluation(out_dir: str, fingerprint: Mapping) -> str | None:
    """The results.md text of a finished evaluation in ``out_dir`` with this fingerprint, or
    ``None`` (no results, an older format, another checkpoint or other settings)."""
    import json

    json_path, md_path = (os.path.join(out_dir, f) for f in ("results.json", "results.md"))
    if not (os.path.isfile(json_path) and os.path.isfile(md_path)):
        return None
    try:
        with open(json_path) as f:
            stored = json.load(f).get("fingerprint")
    except (OSError, ValueError):
        return None
    if stored != dict(fingerprint):
        log.info("%s is from another checkpoint or other settings: evaluating again", json_path)
        return None
    with open(md_path) as f:
        return f.read().rstrip("\n")


def evaluate_checkpoint(
    checkpoint: str,
    config: EvalConfig,
    out_dir: str,
    *,
    dataset: str | None = None,
    progress: bool = True,
) -> str:
    """Evaluates a trained (or converted) checkpoint, the compared stages of its run and the
    baselines on the same episodes; writes and returns the report. A finished evaluation of the same checkpoint and settings in ``out_dir`` is reused
    unless ``config.force``."""
    from falcon_jax.policy.policy import FalconPolicy

    fingerprint = evaluation_fingerprint(checkpoint, config, dataset)
    if not config.force:
        text = finished_evaluation(out_dir, fingerprint)
        if text is not None:
            log.info(
                "reusing the finished evaluation in %s (same checkpoint and settings; "
                "--config.eval.force=true evaluates again)",
                out_dir,
            )
            return text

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
    for stage, path in compared_checkpoints(checkpoint, config).items():
        other = FalconPolicy.from_checkpoint(path, dataset=dataset, execution=config.execution)
        results.append(
            evaluate(
                PolicyActor(other),
                other.params,
                config,
                None,  # videos of the evaluated policy only
                tokenize=other.tokenize,
                progress=progress,
                name=stage,
            )
        )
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
    return report(results, out_dir, fingerprint)


def evaluate_from_config(config: Any, checkpoint: str, out_dir: str) -> str:
    """``config.eval`` of an ml_collections config → :func:`evaluate_checkpoint`; prints the table."""
    from falcon_jax.recipe.configs_lib import to_jsonable

    ec = EvalConfig.from_dict(to_jsonable(config.eval))
    text = evaluate_checkpoint(checkpoint, ec, out_dir)
    print(text)
    print(
        f"\nresults: {os.path.join(out_dir, 'results.md')} (json: results.json, plot: success.png, videos: videos/)"
    )
    return text
