"""The fused GEMMs of one ESM transformer block: XLA against the Pallas kernel, per tile size.

    python benchmarks/bench_kernels.py --size full --batch 1 8          # GPU: xla vs pallas, tile sweep
    python benchmarks/bench_kernels.py --size tiny --quick               # CPU smoke: xla vs interpret

A block of the ESM (DINOv2 or aggregator, ``configs/oxe.py`` dims) runs four GEMMs on the
(B·T, C) float32 residual stream, T = 261 tokens per frame at 224²; ``falcon_jax.nn.fused_dense``
computes each with its neighbours fused:

- ``norm_qkv``: LayerNorm → (C, 3C) GEMM;
- ``proj_residual``: (C, C) GEMM → LayerScale → + residual;
- ``norm_fc1_gelu``: LayerNorm → (C, 4C) GEMM → exact GELU;
- ``fc2_residual``: (4C, C) GEMM → LayerScale → + residual.

The sweep starts with ``Tiles.auto`` (what the fused layers use: the largest tile whose grid
fills ≈ 128 SMs), then fixed tiles.

Per GEMM and batch it times (one jitted call of ``--repeat`` GEMMs with their own operands, so
the figure is per GEMM without the per-call dispatch) the "xla" implementation (the same math as
jnp; XLA fuses what it can) and the Pallas kernel at each tile size of ``--tiles`` (on a GPU:
Triton; on a CPU: the Pallas interpreter, correctness only), checks that every output is finite and records
``max |pallas − xla|`` (the GPU numerical check of the kernel), the best tile per GEMM and the
analytic floor (``common.roofline``-style: FLOPs at the peak, weight bytes at the bandwidth).
"""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402
from common import BenchmarkError  # noqa: E402

from falcon_jax.models.esm import ESMConfig  # noqa: E402
from falcon_jax.nn.fused_dense import Tiles, fused_dense  # noqa: E402
from falcon_jax.nn.precision import canonical_dtype  # noqa: E402

NAME = "kernels"
# (block_m, block_n, block_k, num_warps, num_stages); "auto" = fused_dense's default for the
# shape (Tiles.auto), then fixed tiles.
TILE_SWEEP = (
    "auto",
    (64, 128, 64, 4, 3),
    (32, 128, 64, 4, 4),
    (64, 64, 64, 4, 3),
    (32, 64, 128, 4, 3),
    (128, 128, 64, 8, 3),
    (64, 256, 64, 8, 3),
    (16, 128, 128, 4, 4),
)


def gemms(config: ESMConfig) -> dict:
    """name → (K, N, fused_dense keyword flags) of the four GEMMs of one block."""
    c, hidden = config.embed_dim, int(config.embed_dim * config.mlp_ratio)
    return {
        "norm_qkv": (c, 3 * c, dict(norm=True)),
        "proj_residual": (c, c, dict(residual=True)),
        "norm_fc1_gelu": (c, hidden, dict(norm=True, activation="gelu")),
        "fc2_residual": (hidden, c, dict(residual=True)),
    }


def operands(m: int, k: int, n: int, flags: dict, dtype, seed: int) -> tuple:
    """Random inputs of one GEMM: x (M, K) float32 (the residual stream) or ``dtype``, weights
    (K, N) / biases in ``dtype``, LayerNorm and LayerScale parameters, a float32 residual."""
    keys = jax.random.split(jax.random.key(seed), 7)
    normal = lambda i, shape, dt, s=1.0: (s * jax.random.normal(keys[i], shape)).astype(dt)  # noqa: E731
    x_dtype = jnp.float32 if flags.get("norm") else dtype
    args = dict(
        x=normal(0, (m, k), x_dtype),
        kernel=normal(1, (k, n), dtype, k**-0.5),
        bias=normal(2, (n,), dtype, 0.1),
    )
    kw = {}
    if flags.get("norm"):
        kw.update(
            norm_scale=1.0 + normal(3, (k,), dtype, 0.1), norm_bias=normal(4, (k,), dtype, 0.1)
        )
    if flags.get("residual"):
        kw.update(residual=normal(5, (m, n), jnp.float32), gamma=normal(6, (n,), dtype, 0.1))
    if flags.get("activation"):
        kw["activation"] = flags["activation"]
    return args, kw


def run_one(m, k, n, flags, impl, tiles, dtype, iters, warmup, seed, repeat=1):
    """One jitted call computing the GEMM on ``repeat`` independent operand sets (own weights
    each, as ``repeat`` layers of an unrolled stack: nothing stays in L2 between them) →
    (the first output as float32, per-GEMM latency = call time / repeat, compile seconds).
    ``repeat`` > 1 takes the per-call dispatch (≈ 0.1 ms on a GPU, far above one GEMM at
    M ≈ 261) out of the figure."""
    sets = [operands(m, k, n, flags, dtype, seed + i) for i in range(repeat)]
    static = {name: v for name, v in sets[0][1].items() if isinstance(v, str)}
    arrays = [
        (a["x"], a["kernel"], a["bias"], {name: v for name, v in kw.items() if name not in static})
        for a, kw in sets
    ]

    def call(arrays):
        return [
            fused_dense(
                x,
                kernel,
                bias,
                compute_dtype=dtype,
                implementation=impl,
                tiles=tiles,
                **rest,
                **static,
            )
            for x, kernel, bias, rest in arrays
        ]

    compiled, compile_s = common.compile_timed(jax.jit(call), arrays)
    outs = compiled(arrays)
    common.check_finite(f"{impl} output", outs)
    _, times = common.time_calls(lambda o: compiled(arrays), outs, iters=iters, warmup=warmup)
    per_gemm = [t / repeat for t in times]
    return np.asarray(outs[0].astype(jnp.float32)), common.summarize(per_gemm), compile_s


