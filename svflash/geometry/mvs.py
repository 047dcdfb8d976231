"""Dense multi-view stereo with pycolmap (CUDA builds only): the paper's starting mesh.

METHOD.md's recipe: dense MVS, screened Poisson at depth 7, then subdivision to the working
resolution. pycolmap's ``patch_match_stereo`` exists only in CUDA builds and needs a GPU
(``svflash.geometry.cuda_probe.cuda_mvs_available`` probes for both in a subprocess, since the CUDA
build aborts the process on a machine without a GPU). The steps:

1. the capture's photos as 8-bit images COLMAP reads (``sfm_images``), the model's image
   names renamed to them;
2. ``pycolmap.undistort_images`` (a COLMAP dense workspace), ``patch_match_stereo``
   (geometric consistency), ``stereo_fusion`` -> ``fused.ply`` (points with normals);
3. screened Poisson of the fused oriented points at ``depth`` (7), its largest piece
   oriented outward, then ``remesh`` to ``target_vertices``.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Dict, Tuple

import numpy as np

from svflash.errors import UserError

__all__ = ["MvsError", "dense_point_cloud", "mesh_from_points", "dense_mesh"]

log = logging.getLogger(__name__)


class MvsError(UserError, RuntimeError):
    """Dense MVS could not produce a surface."""


def _renamed_model(model_dir: Path, names: Dict[str, str], out_dir: Path) -> Path:
    """A copy of the COLMAP model whose image names are the converted photos' names."""
    import pycolmap

    reconstruction = pycolmap.Reconstruction(str(model_dir))
    converted = {original: new for new, original in names.items()}
    for image in reconstruction.images.values():
        if image.name not in converted:
            raise MvsError(f"{model_dir}: photo {image.name!r} of the model is not in images/")
        image.name = converted[image.name]
    out_dir.mkdir(parents=True, exist_ok=True)
    reconstruction.write_text(str(out_dir))
    return out_dir


def read_oriented_points(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """``(N, 3)`` points and ``(N, 3)`` normals of a PLY point cloud (pymeshlab)."""
    import pymeshlab

    mesh_set = pymeshlab.MeshSet()
    mesh_set.load_new_mesh(str(path))
    mesh = mesh_set.current_mesh()
    points = np.asarray(mesh.vertex_matrix(), np.float64)
    normals = np.asarray(mesh.vertex_normal_matrix(), np.float64)
    return points, normals


def dense_point_cloud(capture_dir: str | Path, work_dir: str | Path, colour_space: str = "srgb",
                      max_image_size: int = -1) -> Tuple[np.ndarray, np.ndarray, dict]:
    """Fused MVS points ``(N, 3)`` and normals ``(N, 3)`` of a posed capture, in its frame.

    Writes the COLMAP dense workspace under ``work_dir``. Needs a CUDA build of pycolmap and a
    GPU; returns also a dict of timings and counts.
    """
    import pycolmap

    from svflash.geometry.sfm import sfm_images
    from svflash.io.capture import list_images
    from svflash.io.colmap import find_model_dir

    capture_dir, work_dir = Path(capture_dir), Path(work_dir)
    model_dir = find_model_dir(capture_dir)
    if model_dir is None:
        raise MvsError(f"{capture_dir}: no COLMAP model (sparse/0) to run dense MVS from")
    seconds = {}
    tick = time.perf_counter()
    wanted = {image.name for image in pycolmap.Reconstruction(str(model_dir)).images.values()}
    files = [f for f in list_images(capture_dir / "images") if f.name in wanted]
    names = sfm_images(files, work_dir / "mvs_images", colour_space)
    renamed = _renamed_model(Path(model_dir), names, work_dir / "mvs_model")
    seconds["convert"] = time.perf_counter() - tick
    dense = work_dir / "dense"
    tick = time.perf_counter()
    undistort = pycolmap.UndistortCameraOptions()
    undistort.max_image_size = int(max_image_size)
    pycolmap.undistort_images(str(dense), str(renamed), str(work_dir / "mvs_images"), undistort_options=undistort)
    seconds["undistort"] = time.perf_counter() - tick
    tick = time.perf_counter()
    pycolmap.patch_match_stereo(str(dense))
    seconds["patch_match"] = time.perf_counter() - tick
    tick = time.perf_counter()
    fused = dense / "fused.ply"
    pycolmap.stereo_fusion(str(fused), str(dense))
    seconds["fusion"] = time.perf_counter() - tick
    if not fused.is_file():
        raise MvsError(f"stereo fusion wrote no {fused}")
    points, normals = read_oriented_points(fused)
    if len(points) < 100:
        raise MvsError(f"dense MVS fused only {len(points)} points from {len(files)} photos: the object needs "
                       "texture and overlapping views; use init=visual_hull")
    return points, normals, {"mvs_points": int(len(points)), "mvs_seconds": seconds}


def mesh_from_points(points: np.ndarray, normals: np.ndarray, depth: int = 7, target_vertices: int = 40000,
                     screening: float = 4.0, threads: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """Screened Poisson (``depth``) of oriented points, largest piece, outward, remeshed to
    about ``target_vertices`` (METHOD.md's start mesh). float64 vertices, int64 faces."""
    from svflash.geometry.start_mesh import poisson_start_mesh

    vertices, faces = poisson_start_mesh(points, normals, depth, target_vertices, screening=screening,
                                         threads=threads)
    if len(faces) == 0:
        raise MvsError(f"screened Poisson (depth {depth}) made no surface from {len(points)} MVS points")
    return vertices, faces


def dense_mesh(capture_dir: str | Path, work_dir: str | Path, depth: int = 7, target_vertices: int = 40000,
               colour_space: str = "srgb") -> Tuple[np.ndarray, np.ndarray, dict]:
    """``dense_point_cloud`` then ``mesh_from_points``; returns vertices, faces and facts."""
    points, normals, info = dense_point_cloud(capture_dir, work_dir, colour_space)
    vertices, faces = mesh_from_points(points, normals, depth, target_vertices)
    log.info("dense MVS: %d fused points -> %d vertices", len(points), len(vertices))
    return vertices, faces, info
