"""FALCON train-step time, samples/s and MFU on one device, through the real trainer.

    python benchmarks/bench_train.py --size full --batch 8              # GPU: stage 2 and 1, remat on / off
    python benchmarks/bench_train.py --size full --batch auto --isolate  # largest batch that fits, per run
    python benchmarks/bench_train.py --size full --dry_run              # CPU: eval_shape, state bytes, FLOPs
    python benchmarks/bench_train.py --size tiny --quick                # CI smoke run

Each run builds the stage exactly as ``train.py`` does (``recipe.task.build_task`` +
``recipe.stages.trainer_config`` → ``build_program`` on a one-device mesh; the state comes from
``program.init_from_params`` — the trainer's path for a stage started from other weights — fed
random parameters generated on the device (``common.random_params``: the model's own initialiser
takes minutes to compile at full size and the values do not change the speed); frozen parts in the
stage's ``frozen_dtype``, the jitted step with the state donated), feeds a fixed
synthetic batch of the training-batch schema (``models.example.example_batch``) and times the
AOT-compiled step, blocking after each call.

MFU = model FLOPs per step / step time / peak, with model FLOPs from the analytic cost model of
``benchmarks/common.py`` (forward of every component, VLM and ESM included, + the backward of the
gradient path: weight and input gradients of trainable parts, input gradients through the frozen
predictor, and, in stage 1, through the frozen text decoder to the trainable action token).
``hfu`` adds the forward recomputed under rematerialisation. The peak is the device's dense bf16
data-sheet figure (``falcon_jax.train.PEAK_BF16_FLOPS``: H100 SXM 989 TFLOP/s) or ``--peak_tflops``.
XLA's ``cost_analysis()`` is recorded too but counts each ``nn.scan`` body once (24 layers → 1), so
it is not used for MFU.

Runs: ``<stage>`` (rematerialisation as in the config: ``model.vlm.remat`` and ``model.esm.remat``
on) and ``<stage>_noremat`` (both off), for ``--stages`` (default stage2, stage1).
"""

from __future__ import annotations

import os
import re
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402
import profiling  # noqa: E402
from common import BenchmarkError  # noqa: E402

from falcon_jax.models.cost import training_sample_cost  # noqa: E402
from falcon_jax.models.example import batch_spec, example_batch  # noqa: E402
from falcon_jax.nn.fused_dense import BLOCK_KERNELS  # noqa: E402
from falcon_jax.recipe.stages import trainer_config  # noqa: E402
from falcon_jax.recipe.task import build_task  # noqa: E402
from falcon_jax.train import (  # noqa: E402
    ShardingConfig,
    StageConfig,
    build_program,
    make_mesh,
    peak_flops_per_device,
)
from falcon_jax.train.metrics import compiled_flops_per_device  # noqa: E402

NAME = "train"
STAGES = ("stage2", "stage1")


def load_run_config(
    size: str, model: str, *, stage: str, batch: int, remat: bool, dropout, esm_block_kernels=None
):
    """The ml_collections config of one run (the repo's config with the run's overrides)."""
    if size == "full":
        cfg = common.load_config("oxe" if model == "fc" else "calvin")
    else:
        cfg = common.load_config("tiny")
        if model == "lstm":  # the CALVIN layout at tiny size: LSTM over 4 frames, wrist view
            cfg.model.use_wrist = True
            cfg.model.head.predictor = "lstm"
            cfg.model.head.window = 4
            cfg.model.head.chunk = 4
    if stage not in cfg.stages:
        raise SystemExit(
            f"--stages: {stage!r} is not a stage of the config (has {sorted(cfg.stages)})"
        )
    cfg.model.vlm.remat = remat
    if cfg.model.get("esm") is not None:
        cfg.model.esm.remat = remat
        if esm_block_kernels is not None:  # the frozen ESM runs forward only in stages 1 / 2
            cfg.model.esm.block_kernels = esm_block_kernels
    cfg.stages[stage].batch_size = batch
    if dropout is not None:
        cfg.loss.dropout = dropout
    return cfg


