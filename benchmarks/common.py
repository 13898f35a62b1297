"""Shared pieces of the FALCON benchmarks: CLI flags, random-weight policies, timing, memory, the
JSON results (header, writing, report), an analytic cost model (FLOPs and weight bytes per
component, roofline floors, training FLOPs) and an attention audit.

Nothing here is timed by tests; ``tests/test_benchmarks.py`` runs the scripts and checks their JSON.

The cost model (FLOPs and parameters read per component, training FLOPs) is
``falcon_jax.models.cost``, shared with the trainer's MFU; this module adds the roofline floors.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import gc
import importlib.util
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)

# Roofline assumptions for the analytic floor (one H100 SXM): what dense bf16 matmuls reach in
# practice (~80 % of the 989 TFLOP/s data-sheet peak) and HBM3 bandwidth in practice (3.35 TB/s peak).
FLOOR_FLOPS = 800e12
FLOOR_BANDWIDTH = 3.0e12
# MFU denominator when the device kind is not in falcon_jax.train.PEAK_BF16_FLOPS' table.
H100_SXM_PEAK = 989e12


class BenchmarkError(RuntimeError):
    """A benchmark produced an invalid result (non-finite output, failed run, broken invariant)."""


# Re-exported for the scripts.
from falcon_jax.models.cost import (  # noqa: E402,F401
    Cost,
    falcon_forward_cost,
    param_groups,
    stage_gradient_paths,
    total,
    train_step_flops,
)

# ----------------------------------------------------------------------------- CLI / environment


def base_parser(name: str, description: str) -> argparse.ArgumentParser:
    """Flags every benchmark shares: --size, --quick, --dry_run, --iters, --warmup, --out, --seed."""
    p = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--size",
        choices=("tiny", "full"),
        default="tiny",
        help="model size: configs/tiny.py-style CPU models or the paper's full size",
    )
    p.add_argument("--quick", action="store_true", help="few iterations (CI smoke run)")
    p.add_argument(
        "--dry_run",
        action="store_true",
        help="build, jax.eval_shape and print the analytic floors; allocate no model",
    )
    p.add_argument("--iters", type=int, default=None, help="timed calls per measurement")
    p.add_argument("--warmup", type=int, default=None, help="untimed calls after compilation")
    p.add_argument(
        "--out",
        default=os.path.join(REPO, "benchmarks", "results", f"{name}.json"),
        help="JSON output path (default benchmarks/results/%(default)s)",
    )
    p.add_argument("--seed", type=int, default=0)
    return p


def iteration_counts(
    args, *, full: tuple[int, int], tiny: tuple[int, int], quick: tuple[int, int] = (3, 1)
):
    """(iters, warmup) from the flags: explicit values win, then --quick, then the size default."""
    iters, warmup = quick if args.quick else (full if args.size == "full" else tiny)
    if args.iters is not None:
        iters = args.iters
    if args.warmup is not None:
        warmup = args.warmup
    if iters < 1 or warmup < 0:
        raise ValueError(f"--iters must be >= 1 and --warmup >= 0, got {iters}, {warmup}")
    return iters, warmup


def add_profile_flags(p: argparse.ArgumentParser, traced: str) -> None:
    """``--profile N`` (also trace N ``traced``, e.g. "calls per variant", with jax.profiler) and
    ``--profile_dir`` (where the traces go)."""
    p.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="N",
        help=f"also trace N {traced} with jax.profiler and summarise the device timeline",
    )
    p.add_argument("--profile_dir", default=os.path.join(REPO, "benchmarks", "results", "traces"))


def add_isolation_flags(p: argparse.ArgumentParser, each: str) -> None:
    """``--isolate`` (run each ``each``, e.g. "variant", in its own process: see
    :func:`isolated_main`) and the hidden ``--only NAME`` each isolated child gets."""
    p.add_argument("--isolate", action="store_true", help=f"run each {each} in its own process")
    p.add_argument("--only", default=None, help=argparse.SUPPRESS)


def add_counts_flag(p: argparse.ArgumentParser, flag: str, help: str) -> None:
    """``flag`` taking one or more whole numbers (None when not given: the script's default)."""
    p.add_argument(flag, type=int, nargs="+", default=None, help=help)


def git_commit() -> dict:
    """{'commit', 'dirty'} of the checkout (``'unknown'`` where git or .git is unavailable)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=10,
        )
        if head.returncode != 0:
            return {"commit": "unknown", "dirty": None}
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "falcon_jax", "benchmarks", "configs"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return {"commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": None}


def environment() -> dict:
    """Where and with what a result was measured."""
    import flax

    dev = jax.devices()[0]
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "host": platform.node(),
        "backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "flax": flax.__version__,
        "python": platform.python_version(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        # the dropout masks' generator (JAX_DEFAULT_PRNG_IMPL=rbg changes training step time)
        "prng_impl": str(jax.config.jax_default_prng_impl),
        "argv": sys.argv[1:],
        **git_commit(),
    }


def torch_environment(device) -> dict:
    """:func:`environment` for a PyTorch measurement on ``device`` (a ``torch.device``): the same
    keys where they apply (``backend`` is ``cuda`` / ``cpu``), torch / transformers versions instead
    of jax / flax."""
    import torch
    import transformers

    cuda = device.type == "cuda"
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "host": platform.node(),
        "backend": device.type,
        "device_kind": torch.cuda.get_device_name(device)
        if cuda
        else platform.processor() or "cpu",
        "device_count": torch.cuda.device_count() if cuda else 1,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "transformers": transformers.__version__,
        "python": platform.python_version(),
        "argv": sys.argv[1:],
        **git_commit(),
    }


def load_config(name: str):
    """``configs/<name>.py``'s ``get_config()`` (an ml_collections ConfigDict)."""
    path = os.path.join(REPO, "configs", f"{name}.py")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no config file {path}")
    spec = importlib.util.spec_from_file_location(f"falcon_bench_config_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()


# ----------------------------------------------------------------------------- timing


def summarize(seconds: Sequence[float]) -> dict:
    """Per-call times → {'median_ms', 'p90_ms', 'mean_ms', 'min_ms', 'n'}."""
    if not seconds:
        raise BenchmarkError("no timed calls")
    ms = np.asarray(seconds, np.float64) * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "mean_ms": float(np.mean(ms)),
        "min_ms": float(np.min(ms)),
        "n": int(ms.size),
    }


def time_calls(
    call: Callable[[Any], Any],
    carry: Any,
    *,
    iters: int,
    warmup: int,
    block: Callable[[Any], Any] = jax.block_until_ready,
) -> tuple[Any, list[float]]:
    """Runs ``carry = call(carry)`` ``warmup + iters`` times, blocking after every call.

    Blocking per call measures latency (what a control loop sees), not pipelined throughput.
    Returns the last carry and the ``iters`` per-call wall times in seconds.
    """
    for _ in range(warmup):
        carry = call(carry)
        block(carry)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        carry = call(carry)
        block(carry)
        times.append(time.perf_counter() - t0)
    return carry, times


def compile_timed(jitted, *args) -> tuple[Any, float]:
    """AOT ``lower(*args).compile()`` → (compiled, seconds)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0


# ----------------------------------------------------------------------------- parameters


def random_params(abstract: Any, seed: jax.Array, dtype: Any = None) -> Any:
    """Pseudo-random values for a parameter tree of ShapeDtypeStructs; jit it with ``out_shardings``
    (and a traced ``seed``) to create them directly on the device.

    Speed does not depend on the values, so they come from an elementwise hash of the element index
    (``frac(sin(i·12.9898 + seed·78.233)·43758.5453)``): it compiles in seconds, where threefry per
    leaf or the model's own initialiser (every ESM head, DPT convolutions, ...) take minutes on a
    2-core CPU and long at full size. Matrices are uniform with std 1/sqrt(fan-in dim), LayerNorm /
    LayerScale scales ones, other vectors zeros: activations stay finite. ``dtype`` overrides the
    floating dtype.
    """
    from falcon_jax.train.paths import leaves_with_paths

    seed = jnp.asarray(seed, jnp.float32)
    out = []
    for i, (path, leaf) in enumerate(leaves_with_paths(abstract)):
        dt = leaf.dtype if dtype is None or not jnp.issubdtype(leaf.dtype, jnp.floating) else dtype
        if len(leaf.shape) >= 2:
            idx = jax.lax.iota(jnp.float32, math.prod(leaf.shape)).reshape(leaf.shape)
            h = jnp.sin(idx * 12.9898 + (seed + i) * 78.233) * 43758.5453
            std = 1.0 / math.sqrt(max(leaf.shape[-2], 1))
            x = (2.0 * (h - jnp.floor(h)) - 1.0) * (std * math.sqrt(3.0))
        elif path.endswith(("scale", "gamma")):
            x = jnp.ones(leaf.shape, jnp.float32)
        else:
            x = jnp.zeros(leaf.shape, jnp.float32)
        out.append(x.astype(dt))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(abstract), out)


def action_statistics(q01: Sequence[float], q99: Sequence[float]) -> dict:
    """Dataset statistics of a 7-D action space for a benchmark policy: the six arm dimensions
    un-normalised with ``bounds_q99`` between ``q01`` and ``q99``, the gripper left as it is
    (random weights: the values only matter for un-normalisation)."""
    return {
        "action": {
            "normalization": "bounds_q99",
            "q01": list(q01),
            "q99": list(q99),
            "mask": [True] * 6 + [False],
        }
    }


# Arm actions in [-1, 1], gripper in [0, 1].
UNIT_ACTION_STATS = action_statistics([-1.0] * 6 + [0.0], [1.0] * 6 + [1.0])


def policy_model(config_name: str) -> tuple[Any, int]:
    """(FalconConfig, instruction tokens) of ``configs/<config_name>.py``."""
    from falcon_jax.recipe.configs_lib import model_config_from

    cfg = load_config(config_name)
    return model_config_from(cfg), int(cfg.data.text_length)


def random_weight_policy(
    model_config: Any,
    size: str,
    text_len: int,
    seed: int,
    execution: Any,
    *,
    tokenizer: Any = None,
    stats: Mapping[str, Any] = UNIT_ACTION_STATS,
    **options,
):
    """A ``FalconPolicy`` of :func:`random_policy_params` weights with ``stats`` as its one
    dataset's statistics; ``options`` go to ``FalconPolicy`` (``unroll_scans``, ...)."""
    from falcon_jax.data.inputs import ModelInputs
    from falcon_jax.policy import FalconPolicy

    return FalconPolicy(
        model_config,
        random_policy_params(model_config, size, text_len, seed),
        tokenizer,
        ModelInputs.for_model(model_config, {"bench": stats}, text_length=text_len),
        execution,
        **options,
    )


_RANDOM_INITS: dict = {}


def random_policy_params(model_config: Any, size: str, text_len: int, seed: int) -> Any:
    """Random FALCON weights for a benchmark policy: a float32 ``init`` at tiny size; at full size
    random bf16 leaves made on the device (never materialising 3 B float32 weights)."""
    if size == "tiny":
        from falcon_jax.models.example import example_batch
        from falcon_jax.models.falcon import FALCON

        batch = example_batch(
            model_config, 1, seed=seed, window=model_config.window, text_len=text_len
        )
        key = jax.random.PRNGKey(seed)
        return jax.jit(FALCON(model_config).init)({"params": key, "dropout": key}, batch)["params"]
    from bench_policy import inference_param_shapes

    abstract = inference_param_shapes(model_config, text_len, jnp.bfloat16)
    device = jax.local_devices()[0]
    return random_params_on_device(abstract, jax.sharding.SingleDeviceSharding(device), seed)


def random_params_on_device(abstract: Any, shardings: Any, seed: int = 0, dtype: Any = None) -> Any:
    """:func:`random_params` jitted with ``out_shardings``, born on the devices; the compiled
    generator is reused for every later tree of the same shapes, dtypes and shardings."""
    leaves, treedef = jax.tree_util.tree_flatten(abstract)
    key = (
        str(treedef),
        tuple((tuple(x.shape), jnp.dtype(x.dtype).name) for x in leaves),
        str(dtype),
        str(jax.tree_util.tree_leaves(shardings)),
    )
    if key not in _RANDOM_INITS:
        _RANDOM_INITS[key] = jax.jit(
            lambda s: random_params(abstract, s, dtype), out_shardings=shardings
        )
    return _RANDOM_INITS[key](np.float32(seed))


# ----------------------------------------------------------------------------- memory


def tree_bytes(tree: Any) -> int:
    """Bytes of every array (or ShapeDtypeStruct) leaf of ``tree``."""
    return int(
        sum(
            math.prod(x.shape) * jnp.dtype(x.dtype).itemsize
            for x in jax.tree_util.tree_leaves(tree)
        )
    )


def tree_count(tree: Any) -> int:
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


def compiled_memory(compiled) -> dict | None:
    """XLA's static memory plan of a compiled call: arguments, outputs, temporaries, aliasing.

    ``plan_bytes`` = arguments + outputs + temporaries − donated (aliased) bytes: the live device
    memory of one call, parameters included. Exact on every backend (also on CPU).
    """
    try:
        ma = compiled.memory_analysis()
    except Exception:  # some backends do not implement it
        return None
    if ma is None:
        return None
    out = {
        "argument_bytes": int(ma.argument_size_in_bytes),
        "output_bytes": int(ma.output_size_in_bytes),
        "temp_bytes": int(ma.temp_size_in_bytes),
        "alias_bytes": int(ma.alias_size_in_bytes),
    }
    out["plan_bytes"] = (
        out["argument_bytes"] + out["output_bytes"] + out["temp_bytes"] - out["alias_bytes"]
    )
    return out


def device_memory(device=None) -> dict | None:
    """``device.memory_stats()`` essentials (GPU / TPU); None where the backend has none (CPU).

    ``peak_bytes_in_use`` is the process-wide peak since start-up, not per measurement.
    """
    device = device or jax.local_devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:
        return None
    if not stats:
        return None
    keys = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit")
    return {k: int(stats[k]) for k in keys if k in stats}


def free_memory() -> None:
    gc.collect()


def count_cudnn_attention(compiled) -> int:
    """Number of cuDNN fused-attention custom calls in a compiled program (0 off GPU)."""
    try:
        text = compiled.as_text()
    except Exception:
        return 0
    return len(re.findall(r"custom_call_target=\"__cudnn\$fmha", text))


# ----------------------------------------------------------------------------- results


def check_finite(name: str, tree: Any) -> None:
    """Raises BenchmarkError naming the first non-finite floating leaf of ``tree``."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        x = np.asarray(leaf)
        if np.issubdtype(x.dtype, np.floating) or x.dtype == jnp.bfloat16:
            x = x.astype(np.float32)
            if not np.all(np.isfinite(x)):
                bad = int(np.sum(~np.isfinite(x)))
                raise BenchmarkError(
                    f"{name}{jax.tree_util.keystr(path)}: {bad} non-finite values of {x.size}"
                )


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, float) and not math.isfinite(x):
        raise BenchmarkError(f"refusing to write a non-finite number ({x}) to the results")
    return x


def write_json(path: str, payload: Mapping[str, Any]) -> str:
    """Writes ``payload`` (atomically) and returns the path."""
    data = _jsonable(dict(payload))  # raises on a non-finite number before anything is written
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=False)
        f.write("\n")
    os.replace(tmp, path)
    return path


def payload_header(
    name: str, args, env: dict, *, timing: tuple[int, int] | None = None, **identity
) -> dict:
    """The keys a benchmark's JSON starts with: ``benchmark``, ``size``, the run's ``identity``
    keys (e.g. ``model``), ``quick``; with ``timing`` = (iters, warmup) also ``dry_run``,
    ``iters``, ``warmup``; then ``env`` (:func:`environment` or :func:`torch_environment`)."""
    head = {"benchmark": name, "size": args.size, **identity, "quick": args.quick}
    if timing is not None:
        head.update(dry_run=args.dry_run, iters=timing[0], warmup=timing[1])
    head["env"] = env
    return head


def floor_assumptions() -> dict:
    """The roofline's compute and bandwidth assumptions, as recorded in the policy benchmarks'
    JSON (``assumptions``)."""
    return {"flops_per_s": FLOOR_FLOPS, "bytes_per_s": FLOOR_BANDWIDTH}


def finish(out: str, payload: Mapping[str, Any], report: Callable[[dict], None]) -> int:
    """The end of a benchmark's ``main``: the JSON at ``out``, the script's report of it, the
    path; returns the exit status 0."""
    write_json(out, payload)
    report(payload)
    print(f"\nwrote {out}")
    return 0


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    """Fixed-width table. ``columns``: (key, header, format spec); missing values print as '-'."""
    cells = [[h for _, h, _ in columns]]
    for row in rows:
        line = []
        for key, _, fmt in columns:
            v = row.get(key)
            line.append("-" if v is None else format(v, fmt) if fmt else str(v))
        cells.append(line)
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]
    out = []
    for j, r in enumerate(cells):
        out.append(
            "  ".join(
                c.rjust(w) if j and i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))
            )
        )
        if j == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def gb(n: float | None) -> float | None:
    return None if n is None else n / 1e9


def run_main(main: Callable[[], int]) -> None:
    """Runs ``main`` and turns any failure into a non-zero exit with a one-line reason."""
    try:
        code = main()
    except BenchmarkError as e:
        print(f"BENCHMARK FAILED: {e}", file=sys.stderr)
        sys.exit(2)
    sys.exit(code or 0)


def drop_flag(argv: Sequence[str], flag: str) -> list:
    """``argv`` without ``flag`` and its value (``--flag v`` or ``--flag=v``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == flag:
            skip = True
        elif not a.startswith(flag + "="):
            out.append(a)
    return out


def run_isolated(
    script: str, argv: Sequence[str], names: Sequence[str], out: str, key: str
) -> dict:
    """Runs ``script argv --only <name>`` in a fresh process per name and merges their ``key``
    sections (so each measurement's device-memory peak is its own)."""
    merged: dict = {}
    base = None
    for name in names:
        part = f"{out}.{re.sub(r'[^A-Za-z0-9_.-]', '_', name)}.part"
        cmd = [sys.executable, script, *argv, "--only", name, "--out", part]
        print("isolated run:", " ".join(cmd), flush=True)
        proc = subprocess.run(cmd)
        if proc.returncode != 0:
            raise BenchmarkError(f"isolated run {name!r} failed with exit code {proc.returncode}")
        with open(part) as f:
            data = json.load(f)
        os.remove(part)
        base = base or data
        merged.update(data[key])
    assert base is not None
    base[key] = merged
    return base


def isolated_main(
    script: str, names: Sequence[str], out: str, key: str, report: Callable[[dict], None]
) -> int:
    """``--isolate``: :func:`run_isolated` over ``names`` with this process's flags (less
    ``--isolate`` / ``--out``), then the merged JSON at ``out`` and the script's report."""
    argv = drop_flag([a for a in sys.argv[1:] if a != "--isolate"], "--out")
    payload = run_isolated(script, argv, names, out, key)
    payload["env"] = dict(environment(), isolated=True)
    return finish(out, payload, report)


# ----------------------------------------------------------------------------- cost model
# The model itself (Cost, falcon_forward_cost, train_step_flops) lives in falcon_jax.models.cost.


def roofline(
    costs: Mapping[str, Cost],
    *,
    bytes_per_param: float = 2.0,
    flops_per_s: float = FLOOR_FLOPS,
    bytes_per_s: float = FLOOR_BANDWIDTH,
) -> dict:
    """Analytic floor of one call: each component takes max(FLOPs / compute, weight bytes / bandwidth).

    Returns {'flops', 'weight_bytes', 'compute_ms', 'memory_ms', 'floor_ms' (sum over components of
    the per-component maximum), 'floor_hz', 'components': {name: {..., 'bound'}}}. Activation
    traffic is ignored, so the true floor is somewhat higher.
    """
    comps = {}
    floor = 0.0
    for name, c in costs.items():
        wbytes = c.params * bytes_per_param
        tc, tm = c.flops / flops_per_s, wbytes / bytes_per_s
        floor += max(tc, tm)
        comps[name] = {
            "flops": c.flops,
            "linear_flops": c.linear,
            "attention_flops": c.attention,
            "params": c.params,
            "weight_bytes": wbytes,
            "compute_ms": 1e3 * tc,
            "memory_ms": 1e3 * tm,
            "bound": "compute" if tc >= tm else "memory",
        }
    tot = total(costs)
    return {
        "flops": tot.flops,
        "weight_bytes": tot.params * bytes_per_param,
        "compute_ms": 1e3 * tot.flops / flops_per_s,
        "memory_ms": 1e3 * tot.params * bytes_per_param / bytes_per_s,
        "floor_ms": 1e3 * floor,
        "floor_hz": 1.0 / floor if floor > 0 else None,
        "assumptions": {
            "flops_per_s": flops_per_s,
            "bytes_per_s": bytes_per_s,
            "bytes_per_param": bytes_per_param,
        },
        "components": comps,
    }


# ----------------------------------------------------------------------------- attention audit


def _cudnn_static_check(
    q, k, mask, bias, is_causal: bool, training: bool, hopper: bool = True
) -> str | None:
    """Why jax's cuDNN attention would reject these arguments (its trace-time checks), or None."""
    if jnp.dtype(q.dtype) not in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)):
        return f"dtype {jnp.dtype(q.dtype).name} (cuDNN needs bf16 / fp16)"
    tq, hd = q.shape[1], q.shape[3]
    tk = k.shape[1]
    h_max = 256 if hopper else 128
    if hd > h_max or hd % 8:
        return f"head dim {hd} (cuDNN needs <= {h_max} and a multiple of 8)"
    for name, x in (("mask", mask), ("bias", bias)):
        if x is not None:
            shape = (1,) * (4 - len(x.shape)) + tuple(x.shape)
            if shape[2] != tq or shape[3] != tk:
                return (
                    f"{name} of shape {tuple(x.shape)} is not a full (Tq={tq}, Tk={tk}) bias "
                    "(jax turns a mask into a bias and cuDNN checks its last two dims)"
                )
    if training and (mask is not None or bias is not None) and (tq % 2 or tk % 2):
        return f"training with a bias needs even sequence lengths, got Tq={tq}, Tk={tk}"
    return None


