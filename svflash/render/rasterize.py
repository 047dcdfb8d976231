"""Headless rasterisation with pyrender: depth maps and face-id maps of a mesh.

The OpenGL platform is chosen before OpenGL is imported: ``PYOPENGL_PLATFORM`` if the user
set it, else ``SVFLASH_GL`` (``egl`` or ``osmesa``), else EGL when a GPU render node is
present and OSMesa (exact, single-sampled) when libOSMesa is installed, else EGL. Face ids
are rendered with multisampling off on every platform, so ids are never blended.
"""
from __future__ import annotations

import contextlib
import ctypes.util
import glob
import os
from typing import Optional, Tuple

import numpy as np
from torch import Tensor

__all__ = ["choose_platform", "Rasterizer", "opencv_to_opengl_pose", "decode_face_ids"]

PLATFORMS = ("egl", "osmesa")


def choose_platform(requested: Optional[str] = None) -> str:
    """Pick and export the PyOpenGL platform (must run before OpenGL is imported)."""
    current = os.environ.get("PYOPENGL_PLATFORM")
    if current:
        if requested and requested != "auto" and requested != current:
            raise RuntimeError(f"PYOPENGL_PLATFORM is already {current!r}; cannot switch to {requested!r} "
                               "in this process (unset it or set observe.platform to match)")
        return current
    choice = requested if requested and requested != "auto" else os.environ.get("SVFLASH_GL", "auto")
    if choice == "auto":
        gpu = bool(glob.glob("/dev/nvidia[0-9]*"))
        choice = "egl" if gpu or ctypes.util.find_library("OSMesa") is None else "osmesa"
    if choice not in PLATFORMS:
        raise ValueError(f"OpenGL platform {choice!r} is not one of {', '.join(PLATFORMS)}")
    os.environ["PYOPENGL_PLATFORM"] = choice
    return choice


def opencv_to_opengl_pose(world_to_camera: np.ndarray) -> np.ndarray:
    """Camera-to-world pose in OpenGL axes (y up, z back) from an OpenCV world-to-camera."""
    camera_to_world = np.linalg.inv(world_to_camera)
    return camera_to_world @ np.diag([1.0, -1.0, -1.0, 1.0])


def encode_face_colours(num_faces: int) -> np.ndarray:
    """``(F, 4)`` float RGBA colours encoding face index + 1 in 24 bits (0 = background)."""
    ids = np.arange(1, num_faces + 1, dtype=np.int64)
    rgb = np.stack([(ids >> 16) & 255, (ids >> 8) & 255, ids & 255], axis=-1).astype(np.float32) / 255.0
    return np.concatenate([rgb, np.ones((num_faces, 1), np.float32)], axis=-1)


def decode_face_ids(colour: np.ndarray) -> np.ndarray:
    """``(H, W)`` face index (-1 = background) from an ``(H, W, 3)`` uint8 face-id render."""
    colour = colour.astype(np.int64)
    return ((colour[..., 0] << 16) | (colour[..., 1] << 8) | colour[..., 2]) - 1


@contextlib.contextmanager
def _no_multisampling():
    """pyrender enables GL_MULTISAMPLE for colour passes; keep it off so ids stay exact."""
    import pyrender.renderer as renderer_module
    from OpenGL.GL import GL_MULTISAMPLE, glDisable

    original = renderer_module.glEnable

    def enable(capability):
        if capability == GL_MULTISAMPLE:
            glDisable(GL_MULTISAMPLE)
        else:
            original(capability)

    renderer_module.glEnable = enable
    try:
        yield
    finally:
        renderer_module.glEnable = original