def build_run(cfg, stage: str, device):
    """(task, StageConfig, TrainProgram) of ``stage`` on a one-device mesh, as train.py builds it."""
    task = build_task(cfg, stage)
    tcfg = trainer_config(cfg, stage, cfg.stages[stage])
    stage_cfg = StageConfig.from_dict(tcfg["stage"])
    mesh = make_mesh(tcfg["mesh"], [device])
    program = build_program(
        task.init_params, task.loss_fn, stage_cfg, mesh, ShardingConfig.from_dict(tcfg["sharding"])
    )
    return task, stage_cfg, program


def abstract_batch(program, mc, batch: int, text_len: int) -> dict:
    spec = batch_spec(mc, batch, window=mc.window, text_len=text_len)
    return {
        k: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=program.batch_sharding)
        for k, s in spec.items()
    }


def state_bytes(program) -> dict:
    st = program.abstract_state
    params = list(jax.tree_util.tree_leaves(st.params))
    return {
        "params": common.tree_bytes(st.params),
        "params_float32": sum(common.tree_bytes(p) for p in params if p.dtype == jnp.float32),
        "params_bfloat16": sum(common.tree_bytes(p) for p in params if p.dtype == jnp.bfloat16),
        "opt_state": common.tree_bytes(st.opt_state),
        "ema": common.tree_bytes(st.ema) if st.ema is not None else 0,
        "total": common.tree_bytes(st),
    }


def _is_oom(e: Exception) -> bool:
    text = str(e)
    return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text


def search_batch(
    program, mc, text_len: int, start: int, max_batch: int, device, fraction: float
) -> tuple[int, list]:
    """Largest per-device batch ``start · 2^k`` (k may be negative) whose compiled memory plan fits
    ``fraction`` of the device memory. Each candidate is compiled, nothing is allocated; starting
    near the answer keeps the number of (minute-long, at full size) compilations small."""
    mem = common.device_memory(device)
    if not mem or "bytes_limit" not in mem:
        raise BenchmarkError(
            "--batch auto needs a device that reports memory_stats()['bytes_limit'] (GPU / TPU)"
        )
    limit = fraction * mem["bytes_limit"]
    tried: list = []

    def fits(b: int) -> bool:
        try:
            compiled = program.step.lower(
                program.abstract_state, abstract_batch(program, mc, b, text_len)
            ).compile()
            plan = (common.compiled_memory(compiled) or {}).get("plan_bytes")
            ok = plan is not None and plan <= limit
        except Exception as e:  # XLA may refuse to compile an oversized program
            if not _is_oom(e):
                raise
            plan, ok = None, False
        tried.append({"batch": b, "plan_bytes": plan, "fits": ok})
        shown = "?" if plan is None else f"{plan / 1e9:.2f}"
        print(
            f"  batch {b}: plan {shown} GB, {'fits' if ok else 'does not fit'} "
            f"({fraction:.0%} of {mem['bytes_limit'] / 1e9:.1f} GB)",
            flush=True,
        )
        return ok

    b = max(1, min(start, max_batch))
    if fits(b):
        while 2 * b <= max_batch and fits(2 * b):
            b *= 2
        return b, tried
    while b > 1:
        b //= 2
        if fits(b):
            return b, tried
    raise BenchmarkError(f"not even batch 1 fits in {limit / 1e9:.1f} GB")


def timed_steps(
    program,
    mc,
    batch_size: int,
    text_len: int,
    seed: int,
    iters: int,
    warmup: int,
    profile: int = 0,
    profile_dir: str = "",
):
    """Fresh state + fixed batch → (compiled step, compile s, per-step seconds, metrics of every
    step, device-timeline summary of ``profile`` further traced steps or None)."""
    params = common.random_params_on_device(
        program.abstract_state.params, program.state_shardings.params, seed
    )
    state = program.init_from_params(params, jax.random.key_data(jax.random.key(seed)))
    batch = program.global_batch(
        example_batch(mc, batch_size, seed=seed, window=mc.window, text_len=text_len)
    )
    history: list = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
        compiled, compile_s = common.compile_timed(program.step, state, batch)

        def call(carry):
            new_state, metrics = compiled(carry[0], batch)
            history.append(metrics)
            return new_state, metrics

        carry, times = common.time_calls(call, (state, None), iters=iters, warmup=warmup)
        summary = None
        if profile:
            carry, summary = profiling.profile_calls(call, carry, profile, profile_dir)
    return compiled, compile_s, times, history, summary


