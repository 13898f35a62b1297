"""Collects scripted-expert demonstrations into an RLDS dataset (TFDS format).

    python -m falcon_jax.envs.collect --task lift pick_place stack --episodes 40 --out DIR \
        [--resolution 56] [--seed 0] [--variation default] [--batch-size 40] [--keep-failures]

writes ``DIR/<name>/1.0.0`` (``name`` defaults to ``falcon_sim``), readable with
``tfds.builder_from_directory(DIR/falcon_sim/1.0.0)``, in the simulated RLDS schema of
docs/design.md. Episodes run as one vmapped, jitted batch (policy = expert, simulator and
renderer in one ``lax.while_loop`` that stops when every world is done); TensorFlow is imported
only by the writer, with every GPU hidden from it.

Step t holds the observation *before* action t; an episode has one step per executed action
(the observation after the final action is not stored). ``is_terminal`` marks the last step of a
successful episode, ``reward`` is 1 on steps whose action reached success.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.envs import env as E
from falcon_jax.envs import experts as X
from falcon_jax.envs import tasks as T

DATASET_VERSION = "1.0.0"


log = logging.getLogger(__name__)


def _episode_seed(seed: int, index: int) -> int:
    return (int(seed) * 1_000_003 + int(index)) % (2**31 - 1)


def make_batch_rollout(
    env: E.TabletopEnv, n_steps: int, expert_config: X.ExpertConfig = X.ExpertConfig()
):
    """A jitted function (seeds (B,), tasks (B,), variations (B,)) → trajectories.

    Returns a dict of arrays with a leading (B, n_steps) layout: ``obs`` (the env's observation
    dict), ``action``, ``success``, ``error``, and ``length`` (B,) = the number of executed steps
    up to and including the one that ended the episode.
    """

    def one(seed, task, variation):
        key = jax.random.PRNGKey(seed)
        k_env, k_ex = jax.random.split(key)
        state0 = env.reset(k_env, task, variation)
        ex0 = X.init(k_ex, expert_config)
        obs_buf = jax.tree_util.tree_map(
            lambda x: jnp.zeros((n_steps,) + x.shape, x.dtype), state0.obs
        )
        buf = {
            "obs": obs_buf,
            "action": jnp.zeros((n_steps, 7), jnp.float32),
            "success": jnp.zeros((n_steps,), bool),
            "error": jnp.zeros((n_steps,), jnp.int32),
        }

        def cond(carry):
            state, _, t, _ = carry
            return (t < n_steps) & ~state.done

        def body(carry):
            state, ex, t, buf = carry
            action, ex = X.act(env, ex, state, expert_config)
            nxt = env.step(state, action)
            buf = {
                "obs": jax.tree_util.tree_map(lambda b, o: b.at[t].set(o), buf["obs"], state.obs),
                "action": buf["action"].at[t].set(action),
                "success": buf["success"].at[t].set(nxt.info["success"]),
                "error": buf["error"].at[t].set(nxt.info["error"]),
            }
            return nxt, ex, t + 1, buf

        final, _, length, buf = jax.lax.while_loop(cond, body, (state0, ex0, jnp.int32(0), buf))
        buf["length"] = length
        buf["final_success"] = final.info["success"]
        buf["instruction"] = final.episode.instruction
        return buf

    return jax.jit(jax.vmap(one))


def _features(resolution: int):
    import tensorflow_datasets as tfds

    h = w = resolution
    f32 = np.float32
    return tfds.features.FeaturesDict(
        {
            "steps": tfds.features.Dataset(
                {
                    "observation": tfds.features.FeaturesDict(
                        {
                            "image": tfds.features.Image(
                                shape=(h, w, 3), dtype=np.uint8, encoding_format="png"
                            ),
                            "wrist_image": tfds.features.Image(
                                shape=(h, w, 3), dtype=np.uint8, encoding_format="png"
                            ),
                            "depth": tfds.features.Tensor(shape=(h, w), dtype=f32),
                            "depth_mask": tfds.features.Tensor(shape=(h, w), dtype=np.bool_),
                            "state": tfds.features.Tensor(shape=(8,), dtype=f32),
                            "intrinsics": tfds.features.Tensor(shape=(3, 3), dtype=f32),
                            "extrinsics": tfds.features.Tensor(shape=(3, 4), dtype=f32),
                        }
                    ),
                    "action": tfds.features.Tensor(shape=(7,), dtype=f32),
                    "language_instruction": tfds.features.Text(),
                    "reward": tfds.features.Scalar(dtype=f32),
                    "discount": tfds.features.Scalar(dtype=f32),
                    "is_first": tfds.features.Scalar(dtype=np.bool_),
                    "is_last": tfds.features.Scalar(dtype=np.bool_),
                    "is_terminal": tfds.features.Scalar(dtype=np.bool_),
                }
            ),
            "episode_metadata": tfds.features.FeaturesDict(
                {
                    "task": tfds.features.Text(),
                    "variation": tfds.features.Text(),
                    "seed": tfds.features.Scalar(dtype=np.int64),
                    "success": tfds.features.Scalar(dtype=np.bool_),
                }
            ),
        }
    )


def _import_tfds():
    """TensorFlow / TFDS for the writer only, with every GPU hidden from TensorFlow."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    import importlib.util

    if (
        "importlib_resources" not in sys.modules
        and importlib.util.find_spec("importlib_resources") is None
    ):
        # TFDS 4.9 imports the importlib_resources backport lazily; the stdlib module is equivalent.
        import importlib.resources
        import importlib.resources.abc  # noqa: F401

        sys.modules["importlib_resources"] = importlib.resources
    import tensorflow as tf

    try:
        tf.config.set_visible_devices([], "GPU")
    except RuntimeError:
        pass
    import tensorflow_datasets as tfds

    return tfds