@contextlib.contextmanager
def attention_audit(*, simulate_gpu: bool = False, training: bool = False):
    """Records every attention computed while tracing inside the block.

    Yields a dict filled on exit with:
      ``calls``: one record per ``jax.nn.dot_product_attention`` call (module path, shapes, dtype,
        mask / bias / causal, requested implementation, whether it traced, the error otherwise,
        and — for cuDNN requests — the reason jax's cuDNN checks would reject it, if any);
      ``modules``: every Flax module path called (to check which parts run at all);
      ``methods``: calls of other module methods (``encode_images``, ...) with their argument shapes;
      ``explicit``: attention modules that computed attention without ``jax.nn.dot_product_attention``
        (the explicit-math path with dropout on the probabilities).

    ``simulate_gpu`` makes ``jax.default_backend()`` answer "gpu" while tracing, so that on a CPU
    host the "auto" backend choice of ``falcon_jax.nn.dot_product_attention`` is audited as it would
    be made on a GPU; the cuDNN verdict then comes from the static checks above.
    """
    import flax.linen as nn

    report: dict = {"calls": [], "modules": [], "methods": [], "explicit": []}
    stack: list[tuple[str, str]] = []
    real_dpa = jax.nn.dot_product_attention
    real_backend = jax.default_backend

    def interceptor(next_fun, args, kwargs, context):
        path = "/".join(context.module.path)
        cls = type(context.module).__name__
        if context.method_name == "__call__":
            report["modules"].append(path)
        elif context.method_name != "setup":
            shapes = [list(a.shape) for a in args if hasattr(a, "shape")]
            report["methods"].append(
                {"module": path, "class": cls, "method": context.method_name, "args": shapes}
            )
        is_attention = (
            cls in ("Attention", "MultiHeadAttention", "CrossAttentionFusion")
            and context.method_name == "__call__"
        )
        stack.append((path, cls))
        before = len(report["calls"])
        try:
            return next_fun(*args, **kwargs)
        finally:
            stack.pop()
            if is_attention and len(report["calls"]) == before:
                report["explicit"].append({"module": path, "class": cls})

    def recording_dpa(query, key, value, bias=None, mask=None, *args, **kwargs):
        impl = kwargs.get("implementation")
        rec = {
            "module": stack[-1][0] if stack else "",
            "class": stack[-1][1] if stack else "",
            "query": list(query.shape),
            "key": list(key.shape),
            "dtype": jnp.dtype(query.dtype).name,
            "mask": None if mask is None else list(mask.shape),
            "bias": None if bias is None else list(bias.shape),
            "is_causal": bool(kwargs.get("is_causal", False)),
            "implementation": impl,
        }
        if impl == "cudnn":
            rec["cudnn_rejects"] = _cudnn_static_check(
                query, key, mask, bias, rec["is_causal"], training
            )
        try:
            out = real_dpa(query, key, value, bias, mask, *args, **kwargs)
            rec["traced"] = True
            return out
        except Exception as e:
            rec["traced"] = False
            rec["error"] = f"{type(e).__name__}: {e}"[:300]
            raise
        finally:
            report["calls"].append(rec)

    jax.nn.dot_product_attention = recording_dpa
    if simulate_gpu:
        jax.default_backend = lambda: "gpu"
    try:
        with nn.intercept_methods(interceptor):
            yield report
    finally:
        jax.nn.dot_product_attention = real_dpa
        jax.default_backend = real_backend