class Rasterizer:
    """Renders depth and face ids of one mesh for many cameras.

    Args:
        vertices: ``(P, 3)`` world positions; faces: ``(F, 3)`` long.
        width, height: image size.
        platform: ``auto``, ``egl`` or ``osmesa``.
        face_ids: False for a depth-only rasterizer (shared vertices, no id colours: less
            memory; ``face_ids()`` is then unavailable).
    """

    def __init__(self, vertices, faces, width: int, height: int, platform: str = "auto", face_ids: bool = True):
        self.platform = choose_platform(platform)
        import pyrender
        import trimesh

        self.width, self.height = int(width), int(height)
        vertices = _as_numpy(vertices, np.float32)
        faces = _as_numpy(faces, np.int64)
        self.num_faces = len(faces)
        self.has_face_ids = face_ids
        if face_ids:  # one vertex per face corner, so a flat per-face colour is exact
            corners = vertices[faces].reshape(-1, 3)
            corner_faces = np.arange(len(corners)).reshape(-1, 3)
            colours = np.repeat(encode_face_colours(len(faces)), 3, axis=0)
            mesh = trimesh.Trimesh(corners, corner_faces, vertex_colors=colours, process=False)
        else:
            mesh = trimesh.Trimesh(vertices, faces, process=False)
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[1.0, 1.0, 1.0])
        # double-sided: back faces occlude too (open meshes, holes), nothing is culled
        render_mesh = pyrender.Mesh.from_trimesh(mesh, smooth=False)
        for primitive in render_mesh.primitives:
            primitive.material.doubleSided = True
        self._scene.add(render_mesh)
        near, far = _depth_range(vertices)
        self._near, self._far = near, far
        self._camera_node = None
        self._renderer = pyrender.OffscreenRenderer(self.width, self.height)
        self._pyrender = pyrender

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _set_camera(self, intrinsics: np.ndarray, world_to_camera: np.ndarray) -> None:
        centre = np.linalg.inv(world_to_camera)[:3, 3]
        near, far = _camera_depth_range(centre, self._near, self._far)
        camera = self._pyrender.IntrinsicsCamera(fx=intrinsics[0, 0], fy=intrinsics[1, 1], cx=intrinsics[0, 2],
                                                 cy=intrinsics[1, 2], znear=near, zfar=far)
        if self._camera_node is not None:
            self._scene.remove_node(self._camera_node)
        self._camera_node = self._scene.add(camera, pose=opencv_to_opengl_pose(world_to_camera))

    def depth(self, intrinsics, world_to_camera) -> np.ndarray:
        """``(H, W)`` float32 camera-space depth z (0 where no surface); back faces included
        (pyrender's depth-only pass always culls them, so a flat colour pass is used)."""
        self._set_camera(_as_numpy(intrinsics, np.float64), _as_numpy(world_to_camera, np.float64))
        flags = self._pyrender.RenderFlags.FLAT | self._pyrender.RenderFlags.SKIP_CULL_FACES
        _, depth = self._renderer.render(self._scene, flags=flags)
        return depth

    def face_ids(self, intrinsics, world_to_camera) -> Tuple[np.ndarray, np.ndarray]:
        """``(H, W)`` int64 face index (-1 = background) and ``(H, W)`` depth."""
        if not self.has_face_ids:
            raise RuntimeError("this Rasterizer was made with face_ids=False")
        self._set_camera(_as_numpy(intrinsics, np.float64), _as_numpy(world_to_camera, np.float64))
        flags = self._pyrender.RenderFlags.FLAT | self._pyrender.RenderFlags.RGBA | \
            self._pyrender.RenderFlags.SKIP_CULL_FACES
        with _no_multisampling():
            colour, depth = self._renderer.render(self._scene, flags=flags)
        ids = decode_face_ids(colour[..., :3])
        ids[(ids >= self.num_faces) | (depth <= 0)] = -1
        return ids, depth


def _depth_range(vertices: np.ndarray) -> Tuple[np.ndarray, float]:
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    radius = float(np.linalg.norm(vertices - centre, axis=1).max())
    return centre, max(radius, 1e-6)


def _camera_depth_range(camera_centre: np.ndarray, centre: np.ndarray, radius: float) -> Tuple[float, float]:
    distance = float(np.linalg.norm(camera_centre - centre))
    far = distance + 1.05 * radius
    near = max(distance - 1.05 * radius, far * 1e-4)
    return near, far


def _as_numpy(value, dtype) -> np.ndarray:
    if isinstance(value, Tensor):
        value = value.detach().cpu().numpy()
    return np.ascontiguousarray(np.asarray(value, dtype=dtype))
