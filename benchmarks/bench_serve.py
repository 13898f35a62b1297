"""The policy server's cost: loopback latency overhead over the in-process call, and throughput
against the number of concurrent clients.

    python benchmarks/bench_serve.py                       # tiny policy, 1, 2, 4, 8 clients
    python benchmarks/bench_serve.py --size full --clients 1 2 4 8 16 --max_batch 16
    python benchmarks/bench_serve.py --quick               # CI smoke run

The server (:class:`falcon_jax.serve.server.PolicyServer`, what ``python -m falcon_jax.serve``
runs) listens on 127.0.0.1 in a thread of this process; clients are
:class:`falcon_jax.serve.client.PolicyClient` threads (one environment each, as a robot would
connect), so client, server and the policy share one Python interpreter: the overhead measured is
an upper bound of a separate-process client. Every program is compiled before timing: the
server's padded batch sizes as the server does before listening (``PolicyEngine.warm_up``), then
the in-process call.

==================  ==============================================================================
in_process          ``FalconPolicy.__call__`` on one environment's frame (the robot API, no server)
loopback            one client's round trip: serialisation, websocket, queueing, the batched call;
                    ``overhead_ms`` = its median − the in-process median; ``server_infer`` the
                    server's own per-request policy time
throughput          N clients each sending ``--iters`` requests back to back: requests/s over all,
                    per-request latency, the mean number of clients served per policy call
==================  ==============================================================================

Models: ``--size tiny`` is the ``configs/tiny.py`` FALCON (28², random weights); ``--size full``
the ``configs/oxe.py`` FALCON (224², random bf16 weights). Temporal ensembling, 1 action per call.
Writes JSON (``--out``).
"""

from __future__ import annotations

import asyncio
import os
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402
from common import BenchmarkError  # noqa: E402

from falcon_jax.models.vlm.tokenizer import WordTokenizer  # noqa: E402
from falcon_jax.policy import ExecutionConfig, FalconPolicy  # noqa: E402
from falcon_jax.serve.client import PolicyClient  # noqa: E402
from falcon_jax.serve.server import PolicyServer  # noqa: E402

NAME = "serve"
INSTRUCTION = "pick up the red block"


def build_policy(size: str, seed: int) -> FalconPolicy:
    """Random weights: the tiny config's FALCON, or the paper-size OXE one in bf16."""
    mc, text_len = common.policy_model("tiny" if size == "tiny" else "oxe")
    return common.random_weight_policy(
        mc,
        size,
        text_len,
        seed,
        ExecutionConfig(mode="ensemble"),
        tokenizer=WordTokenizer.from_instructions([INSTRUCTION]),
    )


class ServerThread:
    """A :class:`PolicyServer` on 127.0.0.1 (free port) in a background event-loop thread."""

    def __init__(self, policy, *, max_batch: int, batch_wait_ms: float):
        self.server = PolicyServer(
            policy, host="127.0.0.1", port=0, max_batch=max_batch, batch_wait_ms=batch_wait_ms
        )
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout=120):
            raise BenchmarkError("the policy server did not start within 120 s")
        self.uri = f"ws://127.0.0.1:{self.server.port}"

    def _run(self):
        async def main():
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            ready = asyncio.Event()
            task = asyncio.create_task(self.server.serve(self._stop, ready))
            await ready.wait()
            self._ready.set()
            await task

        asyncio.run(main())

    def close(self):
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=60)


def observation(policy, rng) -> dict:
    s = policy.model_config.image_size
    return {"image": rng.integers(0, 256, (s, s, 3), dtype=np.uint8), "instruction": INSTRUCTION}


def compile_programs(policy, server: PolicyServer, obs: dict, batched: dict) -> float:
    """Compiles the server's program of every padded batch size (``PolicyEngine.warm_up``, as
    ``python -m falcon_jax.serve`` does before listening: all at once in threads, compilation
    only) and, after it, the in-process program; returns the seconds it took. Nothing executes
    while another program compiles or runs: XLA's CUDA-graph command buffers fail a capture that
    overlaps another thread's cuDNN work."""
    t0 = time.perf_counter()
    server.engine.warm_up()
    policy(batched, [INSTRUCTION])
    return time.perf_counter() - t0


def drive(uri: str, obs: dict, n_clients: int, iters: int, warmup: int, timeout_s: float) -> dict:
    """``n_clients`` threads, each ``warmup`` + ``iters`` back-to-back requests; the timed window
    starts when every client has finished its warm-up."""
    latencies: list[list[float]] = [[] for _ in range(n_clients)]
    batch_sizes: list[int] = []
    errors: list[str] = []
    barrier = threading.Barrier(n_clients + 1, timeout=timeout_s)
    done = threading.Barrier(n_clients + 1, timeout=timeout_s)

    def client_loop(i):
        try:
            with PolicyClient(uri, timeout_s=timeout_s) as client:
                for _ in range(warmup):
                    client.infer(obs)
                barrier.wait()
                for _ in range(iters):
                    t0 = time.perf_counter()
                    out = client.infer(obs)
                    latencies[i].append(time.perf_counter() - t0)
                    batch_sizes.append(int(out["server_timing"]["batch_size"]))
                done.wait()
        except Exception as e:  # noqa: BLE001 - reported as a benchmark failure
            errors.append(f"client {i}: {e!r}")
            barrier.abort()
            done.abort()

    threads = [
        threading.Thread(target=client_loop, args=(i,), daemon=True) for i in range(n_clients)
    ]
    for th in threads:
        th.start()
    try:
        barrier.wait()
        t0 = time.perf_counter()
        done.wait()
        seconds = time.perf_counter() - t0
    except threading.BrokenBarrierError:
        seconds = None
    for th in threads:
        th.join(timeout=timeout_s)
    if errors or seconds is None:
        raise BenchmarkError(f"{n_clients} clients: {errors or 'a client did not finish'}")
    flat = [t for per in latencies for t in per]
    return {
        "clients": n_clients,
        "requests": len(flat),
        "seconds": seconds,
        "requests_per_s": len(flat) / seconds,
        "latency": common.summarize(flat),
        "mean_batch": float(np.mean(batch_sizes)),
    }


