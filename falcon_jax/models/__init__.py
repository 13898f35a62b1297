"""FALCON model families: ESM (esm), Kosmos-2 (vlm), action head (head), and their composition."""
