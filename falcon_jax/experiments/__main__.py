"""``python -m falcon_jax.experiments run NAME [--seeds 0,1,2] [--size tiny|small]
[--workdir runs/experiments]`` trains and evaluates every arm of ``configs/experiments/NAME.py``
(resuming what an earlier run finished); ``python -m falcon_jax.experiments report [NAME ...] [--workdir ...]``
rebuilds the experiment sections (all, or the named ones) of docs/results.md from the stored results;
``python -m falcon_jax.experiments spatial NAME [--seeds ...] [--size ...] [--workdir ...]``
measures how much the trained FALCON arms of a finished run use their spatial path
(:mod:`falcon_jax.experiments.spatial_use`); ``python -m falcon_jax.experiments list`` names the
experiments and their arms."""

from __future__ import annotations

import argparse
import os
import sys

from falcon_jax.recipe.configs_lib import ConfigError


def _seeds(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds: expected e.g. 0,1,2, got {text!r}") from None


def parser() -> argparse.ArgumentParser:
    from falcon_jax.experiments.sizes import SIZES

    p = argparse.ArgumentParser(prog="python -m falcon_jax.experiments", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train and evaluate every arm of an experiment")
    run.add_argument("name", help="configs/experiments/<name>.py")
    run.add_argument("--seeds", type=_seeds, default=[0, 1, 2], help="comma-separated seeds")
    run.add_argument("--size", choices=list(SIZES), default="tiny")
    run.add_argument("--workdir", default="runs/experiments")
    run.add_argument("--verbose", action="store_true", help="every library's log lines")
    run.add_argument(
        "--compilation_cache",
        default=None,
        help="JAX's persistent compilation cache (default <workdir>/jax_cache; 'off' for none): every "
        "arm and seed compiles the same training and evaluation programs, so later ones load them",
    )
    spatial = sub.add_parser(
        "spatial", help="how much the trained FALCON arms of a finished run use the spatial path"
    )
    spatial.add_argument("name", help="configs/experiments/<name>.py")
    spatial.add_argument("--seeds", type=_seeds, default=[0, 1, 2], help="comma-separated seeds")
    spatial.add_argument("--size", choices=list(SIZES), default="tiny")
    spatial.add_argument("--workdir", default="runs/experiments")
    rep = sub.add_parser("report", help="rebuild docs/results.md from the stored results")
    rep.add_argument(
        "names",
        nargs="*",
        metavar="NAME",
        help="the experiments whose sections to rebuild (default: all; a section whose results "
        "the workdir lacks reads 'not run yet', so name the ones a workdir holds)",
    )
    rep.add_argument("--workdir", default="runs/experiments")
    rep.add_argument("--doc", default=None, help="the Markdown file (default docs/results.md)")
    ls = sub.add_parser("list", help="the experiments and their arms")
    ls.add_argument("--size", choices=list(SIZES), default="tiny")
    return p


def _use_compilation_cache(choice: str | None, workdir: str) -> None:
    """Points JAX's persistent compilation cache at ``choice`` (or ``<workdir>/jax_cache``) unless
    it is 'off' or the user already set ``JAX_COMPILATION_CACHE_DIR``."""
    if choice == "off" or (choice is None and os.environ.get("JAX_COMPILATION_CACHE_DIR")):
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", choice or os.path.join(workdir, "jax_cache"))


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from falcon_jax import logging_setup

    logging_setup.configure(verbose=getattr(args, "verbose", False))
    from falcon_jax.experiments import report, spec

    try:
        if args.command == "run":
            from falcon_jax.experiments.runner import run_experiment

            _use_compilation_cache(args.compilation_cache, args.workdir)

            experiment = spec.load_experiment(args.name, args.size)
            run_experiment(experiment, args.seeds, args.workdir)
            with open(os.path.join(args.workdir, experiment.name, "results.md")) as f:
                print(f.read())
        elif args.command == "spatial":
            from falcon_jax.experiments.spatial_use import measure_experiment, spatial_table

            experiment = spec.load_experiment(args.name, args.size)
            try:
                doc = measure_experiment(experiment, args.seeds, args.workdir)
            except ValueError as e:
                raise ConfigError(str(e)) from None
            print(spatial_table(doc))
        elif args.command == "report":
            unknown = [n for n in args.names if n not in spec.EXPERIMENTS]
            if unknown:
                raise ConfigError(
                    f"report: no experiment {unknown[0]!r}; experiments: {list(spec.EXPERIMENTS)}"
                )
            names = args.names or spec.EXPERIMENTS
            report.rebuild_docs(args.workdir, args.doc or report.RESULTS_DOC, names=names)
            print(
                f"rebuilt {', '.join(names)} in {args.doc or report.RESULTS_DOC} from {args.workdir}"
            )
        else:
            for name in spec.EXPERIMENTS:
                e = spec.load_experiment(name, args.size)
                print(f"{name}: {', '.join(e.arm_names)}")
    except ConfigError as e:
        print(f"python -m falcon_jax.experiments: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
