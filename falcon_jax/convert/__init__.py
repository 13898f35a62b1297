"""Weight converters: official FALCON (PyTorch) and Hugging Face Kosmos-2 into falcon_jax trees.

``from falcon_jax.convert import official`` gives the small parity API (``load_esm``,
``load_fc_head``, ``load_lstm_head``, ``load_kosmos2``, ``action_loss``). ``python -m
falcon_jax.convert --help`` converts checkpoints into orbax checkpoints.
"""
