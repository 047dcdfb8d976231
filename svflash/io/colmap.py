"""COLMAP models (text or binary) read and written with pycolmap."""
from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Sequence

import numpy as np

from svflash.errors import UserError

__all__ = ["ColmapError", "CameraPose", "read_model", "read_points", "write_model", "find_model_dir",
           "check_binary_model"]

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
DISTORTED_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


class ColmapError(UserError, ValueError):
    """A COLMAP model is missing or cannot be used."""


@dataclass(frozen=True)
class CameraPose:
    """One registered image: ``intrinsics`` (3, 3), ``world_to_camera`` (4, 4), size."""
    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    width: int
    height: int

    @property
    def centre(self) -> np.ndarray:
        """``(3,)`` the camera centre in the world frame."""
        from svflash.types import camera_centres

        return camera_centres(self.world_to_camera)


MODEL_PARTS = ("cameras", "images", "points3D")


def _model_parts(directory: Path) -> set:
    """Which of cameras, images, points3D ``directory`` holds (as .txt or .bin)."""
    return {part for part in MODEL_PARTS if any((directory / f"{part}.{ext}").is_file() for ext in ("txt", "bin"))}


def find_model_dir(root: Path) -> Path | None:
    """``root/sparse/0`` or ``root/sparse`` if it holds a model, else None. A model with some of
    its files missing (or an empty ``sparse/0``) is an error naming what is missing, not "no
    model": SfM must not run over a model the user meant to give."""
    for candidate in (root / "sparse" / "0", root / "sparse", root):
        parts = _model_parts(candidate)
        meant = bool(parts) if candidate == root else (bool(parts) or candidate.name == "0" and candidate.is_dir())
        if not meant:
            continue
        missing = [part for part in MODEL_PARTS if part not in parts]
        if missing:
            raise ColmapError(f"{candidate}: incomplete COLMAP model, {', '.join(f'{m}.txt/.bin' for m in missing)} "
                              "missing; add them (COLMAP writes all three), or remove the folder to run SfM")
        return candidate
    return None


def _intrinsics(camera, model_dir: Path, image_name: str) -> np.ndarray:
    model = camera.model.name
    params = np.asarray(camera.params, dtype=np.float64)
    if model in DISTORTED_MODELS:
        distortion = params[3:] if model.startswith("SIMPLE") or model == "RADIAL" else params[4:]
        if np.abs(distortion).max(initial=0.0) > 1e-9:
            raise ColmapError(
                f"{model_dir}: camera {camera.camera_id} of {image_name} is {model} with lens distortion; "
                "svflash needs undistorted photos: run `colmap image_undistorter` and use its output")
    elif model not in PINHOLE_MODELS:
        raise ColmapError(f"{model_dir}: camera model {model} of {image_name} is not supported; "
                          f"use one of {', '.join(PINHOLE_MODELS + DISTORTED_MODELS)}")
    matrix = np.asarray(camera.calibration_matrix(), dtype=np.float64)
    if not np.isfinite(params).all() or matrix[0, 0] <= 0 or matrix[1, 1] <= 0 or \
            min(int(camera.width), int(camera.height)) <= 0:
        raise ColmapError(f"{model_dir}: camera {camera.camera_id} of {image_name} has invalid intrinsics "
                          f"(size {camera.width}x{camera.height}, parameters {params.tolist()}): the focal length "
                          "must be positive and every value finite")
    return matrix


def _check_pose(model_dir: Path, image_name: str, quaternion: np.ndarray, translation: np.ndarray) -> None:
    """A pose's rotation must be a unit quaternion (a zero one would be read as no rotation)
    and its numbers finite."""
    from svflash.types import MAX_COORDINATE

    norm = float(np.linalg.norm(quaternion))
    if not (np.isfinite(quaternion).all() and np.isfinite(translation).all()) or \
            np.abs(translation).max() > MAX_COORDINATE:
        raise ColmapError(f"{model_dir}: the pose of {image_name} has NaN, infinite or absurd values "
                          f"(translation {translation.tolist()}); re-run SfM or fix it")
    if abs(norm - 1.0) > 1e-3:
        raise ColmapError(f"{model_dir}: the rotation of {image_name} is not a unit quaternion (norm {norm:.4g}: "
                          "QW QX QY QZ must have length 1); re-run SfM or fix the pose")


class _BinaryFile:
    """A cursor over a binary model file that refuses to read past its end."""

    def __init__(self, path: Path):
        self.path, self.data, self.at = path, path.read_bytes(), 0

    def fail(self, what: str):
        raise ColmapError(f"{self.path}: truncated or damaged ({what} at byte {self.at} of {len(self.data)}); "
                          "export the model again (e.g. `colmap model_converter`)")

    def skip(self, size: int, what: str) -> None:
        if size < 0 or self.at + size > len(self.data):
            self.fail(what)
        self.at += size

    def read(self, layout: str, what: str) -> tuple:
        size = struct.calcsize("<" + layout)
        if self.at + size > len(self.data):
            self.fail(what)
        values = struct.unpack_from("<" + layout, self.data, self.at)
        self.at += size
        return values

    def count(self, layout: str, least_bytes: int, what: str) -> int:
        """A record count, no larger than the bytes left can hold (``least_bytes`` per record)."""
        (number,) = self.read(layout, f"the number of {what}")
        if number * least_bytes > len(self.data) - self.at:
            self.fail(f"{number} {what} cannot fit")
        return number

    def name(self) -> None:
        end = self.data.find(b"\0", self.at)
        if end < 0:
            self.fail("an image name without its end")
        self.at = end + 1

    def finish(self) -> None:
        if self.at != len(self.data):
            self.fail(f"{len(self.data) - self.at} bytes after the last record")