def run_one(name: str, args, device, iters: int, warmup: int) -> dict:
    stage, remat = (name[: -len("_noremat")], False) if name.endswith("_noremat") else (name, True)
    dropout = None if args.dropout == "config" else args.dropout == "on"
    requested = args.batch_start if args.batch == "auto" else int(args.batch)
    cfg = load_run_config(
        args.size,
        args.model,
        stage=stage,
        batch=requested,
        remat=remat,
        dropout=dropout,
        esm_block_kernels=args.esm_block_kernels,
    )
    text_len = int(args.text_len or cfg.data.text_length)
    task, stage_cfg, program = build_run(cfg, stage, device)
    mc = task.model_config
    st = cfg.stages[stage]
    groups = program.optimizer.group_sizes(program.abstract_state.params)
    result: dict = {
        "stage": stage,
        "kind": st["kind"],
        "remat": remat,
        "model": args.model,
        "window": mc.window,
        "chunk": mc.head.chunk,
        "views": 2 if mc.use_wrist else 1,
        "text_length": text_len,
        "frozen_dtype": stage_cfg.frozen_dtype,
        "dropout": bool(cfg.loss.dropout),
        "compute_dtype": {"vlm": mc.vlm.dtype, "esm": mc.esm.dtype if mc.esm else None},
        "esm_block_kernels": mc.esm.block_kernels if mc.esm else None,
        "trainable_params": int(
            sum(n for g, n in groups.items() if stage_cfg.groups[g] is not None)
        ),
        "frozen_params": int(sum(n for g, n in groups.items() if stage_cfg.groups[g] is None)),
        "state_bytes": state_bytes(program),
    }

    # Abstract trace of the step: output structure + attention audit (training: dropout on).
    simulate = jax.default_backend() == "cpu"
    with common.attention_audit(simulate_gpu=simulate, training=True) as audit:
        _, metrics_shape = jax.eval_shape(
            program.step, program.abstract_state, abstract_batch(program, mc, requested, text_len)
        )
    for key in ("loss", "grad_norm", "finite"):
        if key not in metrics_shape:
            raise BenchmarkError(
                f"{name}: the train step returns no {key!r} metric (has {sorted(metrics_shape)})"
            )
    heads = sorted({m for m in audit["modules"] if re.match(r"esm/(camera|depth|point)_head", m)})
    if heads:
        raise BenchmarkError(
            f"{name}: the {st['kind']} step traces ESM heads its loss never uses: {heads}"
        )
    result["esm_heads_traced"] = heads
    result.update(common.attention_fields(audit, simulated=simulate))

    def flops_for(b):
        costs = training_sample_cost(mc, batch=b, text_len=text_len)
        f = common.train_step_flops(costs, st, remat=remat, spatial_into_vlm=mc.spatial_into_vlm)
        f["components"] = {
            k: {"forward_flops": c.flops, "params": c.params} for k, c in costs.items()
        }
        return f

    if args.dry_run:
        result["batch"] = requested
        result["analytic"] = flops_for(requested)
        return result

    batch_size, tried = requested, None
    if args.batch == "auto":
        batch_size, tried = search_batch(
            program, mc, text_len, args.batch_start, args.max_batch, device, args.memory_fraction
        )
    while True:
        try:
            compiled, compile_s, times, history, profile = timed_steps(
                program,
                mc,
                batch_size,
                text_len,
                args.seed,
                iters,
                warmup,
                profile=args.profile,
                profile_dir=os.path.join(args.profile_dir, f"{name}_b{batch_size}"),
            )
            break
        except Exception as e:
            if args.batch == "auto" and _is_oom(e) and batch_size > 1:
                print(
                    f"  batch {batch_size} ran out of memory at run time; trying {batch_size // 2}",
                    flush=True,
                )
                common.free_memory()
                batch_size //= 2
                continue
            raise
    losses = [float(m["loss"]) for m in history]
    finite = [bool(m["finite"]) for m in history]
    if not all(finite) or not np.all(np.isfinite(losses)):
        raise BenchmarkError(
            f"{name}: non-finite loss or gradients in the timed steps: losses {losses}"
        )
    step = common.summarize(times)
    step_s = step["median_ms"] * 1e-3
    flops = flops_for(batch_size)
    peak = peak_flops_per_device(
        device, None if args.peak_tflops is None else args.peak_tflops * 1e12
    )
    result.update(
        {
            "batch": batch_size,
            "batch_search": tried,
            "compile_s": compile_s,
            "step": step,
            "samples_per_s": batch_size / step_s,
            "analytic": flops,
            "peak_flops": peak,
            "peak_source": (
                "--peak_tflops"
                if args.peak_tflops is not None
                else f"falcon_jax.train.PEAK_BF16_FLOPS[{device.device_kind!r}]"
                if peak
                else f"unknown device kind {device.device_kind!r}: pass --peak_tflops for MFU"
            ),
            "mfu": flops["model_flops"] / step_s / peak if peak else None,
            "hfu": flops["hardware_flops"] / step_s / peak if peak else None,
            "achieved_tflops": flops["model_flops"] / step_s / 1e12,
            "memory_plan": common.compiled_memory(compiled),
            "device_memory": common.device_memory(device),
            "cudnn_fmha_custom_calls": common.count_cudnn_attention(compiled),
            "xla_flops_scan_bodies_once": compiled_flops_per_device(compiled),
            "loss_first": losses[0],
            "loss_last": losses[-1],
        }
    )
    if profile is not None:
        result["profile"] = profile
    del compiled, history
    common.free_memory()
    return result


