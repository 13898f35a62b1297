"""Throughput of the MJX tabletop suite: env-steps/s with and without rendering.

    python benchmarks/bench_envs.py [--quick] [--batch 1 64 1024] [--resolution 56]
        [--steps 10] [--json out.json]

For every batch size B, one jitted ``lax.scan`` of ``--steps`` control steps (10 Hz, 5 physics
sub-steps each) of ``jax.vmap(env.step)`` driven by the scripted experts of a task mix, timed
after a warm-up call (compile time reported separately). "render" adds the side RGB-D and the
wrist RGB images of every step. ``--quick`` (CI smoke run) uses B ∈ {1, 4}, 3 steps.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(
    0, os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
)  # the repository root
from falcon_jax.envs import env as E  # noqa: E402
from falcon_jax.envs import experts as X  # noqa: E402
from falcon_jax.envs import tasks as T  # noqa: E402


def _bench(batch: int, resolution: int, render: bool, steps: int) -> dict:
    env = E.make_env(E.EnvConfig(resolution=resolution, render=render))
    task_ids = jnp.arange(batch) % T.N_TASKS
    keys = jax.random.split(jax.random.PRNGKey(0), batch)

    @jax.jit
    def start(keys):
        states = jax.vmap(env.reset)(keys, task_ids, jnp.zeros_like(task_ids))
        experts = jax.vmap(X.init)(keys)
        return states, experts

    @jax.jit
    def run(states, experts):
        def body(carry, _):
            s, e = carry
            a, e = jax.vmap(lambda ee, ss: X.act(env, ee, ss))(e, s)
            s = jax.vmap(env.step)(s, a)
            return (s, e), s.obs["state"][:, 0]

        (s, e), trace = jax.lax.scan(body, (states, experts), None, length=steps)
        return s, e, trace

    states, experts = jax.block_until_ready(start(keys))
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(states, experts))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(out[0], out[1]))
    dt = time.perf_counter() - t0
    return {
        "batch": batch,
        "render": render,
        "resolution": resolution if render else None,
        "steps": steps,
        "seconds": dt,
        "first_call_s": compile_s,
        "env_steps_per_s": batch * steps / dt,
        "physics_steps_per_s": batch * steps * 5 / dt,
    }


def main():
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 64, 1024])
    p.add_argument("--resolution", type=int, default=56)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--no-render-only", action="store_true", help="skip the rendering runs")
    p.add_argument("--json", default="bench_envs.json")
    args = p.parse_args()
    batches, steps = ([1, 4], 3) if args.quick else (args.batch, args.steps)
    rows = []
    for render in [False] if args.no_render_only else [False, True]:
        for b in batches:
            r = _bench(b, args.resolution, render, steps)
            rows.append(r)
            print(
                f"B={r['batch']:5d} render={str(render):5s} res={args.resolution:4d}  "
                f"{r['env_steps_per_s']:10.1f} env-steps/s  ({r['physics_steps_per_s']:.0f} physics "
                f"steps/s; first call {r['first_call_s']:.1f} s)",
                flush=True,
            )
    meta = {
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "jax": jax.__version__,
    }
    with open(args.json, "w") as f:
        json.dump({"meta": meta, "results": rows}, f, indent=2)
    print(f"{'batch':>6} {'render':>7} {'env-steps/s':>12} {'first call (s)':>15}")
    for r in rows:
        print(
            f"{r['batch']:6d} {str(r['render']):>7} {r['env_steps_per_s']:12.1f} "
            f"{r['first_call_s']:15.1f}"
        )
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
