"""A start mesh against the masks (svflash.geometry.mask_agreement): the IoU against ray casting,
and `svflash run` refusing a mesh in another frame or photos with swapped poses (exit 2, one
line, the finished result in OUT as it was) while the correct capture runs."""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh
from support import REPO
from test_bad_input import error_lines, snapshot

from svflash.cli import main
from svflash.geometry.mask_agreement import mask_agreement, silhouette_areas, silhouette_iou
from svflash.synth import orbit_cameras

BUMPY = REPO / "tests" / "data" / "bumpy_sphere"
# A short run of init=mesh (the observe stage only); the refused runs go into a copy of its output.
RUN = ["init=mesh", "pipeline.stages=[observe]", "pipeline.max_iterations=1", "progress=false"]


def ray_cast_silhouette(mesh: trimesh.Trimesh, intrinsics: np.ndarray, world_to_camera: np.ndarray, width: int,
                        height: int) -> np.ndarray:
    """``(H, W)`` bool: the pixels whose centre's ray (OpenCV pixel coordinates, (0, 0) the top-left
    corner) hits the mesh in front of the camera, cast one by one by trimesh."""
    from trimesh.ray.ray_triangle import RayMeshIntersector

    rows, columns = np.mgrid[0:height, 0:width] + 0.5
    pixels = np.stack([columns, rows, np.ones_like(rows)], -1).reshape(-1, 3)
    rotation, translation = world_to_camera[:3, :3], world_to_camera[:3, 3]
    directions = (pixels @ np.linalg.inv(intrinsics).T) @ rotation          # camera rays in the world
    origins = np.repeat((-rotation.T @ translation)[None], len(directions), 0)
    return RayMeshIntersector(mesh).intersects_any(origins, directions).reshape(height, width)


def test_iou_matches_ray_casting_through_each_pixel_centre():
    size = 40
    cameras = orbit_cameras(4, 0.35, size, 30.0, seed=2)
    mesh = trimesh.creation.box([0.08, 0.05, 0.03])
    mesh.apply_transform(trimesh.transformations.rotation_matrix(0.5, [1, 2, 0]))
    other = mesh.copy()
    other.apply_translation([0.012, -0.008, 0.005])                        # the masks: a shifted box
    intrinsics, poses = cameras.intrinsics.numpy(), cameras.world_to_camera.numpy()
    masks = np.stack([ray_cast_silhouette(other, intrinsics[k], poses[k], size, size) for k in range(4)])
    masks[3] = False                                                        # an empty mask: IoU 0
    expected = []
    for k in range(4):
        silhouette = ray_cast_silhouette(mesh, intrinsics[k], poses[k], size, size)
        expected.append((silhouette & masks[k]).sum() / (silhouette | masks[k]).sum())
    vertices, faces = torch.as_tensor(mesh.vertices), torch.as_tensor(mesh.faces)
    ious = silhouette_iou(vertices, faces, torch.as_tensor(masks), cameras.intrinsics, cameras.world_to_camera)
    assert 0.3 < min(expected[:3]) and max(expected[:3]) < 0.9 and expected[3] == 0.0   # partial overlaps
    assert np.abs(ious - np.array(expected)).max() < 0.02, (ious, expected)
    areas = silhouette_areas(vertices, faces, torch.as_tensor(masks), cameras.intrinsics, cameras.world_to_camera,
                             photos=[2, 0])
    assert areas[:, 2].tolist() == [int(masks[2].sum()), int(masks[0].sum())]
    away = vertices + torch.tensor([10.0, 0.0, 0.0], dtype=vertices.dtype)  # out of every view
    assert silhouette_iou(away, faces, torch.as_tensor(masks), cameras.intrinsics, cameras.world_to_camera,
                          photos=[0, 3]).tolist() == [0.0, 1.0]             # nothing in the mask; both empty