def summarize_attention(report: Mapping[str, Any], *, simulated: bool) -> list[dict]:
    """One row per attention call site: which backend it ends up on, and why not cuDNN if not.

    On a GPU trace ``falcon_jax.nn.dot_product_attention`` tries cuDNN and falls back to XLA when
    jax rejects the call, so a cuDNN request followed by an XLA call at the same site is a fallback.
    Under ``simulated`` (CPU host) the cuDNN verdict is the static check's.
    """
    rows: list[dict] = []
    calls = list(report["calls"])
    i = 0
    while i < len(calls):
        c = calls[i]
        row = {
            "module": _collapse(c["module"]),
            "query": c["query"],
            "key": c["key"],
            "dtype": c["dtype"],
            "mask": c["mask"],
            "is_causal": c["is_causal"],
        }
        if c["implementation"] == "cudnn":
            fell_back = (
                i + 1 < len(calls)
                and calls[i + 1]["module"] == c["module"]
                and calls[i + 1]["implementation"] == "xla"
            )
            if simulated:
                reason = c.get("cudnn_rejects")
            else:
                reason = None if c.get("traced") else c.get("error", "cuDNN call failed")
            row["backend"] = "xla" if reason else "cudnn"
            row["why_not_cudnn"] = reason
            i += 2 if fell_back else 1
        else:
            row["backend"] = c["implementation"] or "xla"
            if c["dtype"] not in ("bfloat16", "float16"):
                why = f"{c['dtype']} compute (auto picks cuDNN for bf16 / fp16 only)"
            elif c["mask"] is not None or c.get("bias") is not None:
                # falcon_jax.nn.dot_product_attention sends masked / biased calls to XLA.
                what = (
                    f"mask of shape {tuple(c['mask'])}"
                    if c["mask"] is not None
                    else f"bias of shape {tuple(c['bias'])}"
                )
                why = f"{what}: padding masks go to the XLA math (cuDNN takes no boolean mask)"
            else:
                why = "implementation='xla' (asked for by the layer, or not a GPU backend)"
            row["why_not_cudnn"] = why
            i += 1
        rows.append(row)
    for e in report["explicit"]:
        rows.append(
            {
                "module": _collapse(e["module"]),
                "backend": "explicit",
                "why_not_cudnn": "dropout on the attention probabilities (explicit softmax path)",
            }
        )
    # Deduplicate identical call sites (e.g. the two views' CLIP towers).
    seen, unique = set(), []
    for r in rows:
        k = json.dumps(r, sort_keys=True)
        if k not in seen:
            seen.add(k)
            unique.append(r)
    return unique