def main() -> int:
    p = common.base_parser(NAME, __doc__)
    common.add_counts_flag(p, "--clients", "concurrent client counts (default 1 2 4 8; quick: 1 2)")
    p.add_argument("--max_batch", type=int, default=8, help="the server's --max_batch")
    p.add_argument("--batch_wait_ms", type=float, default=2.0, help="the server's --batch_wait_ms")
    p.add_argument("--timeout_s", type=float, default=600.0, help="per-reply limit")
    args = p.parse_args()
    if args.dry_run:
        raise SystemExit("--dry_run: bench_serve measures a running server; it has no dry run")
    clients = args.clients or ([1, 2] if args.quick else [1, 2, 4, 8])
    if min(clients) < 1:
        raise SystemExit(f"--clients must be >= 1, got {clients}")
    iters, warmup = common.iteration_counts(args, full=(50, 5), tiny=(100, 10), quick=(5, 2))
    out_path = args.out

    policy = build_policy(args.size, args.seed)
    rng = np.random.default_rng(args.seed)
    obs = observation(policy, rng)
    batched = {"image": obs["image"][None]}

    srv = ServerThread(policy, max_batch=args.max_batch, batch_wait_ms=args.batch_wait_ms)
    payload = {
        **common.payload_header(NAME, args, common.environment()),
        "model": {
            "image_size": policy.model_config.image_size,
            "window": policy.window,
            "chunk": policy.chunk,
            "execution": policy.execution.mode,
        },
        "server": {
            "max_batch": args.max_batch,
            "batch_wait_ms": args.batch_wait_ms,
            "buckets": list(srv.server.engine.buckets),
        },
        "throughput": [],
        "complete": False,
    }
    try:
        payload["server"]["compile_s"] = compile_programs(policy, srv.server, obs, batched)
        print(f"compiled every program in {payload['server']['compile_s']:.1f} s", flush=True)
        # in-process: the robot API on one environment
        _, times = common.time_calls(
            lambda c: policy(batched, [INSTRUCTION]),
            None,
            iters=iters,
            warmup=warmup,
            block=lambda c: c,
        )
        in_process = {"latency": common.summarize(times)}
        with PolicyClient(srv.uri, timeout_s=args.timeout_s) as client:
            for _ in range(warmup):
                client.infer(obs)
            rtt, infer = [], []
            for _ in range(iters):
                t0 = time.perf_counter()
                out = client.infer(obs)
                rtt.append(time.perf_counter() - t0)
                infer.append(out["server_timing"]["infer_ms"] / 1e3)
        loopback = {
            "latency": common.summarize(rtt),
            "server_infer": common.summarize(infer),
        }
        loopback["overhead_ms"] = (
            loopback["latency"]["median_ms"] - in_process["latency"]["median_ms"]
        )
        payload.update(in_process=in_process, loopback=loopback)
        print(
            f"in-process {in_process['latency']['median_ms']:.3f} ms, loopback "
            f"{loopback['latency']['median_ms']:.3f} ms (overhead {loopback['overhead_ms']:.3f} ms)",
            flush=True,
        )
        # each part as it ends: a long GPU job killed later keeps what it measured
        common.write_json(out_path, payload)
        for n in clients:
            print(f"[{n} clients] ...", flush=True)
            r = drive(srv.uri, obs, n, iters, warmup, args.timeout_s)
            if not all(np.isfinite([r["requests_per_s"], r["latency"]["median_ms"]])):
                raise BenchmarkError(f"non-finite throughput result {r}")
            payload["throughput"].append(r)
            print(f"[{n} clients] {r['requests_per_s']:.1f} requests/s", flush=True)
            common.write_json(out_path, payload)
    finally:
        srv.close()
    payload["complete"] = True  # the partial files written on the way say false
    return common.finish(out_path, payload, print_report)


def print_report(payload: dict) -> None:
    in_process, loopback = payload["in_process"], payload["loopback"]
    print(
        f"\npolicy server on loopback ({payload['env']['device_kind']}, {payload['size']} policy): "
        f"in-process {in_process['latency']['median_ms']:.2f} ms, round trip "
        f"{loopback['latency']['median_ms']:.2f} ms (overhead {loopback['overhead_ms']:.2f} ms)"
    )
    print(
        common.format_table(
            [dict(r, median_ms=r["latency"]["median_ms"]) for r in payload["throughput"]],
            [
                ("clients", "clients", "d"),
                ("requests_per_s", "requests/s", ".1f"),
                ("median_ms", "median ms", ".2f"),
                ("mean_batch", "mean batch", ".2f"),
            ],
        )
    )


if __name__ == "__main__":
    common.run_main(main)