def box_capture(count: int = 12, size: int = 64):
    """A capture (masks and cameras) whose masks are the silhouettes of an elongated box."""
    from svflash.render.rasterize import Rasterizer

    cameras = orbit_cameras(count, 0.35, size, 30.0, seed=0)
    mesh = trimesh.creation.box([0.04, 0.09, 0.025])
    vertices, faces = torch.as_tensor(mesh.vertices), torch.as_tensor(mesh.faces)
    with Rasterizer(vertices, faces, size, size, face_ids=False) as raster:
        masks = torch.stack([torch.as_tensor(raster.depth(cameras.intrinsics[k], cameras.world_to_camera[k]) > 0)
                             for k in range(count)])
    names = tuple(f"view_{k:03d}.exr" for k in range(count))
    return SimpleNamespace(masks=masks, cameras=cameras, names=names), vertices, faces


def test_agreement_refuses_another_frame_and_names_swapped_photos():
    capture, vertices, faces = box_capture()
    assert mask_agreement(vertices, faces, capture).problem("mesh.ply") is None
    message = mask_agreement(vertices * 1000, faces, capture).problem("init.path=big.ply", "m")
    assert message.startswith("init.path=big.ply: the mesh's silhouettes do not match the masks (median IoU 0.")
    assert "millimetres for metres?" in message and "(metres, the axes of sparse/0)?" in message
    shifted = mask_agreement(vertices + torch.tensor([0.0, 0.045, 0.0], dtype=vertices.dtype), faces, capture)
    assert "another origin or up axis?" in shifted.problem("mesh.ply")
    turned = vertices @ torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=vertices.dtype).T
    assert "median IoU" in mask_agreement(turned, faces, capture).problem("mesh.ply")
    swapped = capture.cameras.world_to_camera.clone()
    swapped[[2, 9]] = swapped[[9, 2]]
    capture.cameras = type(capture.cameras)(capture.cameras.intrinsics, swapped, 64, 64)
    agreement = mask_agreement(vertices, faces, capture)
    assert agreement.far_photos() == ("view_002.exr", "view_009.exr") and agreement.median == 1.0
    assert "view_002.exr, view_009.exr" in agreement.problem("mesh.ply") and "their poses" in \
        agreement.problem("mesh.ply")


def test_at_most_views_photos_with_informative_masks_are_measured():
    capture, vertices, faces = box_capture(count=20, size=32)
    capture.masks[5] = False                                                # an empty mask: not measured
    agreement = mask_agreement(vertices, faces, capture, views=8)
    assert len(agreement.names) == 8 and "view_005.exr" not in agreement.names
    assert agreement.names[0] == "view_000.exr" and agreement.names[-1] == "view_019.exr"


def test_masks_are_informative_by_the_rule_of_informative_masks():
    from svflash.geometry.silhouette import informative_masks

    capture, vertices, faces = box_capture(count=6, size=32)
    boxes = capture.masks.clone()
    for name, masks in (("boxes", boxes), ("all object", torch.ones_like(boxes)), ("empty", torch.zeros_like(boxes)),
                        ("half empty", torch.cat([boxes[:3], torch.zeros_like(boxes[3:])])),
                        ("four of six", torch.cat([boxes[:4], torch.ones_like(boxes[4:])]))):
        capture.masks = masks
        checked = mask_agreement(vertices, faces, capture) is not None
        assert checked == informative_masks(masks) == (name in ("boxes", "four of six")), name