def main() -> int:
    p = common.base_parser(NAME, __doc__)
    p.add_argument(
        "--batch", type=int, nargs="+", default=None, help="frames per call (default 1 8; tiny: 1)"
    )
    p.add_argument(
        "--tokens", type=int, default=None, help="tokens per frame (default: 261 full, 21 tiny)"
    )
    p.add_argument(
        "--tiles",
        default="all",
        help="'all' (the sweep), 'default' (Tiles.auto only), or indices into the sweep, e.g. 0,2",
    )
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument(
        "--repeat",
        type=int,
        default=None,
        help="GEMMs per timed call, each with its own operands (default 32 full, 2 tiny); "
        "latencies are per GEMM",
    )
    args = p.parse_args()
    on_gpu = jax.default_backend() == "gpu"
    config = ESMConfig.full() if args.size == "full" else ESMConfig.tiny()
    batches = args.batch or ([1, 8] if args.size == "full" else [1])
    tokens = args.tokens or (
        config.num_special_tokens + (224 // config.patch_size) ** 2 if args.size == "full" else 21
    )
    iters, warmup = common.iteration_counts(args, full=(50, 5), tiny=(5, 1), quick=(2, 1))
    repeat = args.repeat if args.repeat is not None else (32 if args.size == "full" else 2)
    if repeat < 1:
        raise SystemExit(f"--repeat must be >= 1, got {repeat}")
    sweep = (
        TILE_SWEEP
        if args.tiles == "all"
        else TILE_SWEEP[:1]
        if args.tiles == "default"
        else tuple(TILE_SWEEP[int(i)] for i in args.tiles.split(","))
    )
    if not on_gpu:
        sweep = sweep[:1]  # the interpreter checks correctness; tile speed means nothing there
    kernel_impl = "pallas" if on_gpu else "interpret"
    dtype = canonical_dtype(args.dtype)
    payload = common.payload_header(
        NAME,
        args,
        common.environment(),
        timing=(iters, warmup),
        model="esm",
        kernel_impl=kernel_impl,
    )
    payload["tokens_per_frame"] = tokens
    payload["repeat"] = repeat
    payload["results"] = []
    for b in batches:
        m = b * tokens
        for name, (k, n, flags) in gemms(config).items():
            ref, ref_t, ref_c = run_one(
                m, k, n, flags, "xla", Tiles(), dtype, iters, warmup, args.seed, repeat
            )
            flops, weight_bytes = 2 * m * k * n, k * n * jnp.dtype(dtype).itemsize
            floor_ms = 1e3 * max(flops / common.FLOOR_FLOPS, weight_bytes / common.FLOOR_BANDWIDTH)
            row = dict(
                gemm=name,
                batch=b,
                m=m,
                k=k,
                n=n,
                floor_ms=floor_ms,
                xla=dict(latency=ref_t, compile_s=ref_c),
                pallas=[],
            )
            scale = float(np.abs(ref).max())
            for t in sweep:
                tiles = Tiles.auto(m, n) if t == "auto" else Tiles(*t)
                t = [tiles.block_m, tiles.block_n, tiles.block_k, tiles.num_warps, tiles.num_stages]
                out, lat, comp = run_one(
                    m, k, n, flags, kernel_impl, tiles, dtype, iters, warmup, args.seed, repeat
                )
                err = float(np.abs(out - ref).max())
                row["pallas"].append(
                    dict(
                        tiles=t,
                        auto=tiles == Tiles.auto(m, n),
                        latency=lat,
                        compile_s=comp,
                        max_abs_diff=err,
                        max_abs_ref=scale,
                    )
                )
            best = min(row["pallas"], key=lambda r: r["latency"]["median_ms"])
            row["best_tiles"] = best["tiles"]
            row["speedup_vs_xla"] = ref_t["median_ms"] / best["latency"]["median_ms"]
            payload["results"].append(row)
            tol = 0.02 * max(scale, 1.0)  # bf16 rounding of the GEMM output, not a wrong kernel
            worst = max(r["max_abs_diff"] for r in row["pallas"])
            if worst > tol:
                common.write_json(args.out, payload)
                raise BenchmarkError(
                    f"{name} B={b}: max |{kernel_impl} - xla| = {worst:.4g} > {tol:.4g}"
                )
            common.write_json(args.out, payload)
    return common.finish(args.out, payload, report)


def report(payload: dict) -> None:
    rows = []
    for r in payload["results"]:
        best = min(r["pallas"], key=lambda p: p["latency"]["median_ms"])
        rows.append(
            dict(
                gemm=r["gemm"],
                batch=r["batch"],
                mkn=f"{r['m']}x{r['k']}x{r['n']}",
                xla=r["xla"]["latency"]["median_ms"],
                pallas=best["latency"]["median_ms"],
                tiles=",".join(map(str, best["tiles"])),
                floor=r["floor_ms"],
                speedup=r["speedup_vs_xla"],
                err=max(p["max_abs_diff"] for p in r["pallas"]),
            )
        )
    print(
        common.format_table(
            rows,
            [
                ("gemm", "gemm", ""),
                ("batch", "B", "d"),
                ("mkn", "M x K x N", ""),
                ("xla", "xla ms", ".4f"),
                ("pallas", f"{payload['kernel_impl']} ms", ".4f"),
                ("tiles", "best tiles", ""),
                ("floor", "floor ms", ".4f"),
                ("speedup", "xla/pallas", ".2f"),
                ("err", "max |diff|", ".3g"),
            ],
        )
    )


if __name__ == "__main__":
    common.run_main(main)
