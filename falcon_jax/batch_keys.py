"""Names of the model-input batch keys: the contract between the data pipeline (which yields
them), the model (which reads them) and the policy (which builds them from raw observations).

A leaf module (imports nothing from falcon_jax), so every layer can name the keys without
importing another layer.
"""

# view → the batch key of its frames (B, T, H, W, 3) uint8
VIEW_KEYS = {"primary": "image_primary", "secondary": "image_secondary", "wrist": "image_wrist"}
# The ESM's own third-view frames (B, T, H, W, 3) uint8, present only when they differ from
# ``image_primary`` (``DataConfig.esm_preprocess="pad_square"``, the official SimplerEnv input);
# without it the ESM sees ``image_primary``.
ESM_IMAGE_KEY = "esm_image_primary"