def print_report(payload: dict) -> None:
    rows = []
    for name, r in payload["runs"].items():
        a = r["analytic"]
        rows.append(
            {
                "name": name,
                "batch": r["batch"],
                "tr": r["trainable_params"] / 1e6,
                "state": common.gb(r["state_bytes"]["total"]),
                "tflop": a["model_flops"] / 1e12,
                "med": (r.get("step") or {}).get("median_ms"),
                "p90": (r.get("step") or {}).get("p90_ms"),
                "sps": r.get("samples_per_s"),
                "mfu": None if r.get("mfu") is None else 100 * r["mfu"],
                "hfu": None if r.get("hfu") is None else 100 * r["hfu"],
                "plan": common.gb((r.get("memory_plan") or {}).get("plan_bytes")),
                "peak": common.gb((r.get("device_memory") or {}).get("peak_bytes_in_use")),
                "compile": r.get("compile_s"),
            }
        )
    print(
        f"\nFALCON train step ({payload['size']}, {payload['model']} model, "
        f"{payload['env']['device_kind']}, one device)"
    )
    print(
        common.format_table(
            rows,
            [
                ("name", "run", ""),
                ("batch", "B", "d"),
                ("tr", "trained M", ".4g"),
                ("state", "state GB", ".3g"),
                ("tflop", "TFLOP/step", ".4g"),
                ("med", "median ms", ".1f"),
                ("p90", "p90 ms", ".1f"),
                ("sps", "samples/s", ".2f"),
                ("mfu", "MFU %", ".1f"),
                ("hfu", "HFU %", ".1f"),
                ("plan", "plan GB", ".3g"),
                ("peak", "peak GB", ".3g"),
                ("compile", "compile s", ".1f"),
            ],
        )
    )
    first = next(iter(payload["runs"].values()))
    if first.get("peak_flops"):
        print(f"MFU against {first['peak_flops'] / 1e12:.0f} TFLOP/s ({first['peak_source']})")
    elif not payload["dry_run"]:
        print(f"MFU not reported: {first['peak_source']}")
    print(f"\nattention backends in the train step ({first['attention_audit']}):")
    print(common.format_attention(first["attention"]))
    for name, r in payload["runs"].items():
        if r.get("profile"):
            print(profiling.format_profile(name, r["profile"]))


