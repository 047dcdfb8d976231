"""svflash.calibrate."""