def attention_fields(report: Mapping[str, Any], *, simulated: bool) -> dict:
    """A result's ``attention`` (:func:`summarize_attention` of an :func:`attention_audit` report)
    and ``attention_audit`` (how it was traced: simulated GPU on a CPU host, or on the backend)."""
    return {
        "attention": summarize_attention(report, simulated=simulated),
        "attention_audit": "simulated GPU trace on a CPU host (static cuDNN checks)"
        if simulated
        else f"traced on {jax.default_backend()}",
    }


def _collapse(path: str) -> str:
    """Readable component name of a module path (scan bodies share one trace)."""
    return path.replace("/attn", "").replace("/self_attn", "").replace("/x_attn", "")


def format_attention(rows: Iterable[Mapping[str, Any]]) -> str:
    rows = list(rows)
    return format_table(
        [
            dict(
                r,
                q="x".join(map(str, r.get("query") or [])) or None,
                why=r.get("why_not_cudnn") or "",
            )
            for r in rows
        ],
        [
            ("module", "attention layer", ""),
            ("q", "query (B,T,N,H)", ""),
            ("backend", "backend", ""),
            ("why", "why not cuDNN", ""),
        ],
    )


def jaxpr_callbacks(closed_jaxpr) -> list[str]:
    """Names of host-callback primitives anywhere in a (closed) jaxpr (should be empty)."""
    found: list[str] = []

    def visit(jaxpr):
        for eqn in jaxpr.eqns:
            if "callback" in eqn.primitive.name:
                found.append(eqn.primitive.name)
            for v in eqn.params.values():
                for sub in v if isinstance(v, (list, tuple)) else [v]:
                    if hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
                        visit(sub.jaxpr)
                    elif hasattr(sub, "eqns"):
                        visit(sub)

    visit(getattr(closed_jaxpr, "jaxpr", closed_jaxpr))
    return found
