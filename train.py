"""Train FALCON: ``python train.py --config configs/oxe.py --workdir runs/oxe``.

Runs the stages listed in ``config.run_stages`` (ESM pre-training, Kosmos-VLA-2D, FALCON stage 1,
stage 2), each resuming from its own checkpoints, then (if the config has an ``eval`` section and
``--eval`` is on) evaluates the final policy; a finished evaluation of the same checkpoint and
settings is reused (``--config.eval.force=true`` redoes it). With a ``holdout`` section
(configs/finetune.py) it evaluates the final checkpoint on the data's held-out split
(falcon_jax.policy.holdout) and prints the command that serves it. Override any field from the
command line: ``--config.stages.stage2.lr=5e-5 --config.run_stages=stage2``.

Flags:
  --dry_run    build the model, the shardings and the optimizer with jax.eval_shape and print
               each stage's per-device memory plan (parameters, state, gradients, activations;
               the per-array table with --verbose); allocates nothing. On a CPU the plan is for
               --dry_run_devices devices (default 8, one GPU host), as the config's mesh lays
               them out.
  --stages     comma-separated subset of stages to run (default: config.run_stages).
  --verbose    every library's log lines (default: only the project's own) and, with
               --dry_run, the per-array table.
"""

import os

from absl import flags

from falcon_jax.recipe.configs_lib import cli_main

flags.DEFINE_string("workdir", None, "run directory (checkpoints, TensorBoard, results)")
flags.DEFINE_bool("dry_run", False, "print shardings / memory plan without allocating")
flags.DEFINE_integer(
    "dry_run_devices", 8, "devices a --dry_run on a CPU plans for (XLA host-platform devices)"
)
flags.DEFINE_string("stages", "", "comma-separated stages to run (default: config.run_stages)")
flags.DEFINE_bool("eval", True, "evaluate the final stage when the config has an 'eval' section")
flags.DEFINE_bool("allow_config_mismatch", False, "resume even if the stored config differs")
FLAGS = flags.FLAGS


def main(config, argv):
    del argv
    if FLAGS.dry_run and FLAGS.dry_run_devices > 1:
        # Read when the CPU backend starts (nothing has asked JAX for a device yet); a GPU / TPU
        # backend is unaffected and plans for its real devices.
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "")
            + f" --xla_force_host_platform_device_count={FLAGS.dry_run_devices}"
        )
    from falcon_jax.recipe.stages import run_recipe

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
        for name, res in results.items():
            print_dry_run(config, name, res, table=FLAGS.verbose)
        return
    if FLAGS.eval and config.get("eval") and not stages:
        from falcon_jax.policy.evaluate import evaluate_from_config

        final = list(config.run_stages)[-1]
        evaluate_from_config(
            config, os.path.join(workdir, final, "checkpoints"), os.path.join(workdir, "eval")
        )
    if FLAGS.eval and config.get("holdout") and not stages:
        from falcon_jax.policy.holdout import holdout_from_config

        holdout_from_config(config, workdir)  # held-out split; prints the serve command


def print_dry_run(config, name, result, *, table: bool) -> None:
    """A stage's memory plan (summary), then its per-array shardings table when ``table``."""
    from falcon_jax.models.example import batch_spec
    from falcon_jax.recipe.stages import stage_data_config
    from falcon_jax.recipe.task import build_task
    from falcon_jax.train.memory_plan import stage_plan

    stage = config.stages[name]
    task = build_task(config, name)
    data = stage_data_config(config, name, task.model_config)

    def batch_fn(b):
        return batch_spec(
            task.model_config,
            b,
            window=data["window"],
            text_len=int(data["text_length"]),
            depth=data["load_depth"],
            camera=data["load_camera"],
        )

    plan = stage_plan(
        result.program,
        global_batch=int(stage["batch_size"]),
        loss_fn=task.loss_fn,
        batch_fn=batch_fn,
    )
    print(f"\n=== {name} ===\n{plan.summary()}")
    if table:
        print(result.dry_run_report)


if __name__ == "__main__":
    cli_main(main, doc=__doc__, default_config="configs/demo.py")