def main() -> int:
    p = common.base_parser(NAME, __doc__)
    p.add_argument(
        "--model",
        choices=("fc", "lstm"),
        default="fc",
        help="fc: configs/oxe.py (tiny: configs/tiny.py); "
        "lstm: configs/calvin.py (tiny: LSTM over 4 frames)",
    )
    p.add_argument("--stages", default=",".join(STAGES), help="comma list of stages")
    p.add_argument("--remat", choices=("both", "on", "off"), default="both")
    p.add_argument(
        "--batch",
        default=None,
        help="per-device batch (default 8 full, 2 tiny), or 'auto': "
        "the largest --batch_start·2^k that fits",
    )
    p.add_argument(
        "--batch_start",
        type=int,
        default=None,
        help="first candidate of --batch auto (default 8 full, 2 tiny)",
    )
    p.add_argument("--max_batch", type=int, default=256, help="upper bound of --batch auto")
    p.add_argument(
        "--memory_fraction",
        type=float,
        default=0.9,
        help="share of device memory --batch auto may plan",
    )
    p.add_argument(
        "--text_len",
        type=int,
        default=None,
        help="instruction tokens (default config.data.text_length)",
    )
    p.add_argument(
        "--dropout",
        choices=("config", "on", "off"),
        default="config",
        help="training dropout (off: every attention layer can use the fused kernel)",
    )
    p.add_argument(
        "--esm_block_kernels",
        choices=BLOCK_KERNELS,
        default=None,
        help="the ESM's transformer blocks as modules or fused GEMMs (falcon_jax.nn.fused_dense; "
        "forward-only kernels: the ESM is frozen in stages 1 / 2); default: the config's",
    )
    p.add_argument(
        "--peak_tflops",
        type=float,
        default=None,
        help="MFU denominator per device (default: device table)",
    )
    common.add_isolation_flags(p, "stage / remat setting")
    common.add_profile_flags(p, "steps per run")
    args = p.parse_args()
    if args.batch is None:
        args.batch = "8" if args.size == "full" else "2"
    if args.batch_start is None:
        args.batch_start = 8 if args.size == "full" else 2
    if args.batch != "auto" and (not args.batch.isdigit() or int(args.batch) < 1):
        raise SystemExit(f"--batch must be a positive integer or 'auto', got {args.batch!r}")
    stages = [s for s in args.stages.split(",") if s]
    remats = {"both": ("", "_noremat"), "on": ("",), "off": ("_noremat",)}[args.remat]
    names = [args.only] if args.only else [s + r for s in stages for r in remats]
    if args.isolate and not args.only:
        return common.isolated_main(
            os.path.abspath(__file__), names, args.out, "runs", print_report
        )

    iters, warmup = common.iteration_counts(args, full=(10, 2), tiny=(5, 1), quick=(2, 1))
    device = jax.local_devices()[0]
    payload = {
        **common.payload_header(
            NAME, args, common.environment(), timing=(iters, warmup), model=args.model
        ),
        "runs": {},
    }
    failed = {}
    for name in names:
        print(f"[{name}] ...", flush=True)
        t0 = time.perf_counter()
        try:
            payload["runs"][name] = run_one(name, args, device, iters, warmup)
        except jax.errors.JaxRuntimeError as e:
            if "RESOURCE_EXHAUSTED" not in str(e):
                raise
            # one run out of device memory (e.g. remat off at a batch that fits only with it)
            # must not lose the runs that fit: record it, go on, fail at the end
            failed[name] = f"out of device memory: {str(e).splitlines()[0]}"
            print(f"[{name}] {failed[name]}", flush=True)
            continue
        payload["runs"][name]["wall_s"] = time.perf_counter() - t0
        common.write_json(args.out, payload)  # what is measured survives a later crash
    if failed:
        payload["failed"] = failed
    code = common.finish(args.out, payload, print_report)
    if failed:
        print(f"failed runs: {sorted(failed)}", file=sys.stderr)
        return 1
    return code


if __name__ == "__main__":
    common.run_main(main)