def _episode_example(traj: dict, b: int, env: E.TabletopEnv, meta: dict):
    n = int(traj["length"][b])
    succ = bool(traj["final_success"][b])
    text = env.instructions[int(traj["instruction"][b])]
    steps = []
    success_steps = traj["success"][b, :n]
    first_success = int(np.argmax(success_steps)) if success_steps.any() else -1
    for t in range(n):
        o = {
            k: traj["obs"][k][b, t]
            for k in (
                "image",
                "wrist_image",
                "depth",
                "depth_mask",
                "state",
                "intrinsics",
                "extrinsics",
            )
        }
        steps.append(
            {
                "observation": o,
                "action": traj["action"][b, t].astype(np.float32),
                "language_instruction": text,
                "reward": np.float32(1.0 if t >= first_success >= 0 else 0.0),
                "discount": np.float32(1.0),
                "is_first": t == 0,
                "is_last": t == n - 1,
                "is_terminal": (t == n - 1) and succ,
            }
        )
    return {"steps": steps, "episode_metadata": dict(meta, success=succ)}


def collect(
    tasks: Sequence[str],
    episodes: int,
    out_dir: str,
    resolution: int = 56,
    seed: int = 0,
    variations: Sequence[str] = ("default",),
    name: str = "falcon_sim",
    batch_size: int = 40,
    keep_failures: bool = False,
    progress: bool = True,
    max_steps: int | None = None,
) -> dict:
    """Collects ``episodes`` expert episodes per task (and per variation) into an RLDS dataset.

    Args:
      tasks: task family names (env.task_names). episodes: episodes per (task, variation).
      out_dir: the data dir; the dataset goes to ``out_dir/name/1.0.0`` (must not exist yet).
      resolution: image size (multiple of 14). seed: base seed (episode i uses
        ``(seed * 1000003 + i) mod (2**31 - 1)``, stored in ``episode_metadata/seed``).
      variations: variation names, cycled over. batch_size: worlds per jitted batch (the last
        batch is padded). keep_failures: also write episodes the expert failed.
      max_steps: cap on the episode length (default: the longest time limit of the tasks).

    Returns:
      summary dict: ``path``, ``episodes`` (attempted), ``written``, ``expert_success`` (rate),
      ``per_task`` {task: success rate}, ``frames`` (steps written), ``seconds``.
    """
    if not tasks:
        raise ValueError("collect: tasks must name at least one task")
    task_ids = [T.task_id(t) for t in tasks]
    var_ids = [T.variation_id(v) for v in variations]
    if episodes < 1:
        raise ValueError(f"collect: episodes must be >= 1, got {episodes}")
    if batch_size < 1:
        raise ValueError(f"collect: batch_size must be >= 1, got {batch_size}")
    path = os.path.join(out_dir, name, DATASET_VERSION)
    if os.path.exists(path):
        raise ValueError(f"collect: {path} already exists; choose another out_dir or name")
    t0 = time.time()
    env = E.make_env(E.EnvConfig(resolution=resolution, render=True))
    jobs = []
    for t in task_ids:
        for i in range(episodes):
            v = var_ids[i % len(var_ids)]
            jobs.append((t, v, _episode_seed(seed, len(jobs))))
    n_steps = max_steps or max(T.TASKS[t].time_limit for t in task_ids)
    batch_size = min(batch_size, len(jobs))
    rollout = make_batch_rollout(env, n_steps)
    examples = []
    per_task_ok = {T.TASK_NAMES[t]: [] for t in task_ids}
    frames = 0
    try:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="collect", unit="ep", disable=not progress)
    except ImportError:  # pragma: no cover - tqdm is a dependency
        bar = None
    for start in range(0, len(jobs), batch_size):
        chunk = jobs[start : start + batch_size]
        pad = chunk + [chunk[-1]] * (batch_size - len(chunk))
        arr = np.array(pad)
        args = (
            jnp.asarray(arr[:, 2], jnp.int32),
            jnp.asarray(arr[:, 0], jnp.int32),
            jnp.asarray(arr[:, 1], jnp.int32),
        )
        if start == 0:  # XLA compiles the batch rollout once; minutes on a CPU, so say so
            log.info(
                "compiling the expert rollout (%d worlds, %d steps; first call) ...",
                batch_size,
                n_steps,
            )
            t_compile = time.perf_counter()
            rollout = rollout.lower(*args).compile()
            log.info("compiled the expert rollout in %.1f s", time.perf_counter() - t_compile)
        traj = jax.device_get(rollout(*args))
        if np.any(traj["error"]):
            raise RuntimeError(
                f"collect: the simulator flagged errors "
                f"{env.error_message(int(np.bitwise_or.reduce(traj['error'].reshape(-1))))}"
            )
        for b, (t, v, s) in enumerate(chunk):
            ok = bool(traj["final_success"][b])
            per_task_ok[T.TASK_NAMES[t]].append(ok)
            if ok or keep_failures:
                meta = {
                    "task": T.TASK_NAMES[t],
                    "variation": T.VARIATION_NAMES[v],
                    "seed": np.int64(s),
                }
                examples.append(_episode_example(traj, b, env, meta))
                frames += int(traj["length"][b])
        if bar is not None:
            bar.update(len(chunk))
    if bar is not None:
        bar.close()
    if not examples:
        raise RuntimeError(
            "collect: the expert succeeded in no episode; nothing to write "
            "(pass keep_failures=True to write failures)"
        )
    tfds = _import_tfds()
    # TFDS draws bars of its own ("Generating splits", "Shuffling") over a write of a few seconds,
    # in its format, around the collector's: the episodes were counted above.
    tfds.disable_progress_bar()
    os.makedirs(out_dir, exist_ok=True)
    tfds.dataset_builders.store_as_tfds_dataset(
        name=name,
        version=DATASET_VERSION,
        features=_features(resolution),
        split_datasets={"train": [(f"ep{i:06d}", ex) for i, ex in enumerate(examples)]},
        data_dir=out_dir,
        description="falcon_jax MJX tabletop scripted-expert demonstrations",
        disable_shuffling=True,
    )
    all_ok = [ok for v in per_task_ok.values() for ok in v]
    summary = {
        "path": path,
        "episodes": len(jobs),
        "written": len(examples),
        "expert_success": float(np.mean(all_ok)),
        "per_task": {k: float(np.mean(v)) for k, v in per_task_ok.items()},
        "frames": frames,
        "seconds": time.time() - t0,
    }
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m falcon_jax.envs.collect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--task",
        nargs="+",
        required=True,
        help=f"task families (space or comma separated): {', '.join(T.TASK_NAMES)}",
    )
    p.add_argument("--episodes", type=int, required=True, help="episodes per task")
    p.add_argument("--out", required=True, help="output data dir")
    p.add_argument("--resolution", type=int, default=56)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--variation",
        nargs="+",
        default=["default"],
        help=f"variations, cycled over episodes: {', '.join(T.VARIATION_NAMES)}",
    )
    p.add_argument("--name", default="falcon_sim")
    p.add_argument("--batch-size", type=int, default=40)
    p.add_argument("--keep-failures", action="store_true")
    args = p.parse_args(argv)
    tasks = [t for arg in args.task for t in arg.split(",") if t]
    variations = [v for arg in args.variation for v in arg.split(",") if v]
    options = ("resolution", "seed", "name", "batch_size", "keep_failures")  # flag = keyword
    try:
        s = collect(
            tasks,
            args.episodes,
            args.out,
            variations=variations,
            **{k: getattr(args, k) for k in options},
        )
    except ValueError as e:
        p.error(str(e))
    print(
        f"wrote {s['written']}/{s['episodes']} episodes, {s['frames']} frames to {s['path']} "
        f"in {s['seconds']:.0f} s; expert success {s['expert_success']:.1%}"
    )
    for k, v in s["per_task"].items():
        print(f"  {k:14s} {v:.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
