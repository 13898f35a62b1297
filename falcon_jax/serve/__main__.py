"""``python -m falcon_jax.serve --checkpoint DIR [--port 8000] [--max_batch 8] [--batch_wait_ms 2]``:
serve a FALCON checkpoint over openpi's websocket protocol (docs/serving.md). Every padded batch
size is compiled before the server listens (``--no_warmup``: on its first request instead)."""

from __future__ import annotations

import argparse
import logging
import sys


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m falcon_jax.serve", description=__doc__)
    p.add_argument(
        "--checkpoint", required=True, help="a stage's checkpoints/ dir or a converted one"
    )
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--dataset", default=None, help="whose action statistics to un-normalise with")
    p.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)"
    )
    p.add_argument("--port", type=int, default=8000, help="TCP port (0: any free port)")
    p.add_argument("--max_batch", type=int, default=8, help="most clients per policy call")
    p.add_argument(
        "--batch_wait_ms",
        type=float,
        default=2.0,
        help="how long the oldest request waits for others to share its call",
    )
    # The execution flags' defaults and modes are ExecutionConfig's (policy.executor).
    from falcon_jax.policy.executor import MODES, ExecutionConfig

    default = ExecutionConfig()
    p.add_argument("--execution", default=default.mode, choices=MODES, help="chunk execution mode")
    p.add_argument(
        "--replan_every", type=int, default=default.replan_every, help="k of the 'receding' mode"
    )
    p.add_argument(
        "--ensemble_size", type=int, default=default.ensemble_size, help="E of the 'ensemble' mode"
    )
    p.add_argument("--max_message_mb", type=float, default=64.0, help="largest accepted message")
    p.add_argument(
        "--no_warmup",
        action="store_true",
        help="listen at once and compile each batch size on its first request (default: compile "
        "every batch size of the required-keys layout before listening)",
    )
    # Serving-layout switches of FalconPolicy (docs/evaluation.md, "The serving layout").
    from falcon_jax.nn.fused_dense import BLOCK_KERNELS
    from falcon_jax.nn.quantize import FORMATS

    p.add_argument(
        "--block_kernels",
        choices=BLOCK_KERNELS,
        default=None,
        help="transformer layers as Flax modules (default) or fused GEMMs (pallas: Triton, GPUs)",
    )
    p.add_argument(
        "--weight_format",
        choices=sorted(FORMATS),
        default=None,
        help="store the GEMM kernels in this float8 format (default: as in the checkpoint)",
    )
    args = p.parse_args(argv)
    if args.max_batch < 1:
        p.error(f"--max_batch must be >= 1, got {args.max_batch}")
    if args.batch_wait_ms < 0:
        p.error(f"--batch_wait_ms must be >= 0, got {args.batch_wait_ms}")
    if not 0 <= args.port <= 65535:
        p.error(f"--port must be in 0..65535, got {args.port}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    # this server's own events (connections, shutdown); other libraries' warnings and errors only
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("falcon_jax.serve").setLevel(logging.INFO)
    from falcon_jax.policy import ExecutionConfig, FalconPolicy
    from falcon_jax.serve.server import PolicyServer, run_server

    execution = ExecutionConfig(
        mode=args.execution, replan_every=args.replan_every, ensemble_size=args.ensemble_size
    )
    policy = FalconPolicy.from_checkpoint(
        args.checkpoint,
        step=args.step,
        dataset=args.dataset,
        execution=execution,
        block_kernels=args.block_kernels,
        weight_format=args.weight_format,
    )
    server = PolicyServer(
        policy,
        host=args.host,
        port=args.port,
        max_batch=args.max_batch,
        batch_wait_ms=args.batch_wait_ms,
        max_message_bytes=int(args.max_message_mb * (1 << 20)),
    )
    if not args.no_warmup:
        seconds = server.engine.warm_up()
        print(
            f"falcon_jax.serve: compiled batch sizes {list(server.engine.buckets)} in {seconds:.1f} s",
            flush=True,
        )
    run_server(server)
    return 0


if __name__ == "__main__":
    sys.exit(main())
