"""svflash's YAML configs (import name ``svflash_configs``), found by Hydra as pkg://svflash_configs."""
