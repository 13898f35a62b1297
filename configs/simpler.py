"""FALCON's SimplerEnv post-training: the OXE-pretrained Kosmos-VLA-2D, then stages 1 and 2 on
**Bridge** (WidowX, model zoo ``falcon-esm-fc-simpler-bridge``, paper Tab. 2) or **Fractal**
(Google robot / RT-1 data, ``falcon-esm-fc-simpler-gr``, Tab. 3).

    python train.py --config configs/oxe.py --workdir /ckpt/falcon_oxe --config.run_stages=vla_2d ...
    python train.py --config configs/simpler.py:bridge --workdir /ckpt/falcon_bridge \
        --config.data.data_dir=/data/oxe_store \
        --config.tokenizer.path=/models/kosmos-2-patch14-224/sentencepiece.bpe.model \
        --config.vla_init=/ckpt/falcon_oxe/vla_2d/checkpoints \
        --config.esm_checkpoint=/ckpt/esm_1b_converted
    python train.py --config configs/simpler.py:fractal ...   # the same on fractal20220817_data

Everything but the data mixture and the stage list is configs/oxe.py's (read from that file, not
repeated here): FC head, window 1, chunk 5, global batch 128, constant schedule, AdamW; stage 1
(adapter + action token) lr 1e-4 and stage 2 (VLM + adapter) lr 2e-5, 150 k iterations each —
paper App. B and Tab. 7 ("SimplerEnv Performance"). The official repository releases no training
configs; its README's model zoo says "pretrained on oxe then finetune on bridge / fractal
dataset with RGB inputs to ESM". Stage 1 starts from ``vla_init``, the Kosmos-VLA-2D pre-trained
on ``oxe_magic_soup`` (configs/oxe.py's ``vla_2d`` stage), and the ESM from ``esm_checkpoint``.
"""

import os

from ml_collections import ConfigDict

from falcon_jax.recipe.configs_lib import load_config_file

# dataset switch (``configs/simpler.py:<dataset>``) → NAMED_MIXES entry (falcon_jax/data/mixes.py)
POST_TRAINING_MIXES = {"bridge": "bridge", "fractal": "rt_1"}


def get_config(dataset: str = "") -> ConfigDict:
    if dataset not in POST_TRAINING_MIXES:
        raise ValueError(
            f"configs/simpler.py:<dataset>: expected one of {sorted(POST_TRAINING_MIXES)} "
            f"(e.g. --config configs/simpler.py:bridge), got {dataset!r}"
        )
    c = load_config_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "oxe.py"))
    c.name = f"falcon_simpler_{dataset}"
    c.data.mix = POST_TRAINING_MIXES[dataset]
    stage1 = c.stages.stage1
    # The predictor comes from the OXE pre-training (no vla_2d stage here to fall back on).
    stage1.init_from = [
        dict(entry, source="$vla_init") if entry["source"].startswith("$vla_init") else entry
        for entry in stage1.init_from
    ]
    del c.stages["vla_2d"]
    c.run_stages = ("stage1", "stage2")
    return c
