"""Tiny FALCON for CPU tests: every family at a few thousand parameters, 28² images.

python train.py --config configs/tiny.py --workdir /tmp/tiny --config.data.data_dir=<store>
"""

from ml_collections import ConfigDict

from falcon_jax.data import DataConfig
from falcon_jax.models.components import VLA_2D
from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.models.vlm import Kosmos2Config
from falcon_jax.recipe.configs_lib import data_section, model_section, stage


def get_config() -> ConfigDict:
    c = ConfigDict()
    c.name = "tiny"
    c.seed = 0
    vlm = Kosmos2Config.tiny()
    esm = ESMConfig.tiny(
        embed_dim=32,
        num_heads=2,
        dino_num_heads=2,
        camera_num_heads=2,
        depth=2,
        dino_depth=1,
        camera_trunk_depth=1,
        dpt_features=8,
        dpt_out_channels=(8, 8, 16, 16),
    )
    head = HeadConfig.tiny(
        feature_dim=vlm.embed_dim,
        spatial_dim=esm.token_dim,
        chunk=3,
        hidden_size=16,
        adapter_widths=(16, 16),
        mlp_head_widths=(16, 16, 16),
    )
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
