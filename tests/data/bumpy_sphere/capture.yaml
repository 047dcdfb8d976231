colour_space: linear
units: m
