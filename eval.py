"""Evaluate a FALCON checkpoint in the MJX tabletop suite: ``python eval.py --config configs/demo.py
--checkpoint runs/demo/stage2/checkpoints --out runs/demo/eval``.

Runs ``config.eval`` (tasks × variations, CALVIN-style chains, baselines) with policy and simulator
in one jitted loop; writes results.json / results.md / success.png / videos under ``--out`` and
prints the table. A finished evaluation of the same checkpoint and settings in ``--out`` is reused
(``--config.eval.force=true`` redoes it). Override anything: ``--config.eval.episodes=64
--config.eval.execution.mode=chunk --config.eval.baselines=noop,random``. ``--checkpoint`` may be a
stage's ``checkpoints/`` directory or a converted official checkpoint.
"""

import os

from absl import flags

from falcon_jax.recipe.configs_lib import cli_main

flags.DEFINE_string(
    "checkpoint", None, "checkpoint directory (default: <workdir>/<last stage>/checkpoints)"
)
flags.DEFINE_string("workdir", None, "run directory, used to find the default checkpoint")
flags.DEFINE_string("out", None, "where results go (default: <checkpoint>/../../eval)")
flags.DEFINE_string(
    "server", None, "ws://host:port of a policy server (docs/serving.md): evaluate it instead"
)
FLAGS = flags.FLAGS


def main(config, argv):
    del argv
    from falcon_jax.policy.evaluate import evaluate_from_config

    if "eval" not in config:
        raise SystemExit(f"config has no 'eval' section (keys: {sorted(config)})")
    if FLAGS.server:  # the policy runs behind a server: falcon_jax/serve/remote_eval.py
        from falcon_jax.serve.remote_eval import evaluate_remote_from_config

        name = config.get("name", "run")
        evaluate_remote_from_config(config, FLAGS.server, FLAGS.out or f"runs/{name}/eval_remote")
        return
    ckpt = FLAGS.checkpoint
    if ckpt is None:
        workdir = FLAGS.workdir or os.path.join("runs", config.get("name", "run"))
        ckpt = os.path.join(workdir, list(config.run_stages)[-1], "checkpoints")
    if not os.path.isdir(ckpt):
        raise SystemExit(f"checkpoint directory not found: {ckpt}")
    out = FLAGS.out or os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(ckpt))), "eval")
    evaluate_from_config(config, ckpt, out)


if __name__ == "__main__":
    cli_main(main, doc=__doc__, default_config="configs/demo.py")
