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
"""

from ml_collections import ConfigDict

from falcon_jax.data import DataConfig
from falcon_jax.data.images import AugmentConfig
from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.models.vlm import Kosmos2Config
from falcon_jax.recipe.configs_lib import data_section, model_section, paper_stages


def get_config() -> ConfigDict:
    c = ConfigDict()
    c.name = "falcon_calvin"
    c.seed = 0
    vlm = Kosmos2Config.full(dtype="bfloat16", remat=True)
    esm = ESMConfig.full(dtype="bfloat16", head_dtype="float32")
    head = HeadConfig.calvin()
    c.model = model_section(vlm, esm, head, use_wrist=True, esm_pixel_range="unit")
    c.tokenizer = dict(kind="kosmos2", path="")
    c.esm_checkpoint = ""
    c.kosmos2_checkpoint = ""
    c.vla_init = ""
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
    c.loss = dict(arm="huber", gripper_weight=0.01, dropout=True)
    c.mesh = dict(fsdp=-1)
    c.sharding = dict()
    c.checkpoint = dict(save_every=2000, max_to_keep=3, async_save=True)
    c.log_every = 50
    c.progress_bar = True
    c.stages = paper_stages(steps=40_000, batch_size=128, warmup_steps=2000)
    c.run_stages = ("vla_2d", "stage1", "stage2")
    return c
