"""Train FALCON: ``python train.py --config configs/oxe.py --workdir runs/oxe``.

Runs the stages listed in ``config.run_stages`` (ESM pre-training, Kosmos-VLA-2D, FALCON stage 1,
stage 2), each resuming from its own checkpoints, then (if the config has an ``eval`` section and
``--eval`` is on) evaluates the final policy; a finished evaluation of the same checkpoint and
settings is reused (``--config.eval.force=true`` redoes it). Override any field from the command
line: ``--config.stages.stage2.lr=5e-5 --config.run_stages=stage2``.

Flags:
  --dry_run    build the model, the shardings and the optimizer with jax.eval_shape and print the
               per-device memory plan; allocates nothing.
  --stages     comma-separated subset of stages to run (default: config.run_stages).
  --verbose    every library's log lines (default: only the project's own).
"""

import os

from absl import flags

from falcon_jax.configs_lib import cli_main

flags.DEFINE_string("workdir", None, "run directory (checkpoints, TensorBoard, results)")
flags.DEFINE_bool("dry_run", False, "print shardings / memory plan without allocating")
flags.DEFINE_string("stages", "", "comma-separated stages to run (default: config.run_stages)")
flags.DEFINE_bool("eval", True, "evaluate the final stage when the config has an 'eval' section")
flags.DEFINE_bool("allow_config_mismatch", False, "resume even if the stored config differs")
flags.DEFINE_bool(
    "verbose", False, "show every library's log lines and the per-array dry-run table"
)
FLAGS = flags.FLAGS


def main(config, argv):
    del argv
    from falcon_jax.train.recipe import run_recipe

    workdir = (
        FLAGS.workdir or config.get("workdir") or os.path.join("runs", config.get("name", "run"))
    )
    stages = [s for s in FLAGS.stages.split(",") if s] or None
    results = run_recipe(
        config,
        workdir,
        stages=stages,
        dry_run=FLAGS.dry_run,
        allow_config_mismatch=FLAGS.allow_config_mismatch,
    )
    if FLAGS.dry_run:
        return  # each stage's plan was printed as it was built
    if FLAGS.eval and config.get("eval") and not stages:
        from falcon_jax.policy.evaluate import evaluate_from_config

        final = list(config.run_stages)[-1]
        evaluate_from_config(
            config, os.path.join(workdir, final, "checkpoints"), os.path.join(workdir, "eval")
        )
    del results


if __name__ == "__main__":
    cli_main(main, doc=__doc__, default_config="configs/demo.py")