def _camera_parameter_counts() -> Dict[int, int]:
    import pycolmap

    counts = {}
    for member in pycolmap.CameraModelId.__members__.values():
        if int(member) >= 0:
            counts[int(member)] = len(pycolmap.Camera.create_from_model_id(1, member, 1.0, 1, 1).params)
    return counts


def check_binary_model(model_dir: Path) -> None:
    """Walk every ``.bin`` file of a COLMAP model and check that its records fit the file
    exactly: pycolmap's reader loops forever on some truncated files and silently reads
    others (a truncated camera gets parameters of 0)."""
    parameters = None
    for part in ("rigs", "cameras", "frames", "images", "points3D"):
        path = model_dir / f"{part}.bin"
        if not path.is_file():
            continue
        stream = _BinaryFile(path)
        if part == "rigs":
            for _ in range(stream.count("Q", 8, "rigs")):
                _, sensors = stream.read("II", "a rig")
                if sensors > 0:
                    stream.read("iI", "a rig's reference sensor")
                for _ in range(max(0, sensors - 1)):
                    *_, posed = stream.read("iIB", "a rig's sensor")
                    stream.skip(56 if posed else 0, "a sensor's pose")
        elif part == "cameras":
            parameters = parameters or _camera_parameter_counts()
            for _ in range(stream.count("Q", 24, "cameras")):
                _, model, _, _ = stream.read("IiQQ", "a camera")
                if model not in parameters:
                    stream.fail(f"camera model id {model} is unknown")
                stream.skip(8 * parameters[model], "a camera's parameters")
        elif part == "frames":
            for _ in range(stream.count("Q", 68, "frames")):
                *_, data_ids = stream.read("II7dI", "a frame")
                stream.skip(16 * data_ids, "a frame's data ids")
        elif part == "images":
            for _ in range(stream.count("Q", 73, "images")):
                stream.read("I7dI", "an image's pose")
                stream.name()
                (points,) = stream.read("Q", "an image's number of points")
                stream.skip(24 * points, "an image's points")
        else:
            for _ in range(stream.count("Q", 51, "points")):
                *_, track = stream.read("Q3d3BdQ", "a point")
                stream.skip(8 * track, "a point's track")
        stream.finish()


def _read_reconstruction(model_dir: Path):
    """``pycolmap.Reconstruction`` of a COLMAP model folder (text or binary), checked first."""
    import pycolmap

    check_binary_model(model_dir)
    both = [name for name in ("cameras", "images", "points3D")
            if (model_dir / f"{name}.bin").is_file() and (model_dir / f"{name}.txt").is_file()]
    if both:
        raise ColmapError(f"{model_dir}: holds both {both[0]}.bin and {both[0]}.txt; COLMAP reads the .bin and "
                          "ignores the text (an edit there would be lost): keep one form, remove the other")
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as error:
        raise ColmapError(f"{model_dir}: not a readable COLMAP model ({error}); "
                          "it needs cameras, images and points3D as .txt or .bin") from error


def read_model(model_dir: str | Path) -> Dict[str, CameraPose]:
    """Registered images of a COLMAP model (text or binary) by image name."""
    model_dir = Path(model_dir)
    reconstruction = _read_reconstruction(model_dir)
    poses = {}
    for image in reconstruction.images.values():
        if hasattr(image, "has_pose") and not image.has_pose:
            continue
        if image.name in poses:
            raise ColmapError(f"{model_dir}: lists {image.name} twice, with two poses; keep one entry per photo")
        camera = reconstruction.cameras[image.camera_id]
        pose = image.cam_from_world()
        _check_pose(model_dir, image.name, np.asarray(pose.rotation.quat, dtype=np.float64),
                    np.asarray(pose.translation, dtype=np.float64))
        world_to_camera = np.eye(4)
        world_to_camera[:3, :] = np.asarray(pose.matrix(), dtype=np.float64)
        poses[image.name] = CameraPose(_intrinsics(camera, model_dir, image.name), world_to_camera,
                                       int(camera.width), int(camera.height))
    return poses


def read_points(model_dir: str | Path) -> np.ndarray:
    """The sparse points ``(N, 3)`` float64 of a COLMAP model (text or binary), world frame."""
    reconstruction = _read_reconstruction(Path(model_dir))
    points = [point.xyz for point in reconstruction.points3D.values()]
    return np.asarray(points, dtype=np.float64).reshape(-1, 3)


def write_model(model_dir: str | Path, names: Sequence[str], intrinsics: np.ndarray,
                world_to_camera: np.ndarray, width: int, height: int, binary: bool = False) -> None:
    """Write PINHOLE cameras (one per image) and poses as a COLMAP model without points.

    Args:
        intrinsics: ``(K, 3, 3)``; world_to_camera: ``(K, 4, 4)``.
    """
    import pycolmap

    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    reconstruction = pycolmap.Reconstruction()
    for index, name in enumerate(names):
        k = np.asarray(intrinsics[index], dtype=np.float64)
        camera = pycolmap.Camera(model="PINHOLE", width=int(width), height=int(height),
                                 params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], camera_id=index + 1)
        reconstruction.add_camera_with_trivial_rig(camera)
        pose = np.asarray(world_to_camera[index], dtype=np.float64)
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(pose[:3, :3]), pose[:3, 3])
        image = pycolmap.Image(name=str(name), camera_id=index + 1, image_id=index + 1)
        reconstruction.add_image_with_trivial_frame(image, rigid)
    if binary:
        reconstruction.write_binary(str(model_dir))
    else:
        reconstruction.write_text(str(model_dir))
