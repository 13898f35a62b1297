"""falcon_jax: FALCON (From Spatial to Actions) in JAX/Flax.

The package is organised by architecture:

- ``falcon_jax.nn``        shared building blocks (attention, precision policy)
- ``falcon_jax.models``    the Embodied Spatial Model (``esm``), the Kosmos-2 VLM (``vlm``), the
                           spatial-enhanced action head (``head``), the composed policy and losses
- ``falcon_jax.convert``   official / Hugging Face weights into falcon_jax parameter trees
- ``falcon_jax.data``      RLDS / OXE / CALVIN pipelines on grain
- ``falcon_jax.train``     sharded multi-stage training
- ``falcon_jax.envs``      MJX tabletop suite, scripted experts, RLDS collector
- ``falcon_jax.policy``    inference wrapper and closed-loop evaluation

Sub-packages are imported lazily on purpose: importing ``falcon_jax`` never pulls in TensorFlow,
MuJoCo or torch.
"""

__version__ = "0.1.0"
