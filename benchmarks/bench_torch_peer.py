"""The official PyTorch path of one FC policy step, timed like ``bench_policy.py`` (its peer).

    python benchmarks/bench_torch_peer.py --official_src official_src --size full      # GPU
    python benchmarks/bench_torch_peer.py --official_src official_src --size full --dry_run  # floors

One step is what the official FC policy computes per call (SimplerEnv layout: one side view 224²,
window 1, RGB only): HF ``transformers`` Kosmos-2 (``Kosmos2ForConditionalGeneration`` built from a
config, random weights) encodes the image (vision tower → ``post_layernorm`` → L2 normalisation →
``image_to_text_projection``), the 64 image tokens go in after BOS and the learned action token
before EOS, the text model runs on those embeddings (its LM logits included, as the official
patched forward computes them); the official ESM class, imported from the source tree
``--official_src`` points to, runs ``inference`` on the same image (its camera and DPT depth heads
included, official quirk B12); the FC head (``FCDecoder_ESM`` written from its documented
structure: max-pool over the spatial tokens, adapter, add, MLP, tanh arm / gripper-logit heads)
turns the last aggregator layer's patch tokens and the action feature into one action chunk.

Dimensions come from the same configs as ``bench_policy.py`` (``--size full``: configs/oxe.py;
``tiny``: configs/tiny.py), weights are random and cast to ``--dtype`` (bf16), inputs are the same
observations, and each variant times ``iters`` blocking calls after ``warmup`` untimed ones, for
every ``--batches`` × ``--modes`` (``eager``, ``compile`` = ``torch.compile``, ``reduce-overhead``
= ``torch.compile(mode="reduce-overhead")``, CUDA graphs). The JSON has ``bench_policy.py``'s schema
(``latency``, ``latency_end_to_end``, ``hz``, ``samples_per_s``, ``analytic`` floor of the policy
computation, ``ratio_to_floor``, ``device_memory``) and is rewritten after every variant, so a run
stopped early keeps the variants it finished.

``--esm_module MODULE:CLASS`` (default the official ``VGGT_Camera_Replace_Depth``) is imported from
``--official_src`` (put first on ``sys.path``; the packages above the module are registered without
running their ``__init__``, which in the official tree imports the whole training head). The class
must take ``(img_size=, patch_size=, embed_dim=)`` and have the official ``inference(images,
extrinsics, intrinsics, depth, mask, camera_gt_pt=, depth_gt_pt=)`` returning ``(predictions,
aggregated_tokens_list)`` with tokens ``(B, S, 5 + patches, 2 · embed_dim)``; the CPU smoke test
passes a tiny stand-in of that interface. The project never vendors the official code: fetch
FALCON-VLA/FALCON into a git-ignored folder (docs/benchmarks.md says how).
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import os
import sys
import time
import types

# JAX only derives configs and the analytic floor here: keep it off the accelerator PyTorch times.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench_policy  # noqa: E402
import common  # noqa: E402
from common import BenchmarkError  # noqa: E402

NAME = "torch_peer"
OFFICIAL_ESM = (
    "falcon.model.policy_head.esm_utils.vggt.models.vggt_camera_replace_depth"
    ":VGGT_Camera_Replace_Depth"
)
# FCDecoder_ESM keeps aggregated_tokens_list[-1][:, :, 5:]: the camera token and 4 registers dropped.
PATCH_START = 5
MODES = ("eager", "compile", "reduce-overhead")
DINOV2_HUB = "facebookresearch/dinov2"


# ----------------------------------------------------------------------------- the ESM class


def import_class(spec: str, source_dir: str):
    """``MODULE:CLASS`` imported from ``source_dir`` (first on ``sys.path``).

    The packages above MODULE are registered as bare packages of ``source_dir`` without running
    their ``__init__`` (the official ``falcon/model/policy_head/__init__.py`` imports the training
    policy heads and their dependencies, none of which the ESM needs).
    """
    if ":" not in spec:
        raise SystemExit(f"--esm_module {spec!r}: expected MODULE:CLASS")
    module_name, class_name = spec.split(":", 1)
    source_dir = os.path.abspath(source_dir)
    if not os.path.isdir(source_dir):
        raise SystemExit(f"--official_src {source_dir}: no such directory")
    parts = module_name.split(".")
    module_file = os.path.join(source_dir, *parts) + ".py"
    if not os.path.isfile(module_file):
        raise SystemExit(f"--esm_module {spec!r}: no file {module_file} under --official_src")
    if source_dir not in sys.path:
        sys.path.insert(0, source_dir)
    for i in range(1, len(parts)):
        package = ".".join(parts[:i])
        if package not in sys.modules:
            stub = types.ModuleType(package)
            stub.__path__ = [os.path.join(source_dir, *parts[:i])]
            sys.modules[package] = stub
    module = importlib.import_module(module_name)
    if not hasattr(module, class_name):
        raise SystemExit(f"--esm_module {spec!r}: {module_file} defines no {class_name!r}")
    return getattr(module, class_name)


@contextlib.contextmanager
def offline_dinov2_hub():
    """The official aggregator builds DINOv2 and then strictly loads ``torch.hub.load(
    'facebookresearch/dinov2', ...)`` weights into it, a download. Weights here are random and the
    GPU machine has no network, so the hub call is answered with the patch embed the aggregator has
    just built (``self.patch_embed`` of the calling frame): the strict load copies it onto itself."""
    real = torch.hub.load

    def hub_load(repo, model, *args, **kwargs):
        caller = sys._getframe(1).f_locals.get("self")
        built = getattr(caller, "patch_embed", None)
        if repo != DINOV2_HUB or built is None:
            raise BenchmarkError(
                f"torch.hub.load({repo!r}, {model!r}) during ESM construction: only the "
                f"aggregator's {DINOV2_HUB} patch-embed download is answered offline"
            )
        return built

    torch.hub.load = hub_load
    try:
        yield
    finally:
        torch.hub.load = real


# ----------------------------------------------------------------------------- the model


def kosmos2_config(vlm):
    """``transformers.Kosmos2Config`` of falcon_jax's :class:`Kosmos2Config` (same dimensions;
    its dropout rates never act: the step runs in eval mode)."""
    from transformers import Kosmos2Config

    return Kosmos2Config(**vlm.to_hf())


def mlp(widths, act: type[nn.Module], last_act: type[nn.Module] | None = None) -> nn.Sequential:
    """Linear layers through ``widths`` with ``act`` between them (and ``last_act`` after)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(act())
    if last_act is not None:
        layers.append(last_act())
    return nn.Sequential(*layers)


