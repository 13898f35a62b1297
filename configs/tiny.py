"""Tiny FALCON for CPU tests: every family at a few thousand parameters, 28² images.

python train.py --config configs/tiny.py --workdir /tmp/tiny --config.data.data_dir=<store>
"""

from ml_collections import ConfigDict

from falcon_jax.data import DataConfig
from falcon_jax.models.components import VLA_2D
from falcon_jax.models.sizes import model_configs
from falcon_jax.recipe.configs_lib import data_section, model_section, stage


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
    c.loss = dict(arm="huber", gripper_weight=0.01, dropout=False)
    c.mesh = dict()
    c.sharding = dict()
    c.checkpoint = dict(save_every=1000, max_to_keep=2, async_save=False)
    c.log_every = 5
    c.progress_bar = False
    c.stages = dict(
        esm_pretrain=stage(
            "esm_pretrain", steps=4, batch_size=4, lr=1e-4, component_lr=dict(esm_heads=1e-3)
        ),
        vla_2d=stage("vla_2d", steps=4, batch_size=4, lr=1e-3),
        stage1=stage(
            "stage1",
            steps=4,
            batch_size=4,
            lr=1e-3,
            init_from=[
                dict(source="stage:vla_2d", components=VLA_2D),
            ],
        ),
        stage2=stage(
            "stage2",
            steps=4,
            batch_size=4,
            lr=1e-3,
            init_from=[dict(source="stage:stage1", paths=[""])],
        ),
    )
    c.run_stages = ("vla_2d", "stage1", "stage2")
    return c
