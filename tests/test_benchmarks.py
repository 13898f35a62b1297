"""The benchmark scripts end to end on CPU (tiny models, --quick; full size as --dry_run), their
JSON, their failure modes, and the analytic cost model against XLA's own FLOP count.

The scripts run as subprocesses on one CPU device with XLA's optimisation passes reduced: these
are smoke tests of the plumbing and of the reported invariants, not speed measurements.
"""

import json
import math
import os
import pathlib
import re
import subprocess
import sys

import jax
import ml_collections
import numpy as np
import pytest
from jax_env import FAST_COMPILE, xla_flags_with_devices

REPO = pathlib.Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
sys.path.insert(0, str(BENCH))

import bench_train  # noqa: E402
import common  # noqa: E402

from falcon_jax.models.esm import ESMConfig  # noqa: E402
from falcon_jax.models.example import batch_spec  # noqa: E402
from falcon_jax.models.falcon import FALCON  # noqa: E402
from falcon_jax.models.head import HeadConfig  # noqa: E402
from falcon_jax.models.vlm.config import Kosmos2Config, Kosmos2TextConfig, Kosmos2VisionConfig  # noqa: E402
from falcon_jax.recipe.configs_lib import model_section  # noqa: E402
from falcon_jax.recipe.summary import abstract_params  # noqa: E402

POLICY_VARIANTS = {"fc_rgb", "fc_rgbd_pose", "calvin_lstm", "fc_rgb_b8", "fc_rgb_b64"}
TRAIN_RUNS = {"stage2", "stage2_noremat", "stage1", "stage1_noremat"}
# The policy's attention layers that take jax's cuDNN path on a GPU (the text model's does not: its
# padding mask); each policy variant records all of them and the text model's.
CUDNN_ATTENTION_LAYERS = (
    "esm/aggregator/patch_embed/blocks",
    "esm/aggregator/aa_layers/frame_blocks",
    "esm/aggregator/aa_layers/global_blocks",
    "vlm/vision_model/layers",
    "vlm/image_to_text_projection",
)


