"""Rasterising, observing and shading (the modules of this package import torch; this one does not)."""

# samples per pixel per axis of the renders people look at (svflash render's default, the benchmarks'
# scores): photos are antialiased, so one sample per pixel scores 0.2-2.9 dB lower
DEFAULT_SUPERSAMPLE = 3