class FCHead(nn.Module):
    """The official ``FCDecoder_ESM`` at inference (docs: falcon_official.md §3.1–3.2).

    ``action_feature`` (N, D), ``spatial_tokens`` (N, M, Ds) → arm (N, C·6) after tanh, gripper
    logits (N, C).
    """

    def __init__(self, head):
        super().__init__()
        d, ds = head.feature_dim, head.spatial_dim
        a0, a1 = head.adapter_widths
        # PCDInjector_V1: proj0 = Linear + LayerNorm; adapter = Linear, GELU, LN, Linear, GELU; proj1.
        self.adapter = nn.Sequential(
            nn.Linear(ds, a0),
            nn.LayerNorm(a0),
            nn.Linear(a0, a1),
            nn.GELU(),
            nn.LayerNorm(a1),
            nn.Linear(a1, a1),
            nn.GELU(),
            nn.Linear(a1, d),
        )
        self.mlp = mlp((d, head.fc_mlp_width or d // 2, head.hidden_size), nn.ReLU)
        trunk = (head.hidden_size, *head.mlp_head_widths)
        self.arm = mlp((*trunk, head.chunk * head.arm_dim), nn.ReLU, nn.Tanh)
        self.gripper = mlp((*trunk, head.chunk), nn.ReLU)

    def forward(self, action_feature, spatial_tokens):
        pooled = spatial_tokens.amax(dim=1)  # AdaptiveMaxPool1d(1) over the M tokens
        combined = self.mlp(action_feature + self.adapter(pooled))
        return self.arm(combined), self.gripper(combined)


class OfficialPolicyStep(nn.Module):
    """One official FC policy call: Kosmos-2 action feature + ESM spatial tokens + FC head.

    ``vlm_pixels`` (B, 3, H, W), ``esm_images`` (B, 1, 3, H, W) in [0, 1], ``text_ids`` /
    ``text_mask`` (B, L) → arm (B, 1, C, 6), gripper logits (B, 1, C, 1).
    """

    def __init__(self, kosmos, esm, head_config):
        super().__init__()
        self.kosmos, self.esm = kosmos, esm
        self.head = FCHead(head_config)
        self.action_token = nn.Parameter(torch.zeros(head_config.feature_dim))
        self.chunk, self.arm_dim = head_config.chunk, head_config.arm_dim
        self.spatial_dim = head_config.spatial_dim

    def action_feature(self, vlm_pixels, text_ids, text_mask):
        k = self.kosmos
        # RoboKosMos.model_encode_images
        hidden = k.vision_model(pixel_values=vlm_pixels)[0]
        image = nn.functional.normalize(k.vision_model.model.post_layernorm(hidden), dim=-1)
        image = k.image_to_text_projection(image)[0]  # (B, latent queries, D)
        text = k.text_model.model.embed_tokens(text_ids)
        b = text.shape[0]
        act = self.action_token.to(text.dtype).expand(b, 1, -1)
        # image tokens after BOS, the action token before EOS (BaseRoboVLM.forward_continuous)
        embeds = torch.cat([text[:, :1], image, text[:, 1:-1], act, text[:, -1:]], dim=1)
        ones = text_mask.new_ones((b, image.shape[1]))
        mask = torch.cat(
            [text_mask[:, :1], ones, text_mask[:, 1:-1], ones[:, :1], text_mask[:, -1:]], 1
        )
        out = k.text_model(
            inputs_embeds=embeds, attention_mask=mask, output_hidden_states=True, use_cache=False
        )
        return out.hidden_states[-1][:, -2]  # (B, D) at the action token

    def forward(self, vlm_pixels, esm_images, text_ids, text_mask):
        feature = self.action_feature(vlm_pixels, text_ids, text_mask)
        _, tokens = rgb_inference(self.esm, esm_images)
        spatial = tokens[-1][:, :, PATCH_START:]
        b, s = spatial.shape[:2]
        arm, gripper = self.head(feature, spatial.reshape(b * s, -1, spatial.shape[-1]))
        return arm.reshape(b, s, self.chunk, self.arm_dim), gripper.reshape(b, s, self.chunk, 1)


def rgb_inference(esm, images):
    """The official ``ESM.inference`` on RGB frames alone (no depth or camera conditioning, as the
    SimplerEnv FC policy runs it): ``images`` (B, S, 3, H, W) in [0, 1] → (predictions,
    aggregated_tokens_list)."""
    return esm.inference(
        images=images,
        extrinsics=None,
        intrinsics=None,
        depth=None,
        mask=None,
        camera_gt_pt=0.0,
        depth_gt_pt=0.0,
    )


def check_spatial_tokens(esm, mc, device, dtype) -> tuple:
    """Runs the ESM once on one frame and checks its last aggregated tokens' shape."""
    size = mc.image_size
    images = torch.zeros((1, 1, 3, size, size), device=device, dtype=dtype)
    with torch.no_grad():
        out = rgb_inference(esm, images)
    if not (isinstance(out, tuple) and len(out) == 2 and len(out[1]) > 0):
        raise BenchmarkError(
            "ESM.inference must return (predictions, aggregated_tokens_list), got "
            f"{type(out).__name__}"
        )
    shape = tuple(out[1][-1].shape)
    patches = (size // mc.esm.patch_size) ** 2
    want = (1, 1, PATCH_START + patches, mc.head.spatial_dim)
    if shape != want:
        raise BenchmarkError(
            f"ESM.inference's last aggregated tokens have shape {shape}, expected {want} "
            f"(batch, frames, {PATCH_START} special + {patches} patch tokens, head.spatial_dim)"
        )
    return shape


def build_step(esm_class, mc, device, dtype) -> OfficialPolicyStep:
    """The official policy step with random weights in ``dtype`` on ``device`` (eval mode)."""
    from transformers import Kosmos2ForConditionalGeneration

    with torch.device(device):
        kosmos = Kosmos2ForConditionalGeneration(kosmos2_config(mc.vlm))
        with offline_dinov2_hub():
            esm = esm_class(
                img_size=mc.esm.img_size, patch_size=mc.esm.patch_size, embed_dim=mc.esm.embed_dim
            )
        step = OfficialPolicyStep(kosmos, esm, mc.head)
    # .to(device) too: the official aggregator makes its ImageNet-mean buffers with
    # torch.FloatTensor, which ignores the torch.device context (CPU tensors).
    return step.to(device=device, dtype=dtype).eval()


# ----------------------------------------------------------------------------- timing


# Kosmos-2's CLIP image normalisation (the official VLM preprocessing); the ESM takes [0, 1].
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def torch_inputs(obs_np, ids_np, mask_np, device, dtype):
    """Host observations (bench_policy's: uint8 (B, H, W, 3) images) → the step's device tensors:
    CLIP-normalised (B, 3, H, W) pixels for Kosmos-2, the (B, S=1, 3, H, W) frame in [0, 1] for the
    ESM, int64 text ids / mask."""
    image = torch.from_numpy(np.ascontiguousarray(obs_np["image"])).to(device)
    unit = image.permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(CLIP_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(CLIP_STD, device=device).view(1, 3, 1, 1)
    return (
        ((unit - mean) / std).to(dtype),
        unit.unsqueeze(1).to(dtype),
        torch.from_numpy(np.asarray(ids_np, np.int64)).to(device),
        torch.from_numpy(np.asarray(mask_np, np.int64)).to(device),
    )


def synchronize(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_variant(step, mode: str, batch: int, mc, args, text_len, iters, warmup, device, dtype):
    obs_np, ids_np, mask_np = bench_policy.observations(
        mc, batch, text_len, False, False, args.seed
    )
    inputs = torch_inputs(obs_np, ids_np, mask_np, device, dtype)
    if mode == "eager":
        fn = step
    else:
        torch._dynamo.reset()  # each (mode, batch) compiles from scratch, with static shapes
        fn = torch.compile(
            step,
            mode="reduce-overhead" if mode == "reduce-overhead" else None,
            backend=args.compile_backend,
            dynamic=False,
        )
    graphs = mode == "reduce-overhead" and device.type == "cuda"

    def call(carry):
        if graphs:  # the previous call's outputs may be overwritten by this replay
            torch.compiler.cudagraph_mark_step_begin()
        return fn(*inputs)

    def call_e2e(carry):  # host observations in, host actions out
        if graphs:
            torch.compiler.cudagraph_mark_step_begin()
        arm, gripper = fn(*torch_inputs(obs_np, ids_np, mask_np, device, dtype))
        return arm.float().cpu().numpy(), gripper.float().cpu().numpy()

    block = lambda _: synchronize(device)  # noqa: E731
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    with torch.no_grad():
        t0 = time.perf_counter()
        out = call(None)
        synchronize(device)
        first_call_s = time.perf_counter() - t0
        out, times = common.time_calls(call, out, iters=iters, warmup=warmup, block=block)
        actions = {"arm": out[0].float().cpu().numpy(), "gripper": out[1].float().cpu().numpy()}
        common.check_finite(f"{mode} b{batch} actions", actions)
        host, times_e2e = common.time_calls(call_e2e, None, iters=iters, warmup=1, block=block)
        common.check_finite(f"{mode} b{batch} actions (end to end)", {"arm": host[0]})
    want = (batch, 1, mc.head.chunk, mc.head.arm_dim)
    if actions["arm"].shape != want:
        raise BenchmarkError(f"arm actions of shape {actions['arm'].shape}, expected {want}")
    result = {
        "mode": mode,
        "policy_variant": policy_variant(batch),
        **bench_policy.variant_fields(
            mc,
            model="fc",
            batch=batch,
            depth=False,
            camera=False,
            views=1,
            text_len=text_len,
            dtype=args.dtype,
        ),
        "first_call_s": first_call_s,
        **bench_policy.latency_fields(times, times_e2e, batch),
    }
    if mode != "eager":
        result["compile_s"] = first_call_s  # trace + compile + one call
        result["compile_backend"] = args.compile_backend
    result["device_memory"] = torch_device_memory(device)
    return result


def policy_variant(batch: int) -> str:
    """bench_policy.py's name of the FC RGB variant at this batch."""
    return "fc_rgb" if batch == 1 else f"fc_rgb_b{batch}"


def torch_device_memory(device) -> dict | None:
    """The CUDA caching allocator's figures in ``common.device_memory``'s keys (None off GPU);
    the peak is reset per variant."""
    if device.type != "cuda":
        return None
    return {
        "bytes_in_use": int(torch.cuda.memory_allocated(device)),
        "peak_bytes_in_use": int(torch.cuda.max_memory_allocated(device)),
        "bytes_limit": int(torch.cuda.get_device_properties(device).total_memory),
    }


def analytic(mc, batch: int, text_len: int, abstract, bytes_per_param: int) -> dict:
    """bench_policy.py's floor of the same policy call (the official extras it leaves out: the
    ESM camera / DPT heads and the LM logits)."""
    return bench_policy.policy_step_floor(
        mc,
        batch=batch,
        text_len=text_len,
        depth=False,
        camera=False,
        abstract_params=abstract,
        bytes_per_param=bytes_per_param,
    )


def parse_list(text: str, flag: str, allowed=None, cast=str) -> list:
    try:
        items = [cast(x) for x in text.split(",") if x]
    except ValueError as e:
        raise SystemExit(f"{flag} {text!r}: {e}") from None
    if not items:
        raise SystemExit(f"{flag}: empty list")
    if allowed is not None and any(x not in allowed for x in items):
        bad = [x for x in items if x not in allowed]
        raise SystemExit(f"{flag}: unknown {bad}; choose from {list(allowed)}")
    if cast is int and any(x < 1 for x in items):
        raise SystemExit(f"{flag} {text!r}: batches must be >= 1")
    return items


def print_report(payload: dict) -> None:
    env = payload["env"]
    print(
        f"\nofficial PyTorch FC policy step ({payload['size']}, {env['device_kind']}, torch "
        f"{env['torch']}, transformers {env['transformers']})"
    )
    print(
        bench_policy.variant_table(
            payload["variants"], after=[("first call s", ".1f", lambda r: r["first_call_s"])]
        )
    )


def main() -> int:
    p = common.base_parser(NAME, __doc__)
    p.add_argument(
        "--official_src",
        required=True,
        help="root of the official FALCON source tree (the folder holding falcon/)",
    )
    p.add_argument("--esm_module", default=OFFICIAL_ESM, help="MODULE:CLASS of the ESM")
    p.add_argument("--batches", default="1,8,64", help="comma list of batch sizes")
    p.add_argument("--modes", default=",".join(MODES), help=f"comma list of {list(MODES)}")
    p.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float16", "float32"))
    p.add_argument(
        "--compile_backend",
        default="inductor",
        help="torch.compile backend of the compiled modes ('eager': Dynamo tracing only)",
    )
    p.add_argument("--device", default=None, help="torch device (default cuda if available)")
    args = p.parse_args()
    batches = parse_list(args.batches, "--batches", cast=int)
    modes = parse_list(args.modes, "--modes", MODES)
    if args.compile_backend != "inductor" and "reduce-overhead" in modes:
        raise SystemExit("--modes reduce-overhead needs --compile_backend inductor (CUDA graphs)")
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    dtype = getattr(torch, args.dtype)
    iters, warmup = common.iteration_counts(args, full=(50, 5), tiny=(20, 2))
    esm_class = import_class(args.esm_module, args.official_src)

    mc = bench_policy.model_configs(args.size)["fc"]
    text_len = bench_policy.text_length(args.size)
    abstract = bench_policy.inference_param_shapes(mc, text_len, jnp.dtype(args.dtype))
    payload = {
        **common.payload_header(
            NAME, args, common.torch_environment(device), timing=(iters, warmup)
        ),
        "assumptions": common.floor_assumptions(),
        "peer": {
            "official_src": os.path.abspath(args.official_src),
            "esm_module": args.esm_module,
            "kosmos2": "transformers.Kosmos2ForConditionalGeneration (random weights)",
        },
        "variants": {},
    }
    if args.dry_run:  # the ESM class imported, floors only: nothing built or allocated
        for batch in batches:
            payload["variants"][policy_variant(batch)] = {
                "batch": batch,
                "analytic": analytic(mc, batch, text_len, abstract, dtype.itemsize),
            }
        common.write_json(args.out, payload)
        print(f"imported {esm_class.__name__}; wrote {args.out}")
        return 0
    t0 = time.perf_counter()
    step = build_step(esm_class, mc, device, dtype)
    synchronize(device)
    n_params = sum(x.numel() for x in step.parameters())
    payload["peer"].update(
        params=n_params,
        param_bytes=sum(x.numel() * x.element_size() for x in step.parameters()),
        esm_params=sum(x.numel() for x in step.esm.parameters()),
        kosmos2_params=sum(x.numel() for x in step.kosmos.parameters()),
        attention=getattr(step.kosmos.config, "_attn_implementation", None),
        init_s=time.perf_counter() - t0,
    )
    print(
        f"built the official step: {n_params:,} parameters ({args.dtype}) on {device}", flush=True
    )
    payload["peer"]["spatial_tokens"] = check_spatial_tokens(step.esm, mc, device, dtype)
    failed = {}
    for mode in modes:
        for batch in batches:
            name = f"{policy_variant(batch)}_{mode.replace('-', '_')}"
            print(f"[{name}] ...", flush=True)
            try:
                r = run_variant(step, mode, batch, mc, args, text_len, iters, warmup, device, dtype)
            except Exception as e:  # one mode failing (e.g. a compiler error) leaves the others
                failed[name] = f"{type(e).__name__}: {e}"[:2000]
                print(f"[{name}] FAILED: {failed[name]}", file=sys.stderr, flush=True)
                payload["failed"] = failed
                common.write_json(args.out, payload)
                continue
            finally:
                gc.collect()
                if device.type == "cuda":
                    torch.cuda.empty_cache()
            r["analytic"] = analytic(mc, batch, text_len, abstract, dtype.itemsize)
            r["ratio_to_floor"] = r["latency"]["median_ms"] / r["analytic"]["floor_ms"]
            r["params"] = n_params
            r["param_bytes"] = payload["peer"]["param_bytes"]
            payload["variants"][name] = r
            common.write_json(args.out, payload)  # a run stopped later keeps this variant
            print(f"[{name}] {r['latency']['median_ms']:.3f} ms", flush=True)
    if payload["variants"]:
        print_report(payload)
    print(f"\nwrote {args.out}")
    if failed:  # recorded under "failed" in the JSON; the exit status says so too
        raise BenchmarkError(f"{len(failed)} variant(s) failed: {sorted(failed)}")
    return 0


if __name__ == "__main__":
    common.run_main(main)
