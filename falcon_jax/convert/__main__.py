"""Convert official / Hugging Face weights into falcon_jax checkpoints.

    # the official ESM (esm-1b safetensors) → a checkpoint holding params['esm']
    python -m falcon_jax.convert esm --esm /models/falcon/esm/model.safetensors --out /ckpt/esm_1b

    # HF Kosmos-2 (safetensors dir or file + config.json) → params['vlm'] (a vla_2d starting point)
    python -m falcon_jax.convert kosmos2 --hf /models/kosmos-2-patch14-224 --out /ckpt/kosmos2

    # an official VLA checkpoint (+ its JSON config, the esm-1b file, tokenizer, statistics)
    python -m falcon_jax.convert vla --checkpoint falcon-esm-fc-simpler-bridge/ckpts/last.pt \
        --config falcon-esm-fc-simpler-bridge/config.json --esm /models/falcon/esm/model.safetensors \
        --tokenizer /models/kosmos-2-patch14-224/sentencepiece.bpe.model \
        --statistics dataset_statistics_bridge.json --out /ckpt/falcon_bridge

The output is an orbax checkpoint in the trainer's layout (step 0: ``params/`` + ``assets/``), so
``train.py`` can start a stage from it (``init_from``) and ``eval.py --checkpoint`` can serve it.
Every conversion is strict: the key-coverage report is printed, and any missing, unmapped or
mis-shaped key aborts before anything is written.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _read_json(path: str | None):
    if not path:
        return None
    with open(path) as f:
        return json.load(f)


def write_checkpoint(out: str, params: dict, assets: dict) -> str:
    """Writes ``params`` + ``assets`` as step 0 of a trainer checkpoint under ``out`` (atomic)."""
    import jax
    import jax.numpy as jnp

    from falcon_jax.train.checkpoints import CheckpointConfig, Checkpointer
    from falcon_jax.train.step import TrainState

    if os.path.exists(out) and os.listdir(out):
        raise FileExistsError(f"--out {out!r} exists and is not empty; choose a new directory")
    state = TrainState(
        step=jnp.zeros((), jnp.int32),
        params=jax.tree_util.tree_map(jnp.asarray, params),
        opt_state={},
        ema=None,
        rng=jax.random.key_data(jax.random.PRNGKey(0)),
    )
    with Checkpointer(out, CheckpointConfig(async_save=False, max_to_keep=None)) as ckpt:
        ckpt.save(0, state, assets=assets)
    return out


def _tokenizer_asset(path: str | None) -> dict:
    if not path:
        return {}
    from falcon_jax.models.vlm.tokenizer import Kosmos2Tokenizer

    return {"tokenizer": Kosmos2Tokenizer.from_file(path).to_dict()}


def cmd_esm(args) -> dict:
    from falcon_jax.convert.common import load_tensors
    from falcon_jax.convert.esm import convert_esm_state_dict
    from falcon_jax.models.esm import ESMConfig

    config = ESMConfig.from_official_hyperparameters(_read_json(args.hyperparameters))
    params, report = convert_esm_state_dict(load_tensors(args.esm), config, source=args.esm)
    print(report.summary())
    return write_checkpoint(
        args.out, {"esm": params}, {"esm_config": config.to_dict(), "reports": [report.summary()]}
    )


def cmd_kosmos2(args) -> dict:
    from falcon_jax.convert.kosmos2 import convert_hf_state_dict, read_hf_tensors
    from falcon_jax.models.vlm import Kosmos2Config

    hf_dir = args.hf if os.path.isdir(args.hf) else os.path.dirname(args.hf)
    hf_config = _read_json(args.hf_config or os.path.join(hf_dir, "config.json"))
    config = Kosmos2Config.from_hf(hf_config)
    params, report = convert_hf_state_dict(read_hf_tensors(args.hf), config, source=args.hf)
    print(report.summary())
    assets = {
        "vlm_config": config.to_dict(),
        "reports": [report.summary()],
        **_tokenizer_asset(args.tokenizer),
    }
    return write_checkpoint(args.out, {"vlm": params}, assets)


def cmd_vla(args) -> dict:
    from falcon_jax.convert.common import load_tensors
    from falcon_jax.convert.vla import (
        calvin_statistics,
        convert_vla_state_dict,
        falcon_config_from_official,
        guess_benchmark,
        normalize_keys,
        official_inputs,
        official_statistics,
    )
    from falcon_jax.models.esm import ESMConfig
    from falcon_jax.models.vlm import Kosmos2Config
    from falcon_jax.recipe.configs_lib import to_jsonable

    official = _read_json(args.config)
    benchmark = args.benchmark or guess_benchmark(official, args.checkpoint)
    if benchmark is None:
        raise SystemExit(
            "cannot tell the benchmark from the config or path; pass --benchmark calvin|simpler|real "
            "(it decides the ESM pixel range, behaviour B1)"
        )
    tensors = normalize_keys(load_tensors(args.checkpoint))
    vlm = Kosmos2Config.from_hf(_read_json(args.hf_config)) if args.hf_config else None
    esm = (
        ESMConfig.from_official_hyperparameters(_read_json(args.esm_hyperparameters))
        if args.esm_hyperparameters
        else None
    )
    config = falcon_config_from_official(official, tensors, benchmark=benchmark, vlm=vlm, esm=esm)
    esm_tensors = load_tensors(args.esm) if args.esm else None
    params, reports = convert_vla_state_dict(
        tensors, config, esm_tensors=esm_tensors, source=args.checkpoint
    )
    for r in reports:
        print(r.summary())
    print(
        f"benchmark={benchmark}: esm_pixel_range={config.esm_pixel_range}, head={config.head.predictor}, "
        f"window={config.head.window}, chunk={config.head.chunk}, wrist={config.use_wrist}"
    )
    off = official or {}
    if args.statistics:
        stats = official_statistics(
            _read_json(args.statistics),
            norm_action=bool(off.get("norm_action", False)),
            norm_min=float(off.get("norm_min", -0.65)),
            norm_max=float(off.get("norm_max", 0.65)),
        )
    elif benchmark == "calvin":
        stats = (
            calvin_statistics(float(off.get("norm_min", -0.65)), float(off.get("norm_max", 0.65)))
            if off.get("norm_action", True)
            else {"action": {"normalization": "none"}}
        )
    else:
        stats = None
    assets = {
        "model_config": to_jsonable(config),
        "reports": [r.summary() for r in reports],
        "official_config": official or {},
        "benchmark": benchmark,
        **_tokenizer_asset(args.tokenizer),
    }
    if stats is not None:
        assets["statistics"] = {args.dataset or benchmark: stats}
        # what FalconPolicy.from_checkpoint builds its preprocessing from
        assets["inputs"] = official_inputs(
            config, assets["statistics"], text_length=args.text_length
        )
    else:
        print("no --statistics: the checkpoint gets no 'inputs' asset and cannot be served")
    return write_checkpoint(args.out, params, assets)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m falcon_jax.convert", description=__doc__.split("\n\n")[0]
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("esm", help="official esm-1b safetensors → params['esm']")
    p.add_argument("--esm", required=True)
    p.add_argument(
        "--hyperparameters", help="JSON of official constructor arguments (default: the release's)"
    )
    p.add_argument("--out", required=True)
    p = sub.add_parser("kosmos2", help="HF Kosmos2ForConditionalGeneration → params['vlm']")
    p.add_argument(
        "--hf", required=True, help="HF checkpoint dir or file (safetensors / pytorch_model.bin)"
    )
    p.add_argument("--hf_config", help="config.json (default: next to --hf)")
    p.add_argument("--tokenizer", help="sentencepiece.bpe.model to store with the checkpoint")
    p.add_argument("--out", required=True)
    p = sub.add_parser(
        "vla", help="official FALCON / Kosmos-VLA-2D checkpoint → a full falcon_jax checkpoint"
    )
    p.add_argument(
        "--checkpoint", required=True, help=".pt / .ckpt (state_dict or model_state_dict)"
    )
    for flag, text in (
        ("--config", "the experiment JSON shipped with the checkpoint"),
        ("--esm", "esm-1b safetensors, used when the checkpoint has no vggt_net tensors"),
        ("--hf_config", "Kosmos-2 config.json (default: microsoft/kosmos-2-patch14-224 sizes)"),
        ("--esm_hyperparameters", "JSON of official ESM constructor arguments (default: release)"),
        ("--tokenizer", "Kosmos-2 sentencepiece.bpe.model"),
        ("--statistics", "official dataset_statistics_*.json (SimplerEnv un-normalisation)"),
        ("--dataset", "name under which the statistics are stored (default: the benchmark)"),
    ):
        p.add_argument(flag, help=text)
    p.add_argument(
        "--benchmark",
        choices=("calvin", "simpler", "real"),
        help="default: guessed from config/path",
    )
    p.add_argument(
        "--text_length", type=int, default=64, help="prompt token budget stored in the inputs asset"
    )
    p.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    out = {"esm": cmd_esm, "kosmos2": cmd_kosmos2, "vla": cmd_vla}[args.cmd](args)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
