"""Experiments that measure the paper's claims in the MJX suite (docs/results.md).

- :mod:`~falcon_jax.experiments.spec`: ``configs/experiments/<name>.py`` → arms (overrides of a
  base training config) at a size (:mod:`~falcon_jax.experiments.sizes`);
- :mod:`~falcon_jax.experiments.runner`: prepare, train (shared stages once), evaluate, resume;
- :mod:`~falcon_jax.experiments.store`: keys and atomic completion markers;
- :mod:`~falcon_jax.experiments.stats`: t-intervals over seeds, Wilson intervals over episodes;
- :mod:`~falcon_jax.experiments.report`: results files and the docs sections.
"""
