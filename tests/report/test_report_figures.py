"""The report's figure arrays against closed forms: basis spheres (co-located and 30° light) and
per-vertex values interpolated into a camera (a plane seen head-on)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from svflash.report.figures import basis_spheres, stage_seconds, vertex_values_image, view_error
from svflash.report.run_report import pick_evenly
from svflash.types import State

SIZE = 48


def pixel_sphere(size: int):
    """Independent per-pixel sphere normals: (x, y, z) with y up, and the disk."""
    normals = np.zeros((size, size, 3))
    disk = np.zeros((size, size), bool)
    for row in range(size):
        for column in range(size):
            x = (column + 0.5) / size * 2 - 1
            y = -((row + 0.5) / size * 2 - 1)
            if x * x + y * y < 1:
                disk[row, column] = True
                normals[row, column] = (x, y, math.sqrt(1 - x * x - y * y))
    return normals, disk


def two_bases(specular_level: float = 0.2) -> torch.Tensor:
    """Basis 0: diffuse only; basis 1: a constant NDF table (``specular_level``) and no diffuse."""
    basis = torch.zeros(2, 3, 91, dtype=torch.float64)
    basis[0, :, 0] = torch.tensor([0.3, 0.5, 0.7])
    basis[1, :, 1:] = specular_level
    return basis


def test_colocated_spheres_match_the_closed_form():
    spheres = basis_spheres(two_bases(), {"cutoff_degrees": 60.0}, SIZE, light_degrees=0.0)
    normals, disk = pixel_sphere(SIZE)
    cos_theta = normals[..., 2]
    assert np.array_equal(spheres[0].sum(-1) > 0, disk)
    # diffuse: rho_d / pi * cos(theta) (irradiance 1)
    expected = np.array([0.3, 0.5, 0.7]) / math.pi * cos_theta[..., None]
    np.testing.assert_allclose(spheres[0][disk], expected[disk], rtol=1e-6)
    # specular, light = view: h = v, G = min(1, 2 cos^2), radiance = D G / (4 cos^2) * cos
    theta = np.degrees(np.arccos(np.clip(cos_theta, -1, 1)))
    inside = disk & (theta < 59.0)
    outside = disk & (theta > 61.0)
    safe = np.where(disk, cos_theta, 1.0)
    expected = 0.2 * np.minimum(1.0, 2 * safe ** 2) / (4 * safe)
    np.testing.assert_allclose(spheres[1][inside], np.repeat(expected[inside][:, None], 3, 1), rtol=1e-6)
    assert np.all(spheres[1][outside] == 0.0)  # beyond the NDF cut-off


def test_thirty_degree_light_gives_lambert_cosine():
    spheres = basis_spheres(two_bases(), {}, SIZE, light_degrees=30.0)
    normals, disk = pixel_sphere(SIZE)
    light = np.array([math.sin(math.radians(30)), 0.0, math.cos(math.radians(30))])
    cosine = normals @ light
    lit = disk & (cosine > 1e-3)
    expected = np.array([0.3, 0.5, 0.7]) / math.pi * cosine[..., None]
    np.testing.assert_allclose(spheres[0][lit], expected[lit], rtol=1e-6)
    assert np.all(spheres[0][disk & (cosine < 0)] == 0.0)


def test_vertex_values_on_a_plane_equal_the_ray_plane_intersection():
    vertices = torch.tensor([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]],
                            dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    focal, centre, size = 40.0, 32.0, 64
    intrinsics = torch.tensor([[focal, 0, centre], [0, focal, centre], [0, 0, 1.0]], dtype=torch.float64)
    world_to_camera = torch.eye(4, dtype=torch.float64)
    world_to_camera[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    world_to_camera[2, 3] = 3.0  # camera at (0, 0, 3) looking down -z, OpenCV axes
    image, covered = vertex_values_image(State(vertices, faces), vertices, intrinsics, world_to_camera, size, size)
    rows, columns = np.mgrid[0:size, 0:size]
    x = 3.0 * (columns + 0.5 - centre) / focal
    y = -3.0 * (rows + 0.5 - centre) / focal
    interior = (np.abs(x) < 0.95) & (np.abs(y) < 0.95)
    assert covered.numpy()[interior].all()
    assert not covered.numpy()[(np.abs(x) > 1.05) | (np.abs(y) > 1.05)].any()
    np.testing.assert_allclose(image[0].numpy()[interior], x[interior], atol=1e-6)
    np.testing.assert_allclose(image[1].numpy()[interior], y[interior], atol=1e-6)
    np.testing.assert_allclose(image[2].numpy()[interior], 0.0, atol=1e-9)


def test_view_error_is_the_rms_over_valid_pixels_and_channels():
    generator = np.random.default_rng(0)
    photo, render = generator.random((5, 6, 3)), generator.random((5, 6, 3))
    valid = generator.random((5, 6)) > 0.4
    error = view_error(photo, render, valid)
    values = [(render[r, c, k] - photo[r, c, k]) ** 2 for r in range(5) for c in range(6) for k in range(3)
              if valid[r, c]]
    assert error["rmse"] == pytest.approx(math.sqrt(sum(values) / len(values)), rel=1e-12)
    assert error["pixels"] == valid.sum()
    assert np.all(error["map"][~valid] == 0)


def test_stage_seconds_table_and_even_picks():
    metrics = {"init": {"seconds": 1.5}, "iterations": [
        {"iteration": 1, "seconds": {"observe": 2.0, "brdf": 1.0}},
        {"iteration": 2, "seconds": {"observe": 3.0, "geometry": 4.0}}]}
    rows, columns, table = stage_seconds(metrics)
    assert rows == ["init", "iteration 1", "iteration 2"]
    assert columns == ["init", "observe", "brdf", "geometry"]
    np.testing.assert_array_equal(table, [[1.5, 0, 0, 0], [0, 2.0, 1.0, 0], [0, 3.0, 0, 4.0]])
    picked = pick_evenly(list(range(10, 30)), 4)
    assert picked[0] == 10 and picked[-1] == 29 and len(set(picked)) == 4 and picked == sorted(picked)
    assert pick_evenly([3, 4], 5) == [3, 4] and pick_evenly([3, 4], 0) == []


def test_crop_box_keeps_the_object_and_a_margin():
    from svflash.report.figures import crop_box

    mask = np.zeros((100, 80), bool)
    mask[30:40, 10:70] = True
    rows, columns = crop_box(mask, margin=0.05)
    assert (rows.start, rows.stop, columns.start, columns.stop) == (25, 45, 5, 75)
    assert mask[rows, columns].sum() == mask.sum()
    assert crop_box(np.zeros((4, 4), bool)) == (slice(None), slice(None))


# ------------------------------------------------------------------ units, text size, legends

def timings_example():
    """Init and two iterations whose bars all reach the longest one's end (a legend inside the
    axes, wherever it sits, covers one)."""
    columns = ["init", "observe", "brdf", "weights", "normals", "geometry", "evaluate"]
    table = np.zeros((3, len(columns)))
    table[0, 0] = 7.0
    table[1:, 1:] = 7.0 / 6
    return ["init", "iteration 1", "iteration 2"], columns, table


def test_timings_legend_covers_no_bar_and_the_axes_say_seconds():
    from report_helpers import axis_problems, legend_overlaps

    from svflash.report.figures import timings_figure

    figure = timings_figure(*timings_example())
    assert figure.legends or any(axes.get_legend() for axes in figure.axes)
    assert legend_overlaps(figure) == []
    assert axis_problems(figure) == []
    assert "(s)" in figure.axes[0].get_xlabel()


@pytest.mark.parametrize("count", [2, 5])
def test_lobe_plots_have_readable_text_and_units(count):
    from report_helpers import axis_problems, small_texts

    from svflash.report.figures import DPI, basis_figure
    from svflash.report.html import PAGE_WIDTH_PX

    basis = two_bases().repeat(3, 1, 1)[:count]
    figure = basis_figure(basis, {"cutoff_degrees": 60.0}, size=24)
    assert small_texts(figure, DPI, PAGE_WIDTH_PX, minimum_pt=10.0) == []
    assert axis_problems(figure) == []
    lobes = [axes for axes in figure.axes if axes.axison]
    assert len(lobes) == count and all("(1/sr)" in axes.get_ylabel() and "(degrees)" in axes.get_xlabel()
                                       for axes in lobes)


def test_every_figure_labels_its_numeric_axes_with_units():
    from report_helpers import axis_problems, legend_overlaps, small_texts

    from svflash.plots import iterations_figure
    from svflash.report.figures import (
        DPI,
        ViewPanel,
        sweep_figure,
        timings_figure,
        view_comparison_figure,
        view_error,
        weight_maps_figure,
    )
    from svflash.report.html import PAGE_WIDTH_PX

    generator = np.random.default_rng(1)
    valid = np.zeros((16, 16), bool)
    valid[3:13, 3:13] = True
    panel = ViewPanel("view_000.exr", "train", generator.random((16, 16, 3)), generator.random((16, 16, 3)), valid)
    metrics = {"best_iteration": 1, "iterations": [
        {"iteration": i, "train_rmse": 0.02, "test_rmse": 0.03, "hausdorff_mean": 1e-3, "hausdorff_max": 3e-3,
         "normal_angle_deg": 2.0} for i in (1, 2)]}
    figures = {"views": view_comparison_figure([panel], [view_error(panel.photo, panel.render, valid)]),
               "weights": weight_maps_figure(generator.random((3, 16, 16)), valid),
               "timings": timings_figure(*timings_example()),
               "curves": iterations_figure(metrics, "m"),
               "sweep": sweep_figure({"a=1": [("1", 0.1), ("3", 0.2)], "a=2": [("1", 0.2), ("3", 0.1)]},
                                     "brdf.num_basis", True),
               "categorical sweep": sweep_figure({"test RMSE": [("constant", 0.1), ("schlick", 0.2)]},
                                                 "brdf.fresnel", False)}
    for name, figure in figures.items():
        assert axis_problems(figure) == [], name
        assert small_texts(figure, DPI, PAGE_WIDTH_PX) == [], name
        assert legend_overlaps(figure) == [], name
    curves = figures["curves"].axes
    assert curves[1].get_ylabel() == "distance (mm)"  # metres known: Hausdorff shown in mm
    assert iterations_figure(metrics, "unit").axes[1].get_ylabel() == "distance (scene units)"
    assert figures["sweep"].axes[0].get_xlabel() == "brdf.num_basis (count)"
    assert figures["views"].axes[-1].get_ylabel() == "|error| (linear radiance)"  # the colour bar


def test_units_of_lengths_metrics_and_keys():
    from svflash.report.run_report import curve_rows
    from svflash.report.units import key_label, length_unit, metric_label

    assert length_unit("m") == ("mm", 1000.0) and length_unit("cm") == ("mm", 10.0)
    assert length_unit("mm") == ("mm", 1.0) and length_unit("unit") == ("scene units", 1.0)
    assert metric_label("hausdorff_max", "mm") == "Hausdorff max (mm)"
    assert metric_label("test_psnr_db") == "test PSNR (dB)" and metric_label("seconds_total") == "run time (s)"
    assert key_label("init.cutoff_degrees") == "init.cutoff_degrees (degrees)"
    assert key_label("brdf.num_basis") == "brdf.num_basis (count)"
    assert key_label("brdf.fresnel", numeric=False) == "brdf.fresnel"
    rows = curve_rows({"iterations": [{"iteration": 1, "hausdorff_mean": 0.002, "test_rmse": 0.5}]}, 1000.0)
    assert rows[0][0] == 1 and rows[0][1] is None  # train_rmse absent
    assert rows[0][2] == 0.5 and rows[0][5] == pytest.approx(2.0)  # RMSE as it is, Hausdorff in mm
