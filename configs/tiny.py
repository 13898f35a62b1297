"""Tiny FALCON for CPU tests: every family at a few thousand parameters, 28² images.

python train.py --config configs/tiny.py --workdir /tmp/tiny --config.data.data_dir=<store>
"""

from ml_collections import ConfigDict

from falcon_jax.data import DataConfig
from falcon_jax.models.sizes import model_configs
from falcon_jax.recipe.configs_lib import data_section, falcon_stages, model_section, run_section


def get_config() -> ConfigDict:
    c = ConfigDict()
    c.name = "tiny"
    c.seed = 0
    vlm, esm, head = model_configs("tiny")
    c.model = model_section(vlm, esm, head)
    c.tokenizer = dict(kind="word", corpus=[])
    c.data = data_section(
        DataConfig.tiny,
        data_dir="data/store",
        datasets=["sim_tiny"],
        val_fraction=0.0,
    )
    run_section(
        c,
        checkpoint=dict(save_every=1000, max_to_keep=2, async_save=False),
        log_every=5,
        progress_bar=False,
    )
    tiny_steps = dict(steps=4, batch_size=4)
    c.stages = falcon_stages(
        esm_pretrain=dict(tiny_steps, lr=1e-4, component_lr=dict(esm_heads=1e-3)),
        vla_2d=dict(tiny_steps, lr=1e-3),
        stage1=dict(tiny_steps, lr=1e-3),
        stage2=dict(tiny_steps, lr=1e-3),
        esm_init=False,  # run_stages skips esm_pretrain: stage 1's ESM is freshly initialised
    )
    c.run_stages = ("vla_2d", "stage1", "stage2")
    return c
