"""benchmarks/error_budget.py: the pixel classes and per-class errors against per-pixel loops."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
SPEC = importlib.util.spec_from_file_location("error_budget", REPO / "benchmarks" / "error_budget.py")
eb = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(eb)


def test_depth_steps_mark_both_sides_of_a_step_and_not_a_smooth_slope():
    depth = np.tile(np.linspace(1.0, 1.004, 12), (10, 1))       # 0.4 % over the image: no step
    assert not eb.depth_steps(depth).any()
    depth[:, 6:] += 0.05                                          # a 5 % step between columns 5 and 6
    steps = eb.depth_steps(depth)
    assert steps[:, 5].all() and steps[:, 6].all()
    assert steps.sum() == 2 * depth.shape[0]
    depth[0, 0] = 0.0                                             # no surface: never a step
    assert not eb.depth_steps(depth)[0, 0] and not eb.depth_steps(depth)[0, 1]


def test_pixel_classes_follow_their_order():
    height = width = 20
    mask = np.zeros((height, width), bool)
    mask[2:18, 2:18] = True
    materials = np.full((height, width), -1)
    materials[2:18, 2:10] = 0
    materials[2:18, 10:18] = 1
    materials[2:18, 9:11] = -2                                    # a blend between the two
    photo = np.full((height, width, 3), 0.1)
    photo[8, 5] = 1.0                                             # a highlight on material 0
    covered = mask.copy()
    covered[15, 12] = False                                      # the result misses one pixel
    discontinuity = np.zeros((height, width), bool)
    codes = eb.pixel_classes(photo, mask, covered, materials, discontinuity, edge=2, highlight=3.0)
    assert (codes[~mask] == -1).all()
    assert codes[15, 12] == 0
    band = mask & ~np.pad(np.ones((12, 12), bool), 4)
    assert (codes[band] == 1).all() and (codes[mask & ~band] != 1).all()
    assert codes[8, 5] == 3
    assert codes[8, 9] == 4 and codes[8, 10] == 4                # blend
    assert codes[8, 6] == 5 and codes[8, 13] == 6                # materials 0 and 1
    discontinuity[10, 7] = True
    codes = eb.pixel_classes(photo, mask, covered, materials, discontinuity, edge=1, highlight=3.0)
    # grown by one pixel (4-connected) around the step
    assert (codes[10, 6:9] == 2).all() and (codes[9:12, 7] == 2).all() and codes[9, 6] != 2 and codes[10, 10] != 2


def test_class_errors_match_a_per_pixel_loop():
    generator = np.random.default_rng(3)
    renders = [generator.uniform(0, 1.3, (6, 7, 3)) for _ in range(2)]
    photos = [generator.uniform(0, 1.3, (6, 7, 3)) for _ in range(2)]
    codes = [generator.integers(-1, 5, (6, 7)) for _ in range(2)]
    errors = eb.class_errors(renders, photos, codes, 5)
    squared, count = np.zeros(5), np.zeros(5)
    for render, photo, code in zip(renders, photos, codes):
        for y in range(6):
            for x in range(7):
                if code[y, x] >= 0:
                    for c in range(3):
                        a = min(max(render[y, x, c], 0.0), 1.0) ** (1 / 2.2)
                        b = min(max(photo[y, x, c], 0.0), 1.0) ** (1 / 2.2)
                        squared[code[y, x]] += (a - b) ** 2
                        count[code[y, x]] += 1
    assert np.allclose(errors["squared"], squared) and np.array_equal(errors["count"], count)
