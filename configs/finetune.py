"""Fine-tune FALCON on your own robot's data, from a converted official checkpoint
(``python -m falcon_jax.convert vla``) or any falcon_jax checkpoint (a stage's ``checkpoints/``).

    python -m falcon_jax.data.ingest lerobot --root /data/lerobot/my_arm --name my_arm --out /data/store
    python train.py --config configs/finetune.py:/ckpt/falcon_bridge --workdir runs/my_arm \
        --config.data.data_dir=/data/store --config.data.datasets=my_arm
    python -m falcon_jax.serve --checkpoint runs/my_arm/stage2/checkpoints

The checkpoint after ``:`` gives what the model already is: its ``model_config`` asset (the
model section), its ``tokenizer`` asset (``tokenizer.kind="checkpoint"``) and its ``inputs``
asset (prompt template, text length, views, history rule, ESM preprocessing: the conventions it
learnt with). Every stage starts from all of its parameters. What comes from the user's dataset
(a store written by ``convert lerobot`` or ``convert rlds --spec``, named in
``config.data.datasets``):

- new normalisation statistics (``bounds_q99``) computed on its training episodes, stored in
  the fine-tuned checkpoint's assets and served with it;
- a held-out split: the dataset's ``val`` split when it has one, else the last
  ``config.data.val_fraction`` (10 %) of its episodes, left out of training and of the
  statistics. After the last stage ``train.py`` evaluates the held-out split (action MSE per arm
  dimension, gripper accuracy; ``<workdir>/holdout/holdout.{json,md,png}``,
  falcon_jax.policy.holdout) and prints the command that serves the fine-tuned policy.

Stages: the paper's stage 1 (adapter + action token, lr 1e-4) then stage 2 (VLM + adapter,
lr 2e-5), or stage 2 alone, straight from the checkpoint: ``--config.run_stages=stage2``.

Everything else — loss (λ = 0.01), augmentation, mesh, checkpointing, the training precision
(bfloat16 compute, VLM remat), the stages' optimiser settings — is configs/oxe.py's, read from
that file. The ESM gets RGB only (``model.esm_depth`` / ``model.esm_camera`` off: LeRobot stores
have no depth or camera pose; turn them on for a store that has them). A Kosmos-VLA-2D checkpoint
(no ESM) starts FALCON's post-training instead: configs/simpler.py (``--config.vla_init``).
"""

import os

from ml_collections import ConfigDict

from falcon_jax.data.inputs import INPUTS_ASSET, InputsAssetError, ModelInputs
from falcon_jax.models.falcon import FalconConfig
from falcon_jax.recipe.configs_lib import ConfigError, load_config_file

# Paper App. B "Hyper-Parameters and Training Details", Real-World Tasks (the post-training the
# paper runs on its own robot's data, after OXE pre-training), and Tab. 7's "Real-World
# Performance" row: stage 1 lr 1e-4, stage 2 lr 2e-5, global batch 512, no warm-up, constant
# schedule, AdamW, both stages the same length (30 epochs).
STAGE_LR = {"stage1": 1e-4, "stage2": 2e-5}
BATCH_SIZE = 512
# 30 epochs = 30 × training samples / 512 steps; the data report at the start of each stage
# prints the samples. 2 000 steps are 30 epochs of 34 k samples (≈ 50 demonstrations of
# 70 s at 10 Hz): set --config.stages.stage1.steps / stage2.steps for your dataset.
STEPS = 2_000
# The held-out tail when the store has no 'val' split (the last 10 % of the episodes).
VAL_FRACTION = 0.1
# The model fields that are training choices rather than facts of the checkpoint: taken from
# configs/oxe.py's model section (the full-size training precision).
TRAINING_PRECISION = {"vlm": ("dtype", "remat"), "esm": ("dtype", "head_dtype"), "head": ("dtype",)}
REQUIRED_ASSETS = ("model_config", "tokenizer", INPUTS_ASSET)


def _checkpoint_assets(checkpoint: str) -> tuple[int, dict]:
    from falcon_jax.train.checkpoints import checkpoint_assets

    try:
        step, assets = checkpoint_assets(checkpoint)
    except FileNotFoundError as e:
        raise ConfigError(f"configs/finetune.py:{checkpoint}: {e}") from None
    missing = [k for k in REQUIRED_ASSETS if k not in assets]
    if missing:
        raise ConfigError(
            f"configs/finetune.py:{checkpoint}: step {step} has no {missing} asset(s); fine-tune "
            "a checkpoint written by a training stage or by `python -m falcon_jax.convert vla` "
            "(with --tokenizer and --statistics)"
        )
    return step, assets


def get_config(checkpoint: str = "") -> ConfigDict:
    if not checkpoint:
        raise ConfigError(
            "configs/finetune.py needs the checkpoint to start from: "
            "--config configs/finetune.py:/ckpt/falcon_bridge"
        )
    checkpoint = os.path.abspath(checkpoint)
    step, assets = _checkpoint_assets(checkpoint)
    where = f"configs/finetune.py:{checkpoint} step {step}"
    model = FalconConfig.from_dict(assets["model_config"])  # rejects a malformed asset
    if model.esm is None:
        raise ConfigError(
            f"{where}: a Kosmos-VLA-2D checkpoint (no ESM); FALCON's post-training starts from "
            "it with configs/simpler.py's stages (--config.vla_init, --config.esm_checkpoint)"
        )
    try:
        inputs = ModelInputs.from_dict(assets[INPUTS_ASSET], where)
        inputs.check_model(model)
    except InputsAssetError as e:
        raise ConfigError(str(e)) from None

    c = load_config_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "oxe.py"))
    c.name = "falcon_finetune"
    recipe_model = c.model
    c.model = assets["model_config"]
    for family, fields in TRAINING_PRECISION.items():
        for field in fields:
            c.model[family][field] = recipe_model[family][field]
    c.model.esm_depth = False
    c.model.esm_camera = False
    c.tokenizer = dict(kind="checkpoint", path=checkpoint)
    for unused in ("esm_checkpoint", "kosmos2_checkpoint", "vla_init"):
        del c[unused]  # every parameter comes from the checkpoint

    c.data.mix = ""
    c.data.datasets = ()  # the user's converted dataset(s): --config.data.datasets=my_arm
    c.data.val_fraction = VAL_FRACTION
    c.data.normalization = "bounds_q99"
    c.data.prompt_template = inputs.prompt_template
    c.data.text_length = int(inputs.text_length)
    c.data.pad_history = bool(inputs.pad_history)
    c.data.esm_preprocess = inputs.esm_preprocess

    sources = {
        "stage1": checkpoint,
        # stage 1's result when this run has a stage 1, else the checkpoint (stage 2 alone)
        "stage2": f"stage:stage1|{checkpoint}",
    }
    for name in ("stage1", "stage2"):
        stage = c.stages[name]
        stage.lr = STAGE_LR[name]
        stage.batch_size = BATCH_SIZE
        stage.steps = STEPS
        stage.warmup_steps = 0
        stage.schedule = "constant"
        stage.init_from = [dict(source=sources[name], paths=[""])]
    del c.stages["vla_2d"]
    c.run_stages = ("stage1", "stage2")
    # after the last stage: the held-out evaluation (falcon_jax.policy.holdout); max_samples 0 =
    # every held-out sample
    c.holdout = dict(batch_size=16, max_samples=0)
    return c
