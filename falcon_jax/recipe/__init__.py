"""The FALCON recipe on the generic trainer: configs, stages, tasks, simulated data, summaries.

Layer 4 (docs/design.md, "Layers"): built on ``falcon_jax.train`` (model-agnostic training),
``falcon_jax.data`` and the model families; the policy, converters, server and experiments build
on it.
"""
