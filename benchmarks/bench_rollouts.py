"""Closed-loop rollout throughput: FALCON policy + MJX simulator (+ rendering) in one jitted loop.

    python benchmarks/bench_rollouts.py --batch 1024                 # GPU: tiny policy + sim, sim only
    python benchmarks/bench_rollouts.py --size full --batch 1024 --calls 2 --runs policy
    python benchmarks/bench_rollouts.py --runs sim --resolution 224  # simulator + renderer only
    python benchmarks/bench_rollouts.py --checkpoint runs/demo/stage2/checkpoints  # a trained policy
    python benchmarks/bench_rollouts.py --quick                      # CI smoke run (B = 2, 1 call)

Each run jits ``falcon_jax.policy.evaluate.make_episode_rollout`` — exactly what ``eval.py``
runs: ``vmap(env.reset)``, then a ``lax.scan`` over policy calls, each executing the action chunk
with a ``lax.scan`` of ``vmap(env.step)`` (10 Hz control, 5 physics sub-steps, side RGB-D + wrist
RGB rendered every step because the policy reads them) — and times a second call after the
compiling one. Runs:

==============  ==================================================================================
policy          ``--size tiny``: the ``configs/demo.py`` FALCON (tiny ESM + Kosmos + FC head,
                random weights, chunk 4) at 56²; ``--size full``: the ``configs/oxe.py`` FALCON
                (full ESM + Kosmos-2 + FC head, random bf16 weights, layer stacks scanned) at 224²;
                ``--checkpoint DIR``: the trained policy of a stage's ``checkpoints/`` directory
                (what ``eval.py --checkpoint`` loads) at its own resolution, its tokenizer
                encoding the suite's instructions
sim             the same loop with the uniform-random baseline actor (no model) reading the rendered
                images: the simulator and renderer alone, one action per step; alone
                (``--runs sim``) at any ``--resolution``
==============  ==================================================================================

env-steps/s = B × executed control steps / seconds of the timed call. Untrained weights emit
nearly constant actions that leave the arm still, which the constraint solver converges on at
once; a trained policy's moving, grasping arm is what an evaluation pays for (``--checkpoint``).
Writes JSON (``--out``).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402
from common import BenchmarkError  # noqa: E402

from falcon_jax.policy import ExecutionConfig  # noqa: E402
from falcon_jax.policy.evaluate import BaselineActor, PolicyActor, make_episode_rollout  # noqa: E402

NAME = "rollouts"


def checkpoint_policy(checkpoint: str, resolution: int | None):
    """(policy, model config) of a trained checkpoint; the rendered images must be the ones its
    model reads."""
    from falcon_jax.policy import FalconPolicy

    if not os.path.isdir(checkpoint):
        raise BenchmarkError(f"--checkpoint {checkpoint}: no such directory")
    # scanned stacks as for the random-weight policies: throughput, not launches, at B = 1024
    policy = FalconPolicy.from_checkpoint(
        checkpoint, execution=ExecutionConfig(mode="chunk"), unroll_scans=False
    )
    mc = policy.model_config
    if resolution is not None and resolution != mc.image_size:
        raise BenchmarkError(
            f"--resolution {resolution}: the checkpoint's policy reads {mc.image_size}² images "
            f"(drop --resolution)"
        )
    return policy, mc


def build_policy(size: str, resolution: int, seed: int):
    """(policy, text_len, model config) with random weights: the demo model (tiny) or the
    paper-size ``configs/oxe.py`` model with bf16 inference weights (full). The policy holds the
    weights in its serving layout (``policy.params``)."""
    mc, text_len = common.policy_model("demo" if size == "tiny" else "oxe")
    if mc.image_size != resolution:
        raise BenchmarkError(
            f"--resolution {resolution}: the {size} policy reads {mc.image_size}² images "
            f"(pass --resolution {mc.image_size}, or --runs sim for the simulator alone)"
        )
    # Throughput at B = 1024 is bound by matmul work, not per-layer launches: keep the stacks scanned
    # (unrolling the full model costs minutes of compile time for nothing here).
    policy = common.random_weight_policy(
        mc, size, text_len, seed, ExecutionConfig(mode="chunk"), unroll_scans=False
    )
    return policy, text_len, mc


class ViewingRandomActor(BaselineActor):
    """The uniform-random baseline made to read every rendered observation: its actions depend on
    a (never taken) branch of the images' means, so XLA cannot drop the renderer from the loop —
    the plain random actor ignores ``obs`` and its rollout compiles to physics alone."""

    def __init__(self):
        super().__init__("random")

    def step(self, params, state, obs, text_ids, text_mask, rng):
        state, a = super().step(params, state, obs, text_ids, text_mask, rng)
        probe = sum(
            jnp.mean(obs[k].astype(jnp.float32), axis=tuple(range(1, obs[k].ndim)))
            for k in ("image", "depth", "wrist_image")
            if k in obs
        )  # (B,), always >= 0
        return state, a.at[..., 0].add(jnp.where(probe < -1.0, 1e-3, 0.0)[:, None])


def run(name: str, env, actor, params, text_table, *, batch: int, calls: int, seed: int) -> dict:
    rollout = jax.jit(make_episode_rollout(env, actor, text_table, num_calls=calls, record=0))
    tasks = jnp.asarray(np.arange(batch) % len(env.task_names), jnp.int32)
    variations = jnp.zeros((batch,), jnp.int32)
    t0 = time.perf_counter()
    out = jax.block_until_ready(rollout(params, jax.random.PRNGKey(seed), tasks, variations))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    success, error, _ = jax.block_until_ready(
        rollout(params, jax.random.PRNGKey(seed + 1), tasks, variations)
    )
    seconds = time.perf_counter() - t0
    del out
    error = np.asarray(error)
    if error.any():
        raise BenchmarkError(
            f"{name}: simulation error in {int((error != 0).sum())} of {batch} episodes: "
            f"{env.error_message(int(np.bitwise_or.reduce(error)))}"
        )
    steps = calls * actor.steps_per_call
    return {
        "run": name,
        "batch": batch,
        "control_steps": steps,
        "policy_calls": calls,
        "first_call_s": first,
        "seconds": seconds,
        "env_steps_per_s": batch * steps / seconds,
        "success_rate": float(np.asarray(success).mean()),
    }


def print_report(payload: dict) -> None:
    print(
        f"\nclosed-loop rollouts ({payload['env']['device_kind']}, {payload['size']} policy, "
        f"{payload['resolution']}² RGB-D + wrist RGB)"
    )
    print(
        common.format_table(
            payload["runs"],
            [
                ("run", "run", ""),
                ("batch", "B", "d"),
                ("control_steps", "steps", "d"),
                ("env_steps_per_s", "env-steps/s", ".1f"),
                ("seconds", "timed s", ".3f"),
                ("first_call_s", "first call s", ".1f"),
            ],
        )
    )


def main() -> int:
    p = common.base_parser(NAME, __doc__)
    common.add_counts_flag(p, "--batch", "environments per run (default 1024; quick: 2)")
    p.add_argument(
        "--calls", type=int, default=None, help="policy calls per rollout (default 10; quick: 1)"
    )
    p.add_argument(
        "--resolution",
        type=int,
        default=None,
        help="rendered image side (default: the policy's input, 56 tiny / 224 full)",
    )
    p.add_argument("--runs", default="policy,sim", help="comma list of policy, sim")
    p.add_argument(
        "--checkpoint",
        default=None,
        help="the policy run uses this trained checkpoint (a stage's checkpoints/ directory) "
        "instead of random weights; its model sets the resolution",
    )
    args = p.parse_args()
    runs = [r for r in args.runs.split(",") if r]
    unknown = [r for r in runs if r not in ("policy", "sim")]
    if unknown:
        raise SystemExit(f"--runs: unknown {unknown}; choose from policy, sim")
    if args.quick and args.size == "full":
        raise SystemExit("--quick: the smoke run uses the tiny policy; drop --size full")
    if args.checkpoint and args.size == "full":
        raise SystemExit("--checkpoint: the checkpoint's model sets the size; drop --size full")
    batches = args.batch or ([2] if args.quick else [1024])
    calls = args.calls or (1 if args.quick else 10)

    from falcon_jax.envs.env import EnvConfig, make_env

    policy = None
    if args.checkpoint:
        policy, mc = checkpoint_policy(args.checkpoint, args.resolution)
        resolution = mc.image_size
    else:
        resolution = args.resolution or (56 if args.size == "tiny" else 224)
    env = make_env(EnvConfig(resolution=resolution))
    if policy is not None:
        steps_per_call = policy.steps_per_call
        model = dataclasses.asdict(mc.head) | {"image_size": mc.image_size}
    elif "policy" in runs:
        policy, text_len, mc = build_policy(args.size, resolution, args.seed)
        steps_per_call, vocab = policy.steps_per_call, mc.vlm.text.vocab_size
        model = dataclasses.asdict(mc.head) | {"image_size": mc.image_size}
    else:  # the simulator alone: the demo model's chunk sets the step count, no model is built
        demo, text_len = common.policy_model("demo")
        vocab, model = 1000, None
        steps_per_call = ExecutionConfig(mode="chunk").steps_per_call(demo.head.chunk)
    if args.checkpoint:  # the instructions as the trained policy reads them (eval.py's table)
        ids, mask = policy.tokenize(list(env.instructions))
        text_table = (jnp.asarray(ids), jnp.asarray(mask))
    else:
        n_instr = len(env.instructions)
        # token ids past the embedding table would embed as NaN
        ids = (np.arange(n_instr * text_len).reshape(n_instr, text_len) % (vocab - 3) + 3).astype(
            np.int32
        )
        text_table = (jnp.asarray(ids), jnp.ones((n_instr, text_len), bool))
    payload = {
        **common.payload_header(NAME, args, common.environment()),
        "checkpoint": os.path.abspath(args.checkpoint) if args.checkpoint else None,
        "resolution": resolution,
        "model": model,
        "runs": [],
        "complete": False,
    }
    for b in batches:
        for name in runs:
            print(f"[{name} B={b}] ...", flush=True)
            if name == "policy":
                # the policy's own (serving-layout) weights: fused q/k/v on GPUs
                r = run(
                    name,
                    env,
                    PolicyActor(policy),
                    policy.params,
                    text_table,
                    batch=b,
                    calls=calls,
                    seed=args.seed,
                )
            else:  # as many control steps as the policy run executes
                r = run(
                    name,
                    env,
                    ViewingRandomActor(),
                    None,
                    text_table,
                    batch=b,
                    calls=calls * steps_per_call,
                    seed=args.seed,
                )
            payload["runs"].append(r)
            # each run as it ends: a long GPU job killed later keeps what it measured
            print(
                f"[{name} B={b}] {r['env_steps_per_s']:.1f} env-steps/s ({r['seconds']:.3f} s timed, "
                f"first call {r['first_call_s']:.1f} s)",
                flush=True,
            )
            common.write_json(args.out, payload)
    payload["complete"] = True  # the partial files written on the way say false
    return common.finish(args.out, payload, print_report)


if __name__ == "__main__":
    common.run_main(main)
