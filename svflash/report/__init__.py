"""svflash.report."""
