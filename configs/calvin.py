"""FALCON on CALVIN at full size (paper Tab. 1): LSTM head, history 16, chunk 10, side + wrist
views into the VLM, side view into the ESM (mean-pooled spatial tokens, as the official LSTM head).

    python -m falcon_jax.data.ingest calvin --task_dir /data/calvin/task_ABC_D --name calvin_abc_d --out /data/store
    python train.py --config configs/calvin.py --workdir /ckpt/falcon_calvin \
        --config.data.data_dir=/data/store \
        --config.tokenizer.path=/models/kosmos-2-patch14-224/sentencepiece.bpe.model \
        --config.esm_checkpoint=/ckpt/esm_1b_converted

Augmentation is RoboVLMs' CALVIN recipe (``AugmentConfig.calvin()``: random shifts of 10 px for
the static view and 4 px for the wrist view, edge-replicate padded), not the OXE crop + jitter.
The released CALVIN checkpoints feed the ESM 0–255 pixels (behaviour B1): the converter sets
``model.esm_pixel_range="byte"`` for them; training from scratch uses [0, 1] by default.

Everything but the head, the views, the data, the checkpoint cadence and the stage lengths is
configs/oxe.py's (read from that file, not repeated here): the full-size models and their training
precision, the checkpoints the stages start from, loss, mesh and the paper's stage recipe.
"""

import os

from ml_collections import ConfigDict

from falcon_jax.data import DataConfig
from falcon_jax.data.images import AugmentConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.recipe.configs_lib import (
    data_section,
    load_config_file,
    model_config_from,
    model_section,
    paper_stages,
)


def get_config() -> ConfigDict:
    c = load_config_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "oxe.py"))
    c.name = "falcon_calvin"
    full = model_config_from(c)
    c.model = model_section(
        full.vlm,
        full.esm,
        HeadConfig.calvin(),
        use_wrist=True,
        esm_pixel_range=full.esm_pixel_range,
    )
    c.data = data_section(
        DataConfig.full,
        data_dir="",
        datasets=["calvin_abc_d"],
        pad_history=False,
        normalization="fixed",
        fixed_bounds=(-0.65, 0.65),
        text_length=64,
        augment=AugmentConfig.calvin(),  # RandomShiftsAug: static 10 px, wrist 4 px; no crop/jitter
        num_workers=8,
    )
    c.checkpoint = dict(save_every=2000, max_to_keep=3, async_save=True)
    c.stages = paper_stages(steps=40_000, batch_size=128, warmup_steps=2000)
    return c