def run_script(
    script: str, *args: str, timeout: int = 600, expect_ok: bool = True
) -> subprocess.CompletedProcess:
    env = dict(
        os.environ,
        XLA_FLAGS=xla_flags_with_devices(1, FAST_COMPILE),
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    )
    proc = subprocess.run(
        [sys.executable, str(BENCH / script), *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if expect_ok:
        assert proc.returncode == 0, (
            f"{script} {args} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
        )
    return proc


def positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def assert_positive(d: dict, *keys: str, where: str = "") -> None:
    for k in keys:
        assert k in d, f"{where}: missing {k!r} (has {sorted(d)})"
        assert positive(d[k]), f"{where}[{k!r}] = {d[k]!r} is not a finite positive number"


def assert_timing(t: dict, where: str) -> None:
    assert_positive(t, "median_ms", "p90_ms", "mean_ms", "min_ms", "n", where=where)
    assert t["min_ms"] <= t["median_ms"] <= t["p90_ms"], (
        f"{where}: inconsistent order statistics {t}"
    )


# ----------------------------------------------------------------------------- the scripts


@pytest.mark.slow
def test_bench_policy_tiny_quick(tmp_path):
    out = tmp_path / "policy.json"
    args = "--size tiny --quick --breakdown calvin_lstm".split()
    proc = run_script("bench_policy.py", *args, "--out", str(out))
    assert "median ms" in proc.stdout and "attention backends" in proc.stdout
    data = json.loads(out.read_text())
    assert data["benchmark"] == "policy" and data["size"] == "tiny" and not data["dry_run"]
    assert set(data["variants"]) == POLICY_VARIANTS
    assert data["env"]["backend"] == "cpu" and data["env"]["device_count"] == 1
    for name, r in data["variants"].items():
        assert_timing(r["latency"], f"{name}.latency")
        assert_timing(r["latency_end_to_end"], f"{name}.latency_end_to_end")
        assert_positive(
            r,
            "hz",
            "samples_per_s",
            "ratio_to_floor",
            "compile_s",
            "init_s",
            "achieved_tflops",
            "param_bytes",
            where=name,
        )
        assert r["hz"] == pytest.approx(1e3 / r["latency"]["median_ms"])
        assert r["samples_per_s"] == pytest.approx(r["batch"] * r["hz"])
        assert_positive(
            r["analytic"], "flops", "weight_bytes", "floor_ms", "floor_hz", where=f"{name}.analytic"
        )
        assert_positive(
            r["memory_plan"], "plan_bytes", "argument_bytes", where=f"{name}.memory_plan"
        )
        # jit's plan drops the weights a call never reads; the resident estimate keeps the whole tree.
        assert r["memory_plan"]["argument_bytes"] <= r["resident_bytes"]
        assert r["resident_bytes"] > r["param_bytes"]
        assert r["checks"] == {
            "esm_heads_traced": [],
            "host_callbacks": [],
            "vlm_images_per_call": r["batch"] * r["views"],
        }, name
        modules = {a["module"] for a in r["attention"]}
        for layer in (*CUDNN_ATTENTION_LAYERS, "vlm/text_model/layers"):
            assert layer in modules, (
                f"{name}: no attention recorded for {layer} (got {sorted(modules)})"
            )
    v = data["variants"]
    bd = v["calvin_lstm"]["breakdown"]
    for part in ("vlm", "esm", "dino", "head"):
        assert_positive(bd[part], "median_ms", "floor_ms", "flops", where=f"breakdown.{part}")
    assert bd["dino_cache_saving_ms"] == pytest.approx(bd["dino"]["median_ms"] * 3 / 4)
    assert all("breakdown" not in r for n, r in v.items() if n != "calvin_lstm")
    assert (
        v["calvin_lstm"]["views"] == 2
        and v["calvin_lstm"]["window"] == 4
        and v["fc_rgb"]["window"] == 1
    )
    # Work grows with the batch; the weights read per call do not (only embedding rows looked up).
    assert v["fc_rgb_b8"]["analytic"]["flops"] == pytest.approx(
        8 * v["fc_rgb"]["analytic"]["flops"], rel=1e-9
    )
    assert (
        v["fc_rgb_b8"]["analytic"]["weight_bytes"] < 1.2 * v["fc_rgb"]["analytic"]["weight_bytes"]
    )
    assert v["fc_rgbd_pose"]["analytic"]["flops"] > v["fc_rgb"]["analytic"]["flops"]


@pytest.mark.slow
def test_bench_train_tiny_quick(tmp_path):
    out = tmp_path / "train.json"
    args = "--size tiny --quick --peak_tflops 1.0 --profile 1".split()
    proc = run_script(
        "bench_train.py", *args, "--out", str(out), "--profile_dir", str(tmp_path / "traces")
    )
    assert "MFU against 1 TFLOP/s (--peak_tflops)" in proc.stdout
    assert "profile [stage2]:" in proc.stdout
    data = json.loads(out.read_text())
    assert data["benchmark"] == "train" and set(data["runs"]) == TRAIN_RUNS
    for name, r in data["runs"].items():
        assert_timing(r["step"], f"{name}.step")
        assert_positive(
            r,
            "batch",
            "samples_per_s",
            "mfu",
            "hfu",
            "achieved_tflops",
            "peak_flops",
            "compile_s",
            "trainable_params",
            "frozen_params",
            where=name,
        )
        assert_positive(
            r["analytic"],
            "forward_flops",
            "backward_flops",
            "model_flops",
            "hardware_flops",
            where=f"{name}.analytic",
        )
        assert_positive(r["memory_plan"], "plan_bytes", where=f"{name}.memory_plan")
        assert math.isfinite(r["loss_first"]) and math.isfinite(r["loss_last"])
        step_s = r["step"]["median_ms"] * 1e-3
        assert r["mfu"] == pytest.approx(r["analytic"]["model_flops"] / step_s / 1e12)
        assert r["samples_per_s"] == pytest.approx(r["batch"] / step_s)
        assert r["remat"] == (not name.endswith("_noremat"))
        assert r["esm_heads_traced"] == []
        # one traced step, summarised from the trace jax.profiler wrote under --profile_dir
        prof = r["profile"]
        assert "error" not in prof, prof
        assert prof["kernels_per_call"] > 0 and prof["trace"].startswith(
            str(tmp_path / "traces" / name)
        )
    runs = data["runs"]
    # Rematerialisation recomputes the VLM forward: more hardware FLOPs, the same model FLOPs.
    for stage in ("stage2", "stage1"):
        a, b = runs[stage]["analytic"], runs[stage + "_noremat"]["analytic"]
        assert a["model_flops"] == b["model_flops"] and a["hardware_flops"] > b["hardware_flops"]
        assert b["hardware_flops"] == b["model_flops"]
    # Stage 1 trains the adapter (+ action token) only; stage 2 the VLM as well.
    assert runs["stage1"]["trainable_params"] < runs["stage2"]["trainable_params"]
    assert (
        runs["stage1"]["analytic"]["backward_flops"] < runs["stage2"]["analytic"]["backward_flops"]
    )
    assert runs["stage1"]["analytic"]["gradient_path"] == ["adapter", "predictor", "text_decoder"]


@pytest.mark.slow
def test_full_size_dry_runs_allocate_nothing_and_report_the_floors(tmp_path):
    out = tmp_path / "policy_full.json"
    proc = run_script("bench_policy.py", "--size", "full", "--dry_run", "--out", str(out))
    assert "floor ms" in proc.stdout
    v = json.loads(out.read_text())["variants"]
    assert set(v) == POLICY_VARIANTS and all("latency" not in r for r in v.values())
    fc = v["fc_rgb"]
    # ~1 TFLOP of matmuls and ~4.9 GB of bf16 weights per call (ESM heads and unused embedding rows excluded).
    assert 0.9e12 < fc["analytic"]["flops"] < 1.1e12
    assert 4.5e9 < fc["analytic"]["weight_bytes"] < 5.3e9
    assert 1.2 < fc["analytic"]["floor_ms"] < 2.5
    assert fc["params"] == pytest.approx(
        2.585e9, rel=0.01
    )  # 2.83 B minus the ESM camera / depth heads
    assert fc["checks"]["esm_heads_traced"] == []
    # CALVIN: the ESM re-runs on the 16-frame window every call -> an order of magnitude more work.
    assert v["calvin_lstm"]["analytic"]["flops"] > 8 * fc["analytic"]["flops"]
    by_layer = {a["module"]: a for a in fc["attention"]}
    for layer in CUDNN_ATTENTION_LAYERS:
        assert by_layer[layer]["backend"] == "cudnn", (layer, by_layer[layer])
    # The one layer jax's cuDNN path rejects (update this when the padding mask reaches cuDNN).
    text = by_layer["vlm/text_model/layers"]
    assert text["backend"] == "xla" and "mask of shape (1, 1, 1, 129)" in text["why_not_cudnn"]

    out = tmp_path / "train_full.json"
    proc = run_script(
        "bench_train.py", "--size", "full", "--dry_run", "--remat", "on", "--out", str(out)
    )
    runs = json.loads(out.read_text())["runs"]
    assert set(runs) == {"stage2", "stage1"}
    assert runs["stage2"]["trainable_params"] == pytest.approx(1.669e9, rel=0.01)
    assert runs["stage1"]["trainable_params"] == pytest.approx(4.73e6, rel=0.01)
    # Frozen parts are stored in bf16 (frozen_dtype of configs/oxe.py stages 1 and 2).
    assert (
        runs["stage1"]["frozen_dtype"] == "bfloat16"
        and runs["stage1"]["state_bytes"]["params_bfloat16"] > 5e9
    )
    explicit = {a["module"] for a in runs["stage2"]["attention"] if a["backend"] == "explicit"}
    assert explicit == {
        "vlm/text_model/layers",
        "vlm/image_to_text_projection",
    }  # dropout on the probabilities


@pytest.mark.slow
def test_bench_esm_tiny():
    proc = run_script("bench_esm.py", "--size", "tiny", "--frames", "2", "--iters", "2")
    m = re.search(r"median step ([0-9.]+) ms", proc.stdout)
    assert m and float(m.group(1)) > 0, proc.stdout


def test_bench_train_keeps_the_runs_that_fit_when_one_runs_out_of_device_memory(
    tmp_path, monkeypatch
):
    """A run that exhausts the device (remat off at a batch that fits only with it) is recorded
    by name; the runs before it stay in the JSON and the exit status says it failed."""
    real = bench_train.run_one

    def run_one(name, *args):
        if name.endswith("_noremat"):
            raise jax.errors.JaxRuntimeError(
                "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 190.13GiB\ndetails"
            )
        return real(name, *args)

    monkeypatch.setattr(bench_train, "run_one", run_one)
    out = tmp_path / "train.json"
    argv = ["bench_train.py", "--size", "tiny", "--quick", "--stages", "stage1", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    assert bench_train.main() == 1
    data = json.loads(out.read_text())
    assert list(data["runs"]) == ["stage1"] and data["runs"]["stage1"]["step"]["n"] == 2
    assert data["failed"] == {
        "stage1_noremat": "out of device memory: RESOURCE_EXHAUSTED: Out of memory while trying "
        "to allocate 190.13GiB"
    }


@pytest.mark.slow
def test_bench_kernels_tiny_quick(tmp_path):
    out = tmp_path / "kernels.json"
    proc = run_script("bench_kernels.py", "--size", "tiny", "--quick", "--out", str(out))
    assert "xla/pallas" in proc.stdout
    data = json.loads(out.read_text())
    assert data["benchmark"] == "kernels" and data["kernel_impl"] == "interpret"
    assert data["repeat"] == 2  # two GEMMs with their own operands per timed call
    rows = {(r["gemm"], r["batch"]): r for r in data["results"]}
    # The tiny ESM: C = 64, MLP 256, 21 tokens; the four GEMMs of a block.
    assert {(g, r["m"], r["k"], r["n"]) for (g, _), r in rows.items()} == {
        ("norm_qkv", 21, 64, 192),
        ("proj_residual", 21, 64, 64),
        ("norm_fc1_gelu", 21, 64, 256),
        ("fc2_residual", 21, 256, 64),
    }
    for (gemm, _), r in rows.items():
        assert_timing(r["xla"]["latency"], f"{gemm}.xla")
        (kernel,) = r["pallas"]  # the interpreter runs the default (Tiles.auto) only
        # M = 21 rows: no tile fills 128 programs, so auto picks the smallest 16 x 64 tile
        assert kernel["tiles"] == [16, 64, 64, 4, 3] and kernel["auto"]
        assert_timing(kernel["latency"], f"{gemm}.interpret")
        # bf16 operands in both; the kernel's bias / GELU in float32 against XLA's same math
        assert kernel["max_abs_diff"] <= 0.02 * max(kernel["max_abs_ref"], 1.0)


def test_bench_quantized_on_the_fixtures(tmp_path, fixtures_dir):
    out = tmp_path / "quantized.json"
    proc = run_script(
        "bench_quantized.py", "--fixtures", str(fixtures_dir), "--cases", "rgb", "--out", str(out)
    )
    assert "Δ arm vs bf16" in proc.stdout
    data = json.loads(out.read_text())
    rows = {(r["weights"], r["case"]): r for r in data["results"]}
    assert set(rows) == {("bfloat16", "rgb"), ("float8_e4m3fn", "rgb")}
    bf16, fp8 = rows[("bfloat16", "rgb")], rows[("float8_e4m3fn", "rgb")]
    assert bf16["arm_vs_bfloat16"] == 0.0  # bf16 against itself
    # FP8 kernels cost more than bf16 rounding, and both stay far below the actions' scale.
    assert 0 < bf16["arm_vs_float32"] < fp8["arm_vs_float32"] < 0.2 * fp8["arm_scale"]
    assert 0 <= fp8["gripper_flips_vs_float32"] <= 1


def test_bench_rollouts_quick(tmp_path):
    """The closed loop eval.py runs (demo policy + MJX + rendering), timed, with its invariants."""
    out = tmp_path / "rollouts.json"
    proc = run_script("bench_rollouts.py", "--quick", "--runs", "policy", "--out", str(out))
    assert "env-steps/s" in proc.stdout
    (r,) = json.loads(out.read_text())["runs"]
    assert r["run"] == "policy" and r["batch"] == 2 and r["policy_calls"] == 1
    assert r["control_steps"] == 4  # one call executes the demo model's whole chunk
    assert_positive(r, "env_steps_per_s", "seconds", "first_call_s", where="policy")
    assert r["env_steps_per_s"] == pytest.approx(r["batch"] * r["control_steps"] / r["seconds"])
    assert 0.0 <= r["success_rate"] <= 1.0


@pytest.mark.slow
def test_bench_rollouts_trained_checkpoint(tmp_path):
    """--checkpoint: the policy run loads what eval.py loads (a stage's checkpoints/ directory),
    renders at that model's resolution (28² for the micro model, not the demo's 56²) and executes
    its chunk; a resolution the model does not read, and a missing directory, are named errors."""
    from model_helpers import micro_config, write_micro_checkpoint
    from test_policy import STATS

    mc = micro_config()
    ckpt = write_micro_checkpoint(
        tmp_path / "ckpt", mc, instructions=["pick up the red block"], stats=STATS
    )
    out = tmp_path / "rollouts.json"
    run_script(
        "bench_rollouts.py",
        "--quick",
        "--runs",
        "policy",
        "--checkpoint",
        str(ckpt),
        "--out",
        str(out),
    )
    data = json.loads(out.read_text())
    assert data["checkpoint"] == os.path.abspath(ckpt) and data["complete"] is True
    assert data["resolution"] == mc.image_size == 28
    (r,) = data["runs"]
    assert r["run"] == "policy" and r["control_steps"] == mc.head.chunk
    assert_positive(r, "env_steps_per_s", "seconds", "first_call_s", where="policy")
    proc = run_script(
        "bench_rollouts.py",
        "--quick",
        "--checkpoint",
        str(ckpt),
        "--resolution",
        "56",
        expect_ok=False,
    )
    assert "--resolution 56: the checkpoint's policy reads 28² images" in proc.stderr
    missing = tmp_path / "nope"
    proc = run_script("bench_rollouts.py", "--quick", "--checkpoint", str(missing), expect_ok=False)
    assert f"--checkpoint {missing}: no such directory" in proc.stderr


@pytest.mark.slow
def test_bench_serve_quick(tmp_path):
    """The policy server on loopback (tiny policy): in-process vs round-trip latency and throughput
    for 1 and 2 clients, with the invariants of its JSON."""
    out = tmp_path / "serve.json"
    proc = run_script("bench_serve.py", "--quick", "--max_batch", "2", "--out", str(out))
    assert "requests/s" in proc.stdout
    data = json.loads(out.read_text())
    assert data["benchmark"] == "serve" and data["size"] == "tiny" and data["quick"]
    assert data["complete"] is True  # the partial files written on the way say False
    assert data["env"]["backend"] == "cpu"
    assert data["server"]["buckets"] == [1, 2] and data["server"]["max_batch"] == 2
    assert_timing(data["in_process"]["latency"], "in_process.latency")
    loop = data["loopback"]
    assert_timing(loop["latency"], "loopback.latency")
    assert_timing(loop["server_infer"], "loopback.server_infer")
    assert loop["overhead_ms"] == pytest.approx(
        loop["latency"]["median_ms"] - data["in_process"]["latency"]["median_ms"]
    )
    # a round trip contains the server's own policy call
    assert loop["latency"]["median_ms"] >= loop["server_infer"]["median_ms"]
    assert [r["clients"] for r in data["throughput"]] == [1, 2]
    for r in data["throughput"]:
        where = f"throughput[{r['clients']}]"
        assert_timing(r["latency"], where)
        assert r["requests"] == r["clients"] * 5  # --quick: 5 timed requests per client
        assert r["requests_per_s"] == pytest.approx(r["requests"] / r["seconds"])
        assert 1.0 <= r["mean_batch"] <= r["clients"], where
    assert data["throughput"][0]["mean_batch"] == 1.0  # one client never shares a call


# A stand-in of the official ESM class's interface (VGGT_Camera_Replace_Depth: the constructor's
# img_size / patch_size / embed_dim, forward, and inference returning (predictions, aggregated tokens
# (B, S, 5 + patches, 2 * embed_dim))) for the PyTorch peer; it logs what each inference call gets.
STAND_IN_ESM = """
import json, os
import torch
from torch import nn

LOG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "esm_calls.jsonl")


class TinyESM(nn.Module):
    def __init__(self, img_size=518, patch_size=14, embed_dim=1024):
        super().__init__()
        self.patch_embed = nn.Conv2d(3, embed_dim, patch_size, patch_size)
        self.special_tokens = nn.Parameter(torch.zeros(1, 5, embed_dim))
        self.frame_block = nn.Linear(embed_dim, embed_dim)
        self.global_block = nn.Linear(embed_dim, embed_dim)

    def forward(self, images, extrinsics=None, intrinsics=None, depth=None, mask=None,
                query_points=None):
        return self.inference(images, extrinsics, intrinsics, depth, mask, 0.0, 0.0)[0]

    def inference(self, images, extrinsics=None, intrinsics=None, depth=None, mask=None,
                  query_points=None, camera_gt_pt=None, depth_gt_pt=None):
        with open(LOG, "a") as f:
            f.write(json.dumps({"shape": list(images.shape), "min": float(images.min()),
                                "max": float(images.max()), "camera_gt_pt": camera_gt_pt,
                                "depth_gt_pt": depth_gt_pt, "depth": depth is not None}) + "\\n")
        b, s = images.shape[:2]
        x = self.patch_embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)
        x = torch.cat([self.special_tokens.expand(x.shape[0], -1, -1), x], 1)
        frame = self.frame_block(x)
        tokens = torch.cat([frame, self.global_block(frame)], -1).reshape(b, s, x.shape[1], -1)
        return {"pose_enc": tokens[:, :, 0, :9]}, [tokens]
"""


@pytest.mark.slow
def test_bench_torch_peer_tiny_with_a_stand_in_esm(tmp_path):
    """The PyTorch peer end to end on CPU against a stand-in ESM module: bench_policy's JSON schema,
    positive timings, and the ESM called as the official FC head calls it."""
    (tmp_path / "tiny_esm.py").write_text(STAND_IN_ESM)
    out = tmp_path / "peer.json"
    common_args = ("--official_src", str(tmp_path), "--size", "tiny", "--out", str(out))
    proc = run_script(
        "bench_torch_peer.py",
        *common_args,
        "--esm_module",
        "tiny_esm:TinyESM",
        "--batches",
        "1,2",
        "--modes",
        "eager,compile",
        "--compile_backend",
        "eager",
        "--iters",
        "1",
        "--warmup",
        "0",
    )
    assert "official PyTorch FC policy step" in proc.stdout
    data = json.loads(out.read_text())
    assert data["benchmark"] == "torch_peer" and data["size"] == "tiny" and not data["dry_run"]
    assert data["env"]["backend"] == "cpu" and data["env"]["torch"]
    assert data["peer"]["esm_module"] == "tiny_esm:TinyESM"
    assert data["peer"]["spatial_tokens"] == [1, 1, 5 + 4, 64]  # 28² / 14² patches, 2 x 32 wide
    assert set(data["variants"]) == {
        "fc_rgb_eager",
        "fc_rgb_b2_eager",
        "fc_rgb_compile",
        "fc_rgb_b2_compile",
    }
    for name, r in data["variants"].items():
        assert_timing(r["latency"], f"{name}.latency")
        assert_timing(r["latency_end_to_end"], f"{name}.latency_end_to_end")
        assert r["latency"]["n"] == 1
        assert_positive(
            r, "hz", "samples_per_s", "ratio_to_floor", "first_call_s", "params", where=name
        )
        assert r["hz"] == pytest.approx(1e3 / r["latency"]["median_ms"])
        assert r["samples_per_s"] == pytest.approx(r["batch"] * r["hz"])
        assert r["ratio_to_floor"] == pytest.approx(
            r["latency"]["median_ms"] / r["analytic"]["floor_ms"]
        )
        assert_positive(r["analytic"], "flops", "weight_bytes", "floor_ms", where=name)
        assert r["policy_variant"] == ("fc_rgb" if r["batch"] == 1 else "fc_rgb_b2")
        assert r["window"] == 1 and r["views"] == 1 and r["dtype"] == "bfloat16"
        assert ("compile_s" in r) == (r["mode"] == "compile"), name
    v = data["variants"]
    assert v["fc_rgb_b2_eager"]["analytic"]["flops"] == pytest.approx(
        2 * v["fc_rgb_eager"]["analytic"]["flops"], rel=1e-9
    )
    # The ESM got the official FC head's call: one [0, 1] frame per sample, RGB only.
    calls = [json.loads(line) for line in (tmp_path / "esm_calls.jsonl").read_text().splitlines()]
    assert {tuple(c["shape"]) for c in calls} == {(1, 1, 3, 28, 28), (2, 1, 3, 28, 28)}
    assert all(c["camera_gt_pt"] == 0.0 and c["depth_gt_pt"] == 0.0 for c in calls)
    assert not any(c["depth"] for c in calls)
    assert all(0.0 <= c["min"] <= c["max"] <= 1.0 for c in calls)

    proc = run_script(
        "bench_torch_peer.py", *common_args, "--esm_module", "tiny_esm:Nope", expect_ok=False
    )
    assert proc.returncode != 0 and "defines no 'Nope'" in proc.stderr
    proc = run_script("bench_torch_peer.py", *common_args, "--modes", "eager,jit", expect_ok=False)
    assert proc.returncode != 0 and "--modes: unknown ['jit']" in proc.stderr


def test_bench_data_quick(tmp_path):
    out = tmp_path / "data.json"
    run_script("bench_data.py", "--quick", "--json", str(out))
    data = json.loads(out.read_text())
    assert data["rows"]
    for row in data["rows"]:
        assert_positive(
            row,
            "samples_per_s",
            "frames_per_s",
            "samples_per_cpu_s",
            where=f"{row['store']}/{row['window']}",
        )


def test_bad_arguments_and_failures_exit_non_zero(tmp_path):
    proc = run_script("bench_policy.py", "--variants", "fc_rgb,nope", "--dry_run", expect_ok=False)
    assert proc.returncode != 0 and "unknown ['nope']" in proc.stderr
    proc = run_script("bench_train.py", "--batch", "0", "--dry_run", expect_ok=False)
    assert proc.returncode != 0 and "--batch must be a positive integer or 'auto'" in proc.stderr
    proc = run_script("bench_rollouts.py", "--runs", "policy,nope", expect_ok=False)
    assert proc.returncode != 0 and "--runs: unknown ['nope']" in proc.stderr
    proc = run_script(
        "bench_rollouts.py", "--runs", "policy", "--resolution", "70", expect_ok=False
    )
    assert (
        proc.returncode != 0 and "--resolution 70: the tiny policy reads 56² images" in proc.stderr
    )
    proc = run_script("bench_rollouts.py", "--size", "full", "--quick", expect_ok=False)
    assert proc.returncode != 0 and "--quick: the smoke run uses the tiny policy" in proc.stderr
    proc = run_script(
        "bench_rollouts.py", "--size", "full", "--checkpoint", str(tmp_path), expect_ok=False
    )
    assert "--checkpoint: the checkpoint's model sets the size; drop --size full" in proc.stderr

    def fails():
        common.check_finite("actions", {"arm": np.array([0.0, np.nan])})

    with pytest.raises(SystemExit) as e:
        common.run_main(fails)
    assert e.value.code == 2
    with pytest.raises(common.BenchmarkError, match=r"actions\['arm'\]: 1 non-finite values of 2"):
        fails()
    with pytest.raises(common.BenchmarkError, match="non-finite number"):
        common.write_json(str(tmp_path / "r.json"), {"hz": float("inf")})
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- the cost model


def one_layer_config(*, lstm: bool = False, remat: bool = False):
    """Every stack at one layer (XLA's cost analysis counts an nn.scan body once: exact at length 1)
    and widths large enough that matmuls dominate, as at full size."""
    w = 256
    vlm = Kosmos2Config(
        vision=Kosmos2VisionConfig(
            width=w, layers=1, heads=4, mlp_dim=4 * w, image_size=56, patch_size=14
        ),
        text=Kosmos2TextConfig(
            vocab_size=500,
            width=w,
            layers=1,
            heads=4,
            ffn_dim=4 * w,
            dropout=0.0,
            attention_dropout=0.0,
        ),
        latent_query_num=8,
        remat=remat,
    )
    one_layer = dict(depth=1, dino_depth=1, camera_trunk_depth=1, dpt_layers=(0, 0, 0, 0))
    esm = ESMConfig.tiny(img_size=56, embed_dim=w // 2, **one_layer)  # the fixture's 4 heads
    head = HeadConfig.tiny(
        feature_dim=w,
        spatial_dim=w,
        chunk=3,
        hidden_size=64,
        predictor="lstm" if lstm else "mlp",
        window=3 if lstm else 1,
    )
    return vlm, esm, head, dict(use_wrist=lstm)


@pytest.mark.parametrize("lstm", [False, True])
def test_forward_cost_model_matches_xla(lstm):
    from falcon_jax.models.falcon import FalconConfig

    vlm, esm, head, opts = one_layer_config(lstm=lstm)
    mc = FalconConfig(vlm=vlm, esm=esm, head=head, **opts)
    b, length = 2, 16
    params = abstract_params(mc)
    model = FALCON(mc)
    forward = jax.jit(lambda p, x: model.apply({"params": p}, x)["arm"])
    lowered = forward.lower(params, batch_spec(mc, b, text_len=length))
    xla = lowered.cost_analysis()["flops"]
    costs = common.falcon_forward_cost(
        mc, batch=b, window=mc.window, text_len=length, abstract_params=params
    )
    # The model leaves out LayerNorms, activations and softmax: a few percent below XLA, never above.
    assert 0.92 < common.total(costs).flops / xla < 1.0


@pytest.mark.parametrize("stage,remat", [("stage2", False), ("stage1", False), ("stage2", True)])
def test_train_step_flops_match_xla(stage, remat):
    """Backward accounting (weight vs input gradients, stage 1's path through the frozen text
    decoder, rematerialised recompute) against XLA's count of the real trainer's step."""
    vlm, esm, head, opts = one_layer_config(remat=remat)
    cfg = common.load_config("tiny")
    cfg.model = ml_collections.ConfigDict(model_section(vlm, esm, head, **opts))
    task, _, program = bench_train.build_run(cfg, stage, jax.devices()[0])
    b, length = 4, 16
    batch = bench_train.abstract_batch(program, task.model_config, b, length)
    lowered = program.step.lower(program.abstract_state, batch)
    xla = lowered.cost_analysis()["flops"]
    costs = common.falcon_forward_cost(task.model_config, batch=b, window=1, text_len=length)
    flops = common.train_step_flops(costs, stage, remat=remat)
    assert 0.92 < flops["hardware_flops"] / xla < 1.0
    if not remat:
        assert flops["hardware_flops"] == flops["model_flops"]


def test_batch_search_doubles_and_halves_to_the_largest_fitting_batch(monkeypatch):
    """--batch auto: compiled memory plans (here: 1 GB + 0.5 GB per sample) against 90 % of the limit."""
    from falcon_jax.models.falcon import FalconConfig

    vlm, esm, head, opts = one_layer_config()
    mc = FalconConfig(vlm=vlm, esm=esm, head=head, **opts)
    compiled_batches = []

    class Plan:
        def __init__(self, b):
            self.argument_size_in_bytes, self.output_size_in_bytes = int(1e9), 0
            self.temp_size_in_bytes, self.alias_size_in_bytes = int(0.5e9 * b), 0

    class Lowered:
        def __init__(self, b):
            self.b = b

        def compile(self):
            compiled_batches.append(self.b)
            if self.b >= 64:
                raise RuntimeError("RESOURCE_EXHAUSTED: XLA refuses to build this program")
            return type("Compiled", (), {"memory_analysis": lambda _: Plan(self.b)})()

    step = type(
        "Step",
        (),
        {"lower": staticmethod(lambda state, batch: Lowered(batch["image_primary"].shape[0]))},
    )
    program = type("Program", (), {"step": step, "abstract_state": None, "batch_sharding": None})
    monkeypatch.setattr(common, "device_memory", lambda device=None: {"bytes_limit": int(10e9)})
    # 90 % of 10 GB = 9 GB: batch 16 (9 GB) fits, 32 does not.
    assert bench_train.search_batch(program, mc, 16, 2, 256, None, 0.9)[0] == 16
    assert compiled_batches == [2, 4, 8, 16, 32]
    compiled_batches.clear()
    best, tried = bench_train.search_batch(program, mc, 16, 64, 256, None, 0.9)
    assert best == 16 and compiled_batches == [64, 32, 16]
    assert [t["fits"] for t in tried] == [False, False, True] and tried[0]["plan_bytes"] is None
    monkeypatch.setattr(common, "device_memory", lambda device=None: {"bytes_limit": int(1e9)})
    with pytest.raises(common.BenchmarkError, match="not even batch 1 fits"):
        bench_train.search_batch(program, mc, 16, 4, 256, None, 0.9)
    monkeypatch.setattr(common, "device_memory", lambda device=None: None)
    with pytest.raises(common.BenchmarkError, match="--batch auto needs a device"):
        bench_train.search_batch(program, mc, 16, 4, 256, None, 0.9)


def test_isolated_children_get_the_parent_flags_without_its_output():
    argv = [
        "--size",
        "full",
        "--out",
        "a.json",
        "--iters",
        "3",
        "--out=b.json",
        "--breakdown",
        "fc_rgb",
    ]
    assert common.drop_flag(argv, "--out") == [
        "--size",
        "full",
        "--iters",
        "3",
        "--breakdown",
        "fc_rgb",
    ]


def test_trainer_gets_the_analytic_model_flops_of_each_stage():
    """train.py's MFU uses the cost model (XLA counts one layer per scanned stack), per global batch."""
    from falcon_jax.models.cost import falcon_forward_cost as forward_cost
    from falcon_jax.models.cost import train_step_flops
    from falcon_jax.recipe.stages import trainer_config
    from falcon_jax.recipe.task import build_task

    cfg = common.load_config("tiny")
    for name, stage in cfg.stages.items():
        mc = build_task(cfg, name).model_config
        train = trainer_config(cfg, name, stage, mc)["train"]
        if stage["kind"] not in ("stage1", "stage2", "vla_2d"):
            assert "model_flops_per_step" not in train, name
            continue
        costs = forward_cost(
            mc, batch=stage["batch_size"], window=mc.window, text_len=cfg.data.text_length
        )
        expected = train_step_flops(costs, stage["kind"], remat=False)["model_flops"]
        assert train["model_flops_per_step"] == pytest.approx(expected), name
        # Twice the batch, twice the FLOPs (nothing per-step is batch independent).
        double = dict(stage, batch_size=2 * stage["batch_size"])
        assert trainer_config(cfg, name, double, mc)["train"][
            "model_flops_per_step"
        ] == pytest.approx(2 * expected)