def test_only_a_start_mesh_from_a_file_is_checked_and_the_switch_turns_it_off():
    from omegaconf import OmegaConf

    from svflash.errors import UserError
    from svflash.pipeline import NEUTRAL_KEYS, _check_start_mesh
    from svflash.types import State

    capture, vertices, faces = box_capture()
    capture.source, capture.units = "", "m"
    big = State(vertices=vertices * 1000, faces=faces, info={"init_mesh": "/somewhere/mesh.ply"})
    cfg = OmegaConf.create({"pipeline": {"check_init_silhouettes": True}, "init": {"name": "mesh", "path": ""}})
    with pytest.raises(UserError, match=r"^/somewhere/mesh.ply: .*pipeline.check_init_silhouettes=false skips"):
        _check_start_mesh(cfg, capture, big)
    assert _check_start_mesh(cfg, capture, big.replace(info={})) == {}      # a hull, or MVS: not from a file
    off = OmegaConf.merge(cfg, {"pipeline": {"check_init_silhouettes": False}})
    assert _check_start_mesh(off, capture, big) == {}
    assert _check_start_mesh(cfg, capture, big.replace(vertices=vertices)) == {"mask_iou": 1.0,
                                                                                "mask_iou_photos": 12}
    assert "pipeline.check_init_silhouettes" in NEUTRAL_KEYS                # a check: the same result


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished short init=mesh run of a copy of tests/data/bumpy_sphere."""
    root = tmp_path_factory.mktemp("mask_agreement")
    capture = shutil.copytree(BUMPY, root / "capture")
    assert main(["run", f"capture={capture}", f"output={root / 'out'}", *RUN]) == 0
    return root / "out"


def test_the_correct_capture_runs_and_records_its_iou(finished):
    metrics = json.loads((finished / "metrics.json").read_text())
    assert metrics["init"]["mask_iou"] == 1.0 and metrics["init"]["mask_iou_photos"] == 30   # every photo
    # the switch is not part of the fingerprint: the finished run is found again
    assert main(["run", f"capture={finished.parent / 'capture'}", f"output={finished}", *RUN,
                 "pipeline.check_init_silhouettes=false"]) == 0
    assert "already holds the finished result" in (finished / "svflash.log").read_text()


def swap_poses(model: Path, first: str, second: str) -> None:
    """Swap the poses of two photos in a text model (their names in images.txt)."""
    path = model / "images.txt"
    lines = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 10 and not line.startswith("#"):
            parts[9] = {first: second, second: first}.get(parts[9], parts[9])
            line = " ".join(parts)
        lines.append(line)
    path.write_text("\n".join(lines) + "\n")


def scale_mesh(capture: Path) -> Path:
    from svflash.io.result import load_mesh, save_mesh

    mesh = load_mesh(capture / "mesh.ply")
    save_mesh(capture / "mesh.ply", torch.as_tensor(mesh["vertices"]) * 1000, torch.as_tensor(mesh["faces"]))  # mm
    return capture / "mesh.ply"


@pytest.mark.parametrize("broken", ["mesh x1000", "two swapped poses"])
def test_a_mesh_in_another_frame_or_swapped_poses_stop_in_one_line(broken, finished, tmp_path, capsys):
    capture = shutil.copytree(BUMPY, tmp_path / "capture")
    out = shutil.copytree(finished, tmp_path / "out")
    if broken == "mesh x1000":
        named = [str(scale_mesh(capture)), "median IoU 0.2", "millimetres for metres?", "(metres, the axes of"]
    else:
        swap_poses(capture / "sparse" / "0", "view_002.exr", "view_017.exr")
        named = [str(capture / "sparse" / "0"), "view_002.exr, view_017.exr", "their poses"]
    skip = (".hydra/", "svflash.log")                                       # the job's own records
    before = snapshot(out, skip)
    capsys.readouterr()
    status = main(["run", f"capture={capture}", f"output={out}", *RUN, "pipeline.resume=false"])
    captured = capsys.readouterr()
    assert status == 2, captured.err[-2000:]
    lines = error_lines(captured.err)
    assert len(lines) == 1 and lines[0].startswith("svflash: error: "), lines
    assert all(text in lines[0] for text in named + ["pipeline.check_init_silhouettes=false"]), lines[0]
    assert "Traceback" not in captured.err + captured.out
    assert snapshot(out, skip) == before and not (out / ".previous_run").exists()
