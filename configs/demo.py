"""The embedded demo: simulated tabletop demonstrations → tiny FALCON → closed-loop evaluation, on a
2-core CPU in minutes (the README's first command: ``make demo``).

Pipeline (``python train.py --config configs/demo.py --workdir runs/demo``):

1. ``prepare``: the scripted experts of the MJX suite collect demonstrations of a few easy tasks
   (side RGB-D + wrist camera, 56² images), written as RLDS and converted into the store under
   ``data/`` (cached; re-runs reuse it).
2. ``esm_pretrain``: a tiny ESM learns depth and camera pose with the VGGT losses and stochastic
   depth / pose conditioning (the simulator gives exact depth and cameras).
3. ``vla_2d``: the tiny Kosmos-VLA-2D (VLM + action token + MLP head) learns the tasks.
4. ``stage1`` (adapter only) and ``stage2`` (VLM + adapter): FALCON on top of the 2D model and ESM.
5. ``eval``: FALCON against a no-op and a random policy in the same closed loop; prints the table,
   writes runs/demo/eval/{results.md, results.json, success.png, videos/} (a captioned success and
   failure of every task). A rerun reuses this evaluation while the stage-2 checkpoint and the
   ``eval`` settings are unchanged (``--config.eval.force=true`` evaluates again).
"""

from ml_collections import ConfigDict

from falcon_jax.data import DataConfig
from falcon_jax.models.sizes import model_configs
from falcon_jax.recipe.configs_lib import data_section, falcon_stages, model_section, run_section

TASKS = ("lift", "light_on", "open_drawer")


def get_config() -> ConfigDict:
    c = ConfigDict()
    c.name = "demo"
    c.seed = 0
    vlm, esm, head = model_configs("demo")
    resolution = vlm.image_size  # of the collected demonstrations and the evaluation too
    c.model = model_section(vlm, esm, head, esm_depth=True, esm_camera=True)
    c.tokenizer = dict(kind="word", corpus=[])
    c.prepare = dict(
        name="falcon_sim_demo",
        tasks=list(TASKS),
        episodes=40,
        resolution=resolution,
        seed=0,
        variations=["default"],
        rlds_dir="data/sim",
    )
    c.data = data_section(
        DataConfig.tiny,
        data_dir="data/store",
        datasets=["falcon_sim_demo"],
        text_length=24,
        val_fraction=0.0,
        verbose=True,
    )
    run_section(
        c,
        checkpoint=dict(save_every=500, max_to_keep=1, async_save=False),
        log_every=50,
        progress_bar=True,
    )
    c.stages = falcon_stages(
        esm_pretrain=dict(
            steps=200, batch_size=16, lr=3e-4, component_lr=dict(esm_heads=1e-3), grad_clip=1.0
        ),
        vla_2d=dict(steps=1500, batch_size=32, lr=1e-3, warmup_steps=50),
        stage1=dict(steps=200, batch_size=32, lr=1e-3),
        stage2=dict(steps=400, batch_size=32, lr=3e-4),
    )
    c.run_stages = ("esm_pretrain", "vla_2d", "stage1", "stage2")
    c.eval = dict(
        tasks=list(TASKS),
        variations=["default"],
        episodes=16,
        batch_size=16,
        chains=0,
        chain_tasks=[],  # the families chains draw from (empty: every chainable family)
        resolution=resolution,
        execution=dict(mode="receding", replan_every=2),
        compare_stages=["vla_2d"],  # the Kosmos-VLA-2D baseline FALCON starts from
        baselines=["noop", "random"],
        videos=1,  # per task and outcome: a success and a failure of each task, where one exists
        seed=1234,
        force=False,  # True: evaluate again even if runs/demo/eval holds this very evaluation
    )
    return c
