"""svflash.export."""
