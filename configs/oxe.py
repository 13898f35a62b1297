"""FALCON on Open X-Embodiment at full size (the paper's SimplerEnv recipe).

Kosmos-2 (1.66 B) + ESM (1.16 B) + FC head; one side view at 224², window 1, chunk 5.
Stages: Kosmos-VLA-2D pre-training on the OXE mix (lr 2e-5, warm-up 2.5 k steps), then FALCON
stage 1 (adapter only, lr 1e-4) and stage 2 (VLM + adapter, lr 2e-5), global batch 128, constant
schedule, AdamW — paper App. B / Tab. 7.

    python train.py --config configs/oxe.py --workdir /ckpt/falcon_oxe \
        --config.data.data_dir=/data/oxe_store \
        --config.tokenizer.path=/models/kosmos-2-patch14-224/sentencepiece.bpe.model \
        --config.esm_checkpoint=/ckpt/esm_1b_converted
    python train.py --config configs/oxe.py --workdir /tmp/plan --dry_run   # memory plan only

``kosmos2_checkpoint`` is HF Kosmos-2 converted with ``python -m falcon_jax.convert kosmos2``;
``esm_checkpoint`` is the official esm-1b converted with ``python -m falcon_jax.convert esm``
(or the checkpoints of an ``esm_pretrain`` stage). ``vla_init`` optionally starts stage 1 from an
existing Kosmos-VLA-2D checkpoint (e.g. a converted official one) instead of the vla_2d stage.
"""

from ml_collections import ConfigDict

from falcon_jax.data import DataConfig
from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.models.vlm import Kosmos2Config
from falcon_jax.recipe.configs_lib import data_section, model_section, paper_stages, run_section


def get_config() -> ConfigDict:
    c = ConfigDict()
    c.name = "falcon_oxe"
    c.seed = 0
    vlm = Kosmos2Config.full(dtype="bfloat16", remat=True)
    esm = ESMConfig.full(dtype="bfloat16", head_dtype="float32")
    head = HeadConfig.full(chunk=5)
    c.model = model_section(vlm, esm, head, use_wrist=False, esm_pixel_range="unit")
    c.tokenizer = dict(kind="kosmos2", path="")
    c.esm_checkpoint = ""
    c.kosmos2_checkpoint = ""
    c.vla_init = ""
    c.data = data_section(
        DataConfig.full,
        data_dir="",
        mix="oxe_magic_soup",
        text_length=64,
        num_workers=8,
        read_threads=8,
        skip_unlabeled=True,
    )
    run_section(
        c,
        checkpoint=dict(save_every=5000, max_to_keep=3, keep_period=50000, async_save=True),
        log_every=50,
        progress_bar=True,
        dropout=True,
        mesh=dict(fsdp=-1),
    )
    c.stages = paper_stages(steps=150_000, batch_size=128, warmup_steps=2500)
    c.run_stages = ("vla_2d", "stage1", "stage2")
    return c
