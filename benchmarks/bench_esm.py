"""ESM forward / train-step speed.

    python benchmarks/bench_esm.py --size full --batch 1 --frames 16 --dtype bfloat16 --heads none
    python benchmarks/bench_esm.py --size tiny --frames 2            # CPU smoke run

Prints compile time and the median step time over ``--iters`` runs (after one warm-up), for the
policy path (``--heads none``: spatial tokens only), the full inference (camera + depth), or a
training step (``--train``: value_and_grad of the VGGT loss with every head, remat on).
Parameters are random (fixture-style), so no checkpoint is needed.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.convert.esm import convert_esm_state_dict, random_official_esm_state_dict
from falcon_jax.models.esm import EmbodiedSpatialModel, ESMConfig, esm_param_counts
from falcon_jax.models.esm_losses import esm_loss


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", choices=("tiny", "full"), default="tiny")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument(
        "--image", type=int, default=None, help="square image side (default 224 full, 56 tiny)"
    )
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--heads", choices=("none", "camera", "all"), default="none")
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--iters", type=int, default=10)
    args = ap.parse_args()

    make = ESMConfig.full if args.size == "full" else ESMConfig.tiny
    cfg = make(dtype=args.dtype, remat=args.train, point_head=args.train)
    side = args.image or (224 if args.size == "full" else 56)
    params, _ = convert_esm_state_dict(random_official_esm_state_dict(cfg), cfg)
    params = jax.device_put(params)
    model = EmbodiedSpatialModel(cfg)
    b, s = args.batch, args.frames
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(size=(b, s, side, side, 3)), jnp.float32)
    heads = {"none": (), "camera": ("camera",), "all": ("camera", "depth")}[args.heads]

    if args.train:
        depth = jnp.asarray(rng.uniform(0.5, 3, (b, s, side, side)), jnp.float32)
        mask = jnp.ones((b, s, side, side), bool)
        ext = (
            jnp.tile(jnp.eye(3, 4), (b, s, 1, 1))
            .at[:, :, 0, 3]
            .set(jnp.arange(s, dtype=jnp.float32))
        )
        intr = jnp.tile(
            jnp.array([[side, 0, side / 2], [0, side, side / 2], [0, 0, 1.0]]), (b, s, 1, 1)
        )
        batch = dict(depth=depth, point_mask=mask, extrinsics=ext, intrinsics=intr)

        def loss(p):
            out = model.apply(
                {"params": p},
                images,
                depth=depth,
                depth_mask=mask,
                extrinsics=ext,
                intrinsics=intr,
                heads=("camera", "depth", "point"),
                train=True,
            )
            return esm_loss(out, batch)["objective"]

        step = jax.jit(jax.value_and_grad(loss))
        run = lambda: step(params)  # noqa: E731
    else:
        fwd = jax.jit(lambda p, x: model.apply({"params": p}, x, heads=heads))
        run = lambda: fwd(params, images)  # noqa: E731

    t0 = time.perf_counter()
    jax.block_until_ready(run())
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(args.iters):
        t0 = time.perf_counter()
        jax.block_until_ready(run())
        times.append(time.perf_counter() - t0)
    counts = esm_param_counts(cfg)
    print(
        f"device={jax.devices()[0].device_kind} size={args.size} params={counts['total']:,} B={b} S={s} "
        f"image={side} dtype={args.dtype} heads={args.heads} train={args.train}"
    )
    print(
        f"first call (compile + run) {compile_s:.2f} s; median step {1e3 * float(np.median(times)):.2f} ms"
    )


if __name__ == "__main__":
    main()
