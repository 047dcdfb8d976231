"""The data model: frozen dataclasses of tensors with checked shapes.

``Capture`` (photos as radiance, cameras, flash, masks, split) never changes during a run.
``State`` (mesh, shading normals, basis BRDFs, weights, observations) is replaced, never
mutated: ``dataclasses.replace(state, weights=...)``. Every constructor checks shapes,
devices and dtypes and raises ``ShapeError`` naming the field.

Conventions: cameras are OpenCV/COLMAP (x right, y down, z forward, pixel (0, 0) is the
top-left corner of the image, so pixel j's centre is at j + 0.5); poses are world-to-camera
4x4 matrices. Colours are linear radiance, channels first in images ``(K, C, H, W)``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar, Dict, Optional, Sequence, Union

import torch
from torch import Tensor

from svflash.photo_store import PhotoStore

__all__ = ["ShapeError", "camera_centres", "Cameras", "Flash", "Capture", "Observations", "State", "MAX_COORDINATE"]

# Scene coordinates (vertices, camera translations) beyond this, in any unit, come from a
# damaged file, not from a scene: they would overflow the renderer's depth range.
MAX_COORDINATE = 1e9


class ShapeError(ValueError):
    """A tensor in the data model has the wrong shape, dtype or device."""


def _check(name: str, tensor: Optional[Tensor], shape: Sequence, *, floating=None,
           integer=False, optional=False) -> dict:
    """Check ``tensor`` against ``shape`` (ints, or str names bound consistently).

    Returns the named dimensions it bound with their source, e.g. ``{"K": (72, name)}``.
    """
    if tensor is None:
        if optional:
            return {}
        raise ShapeError(f"{name} is required")
    if not isinstance(tensor, (Tensor, PhotoStore)):
        raise ShapeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if tensor.dim() != len(shape):
        raise ShapeError(f"{name} must have shape {tuple(shape)}, got {tuple(tensor.shape)}")
    sizes: Dict[str, int] = {}
    for dim, want in zip(tensor.shape, shape):
        if isinstance(want, int) and dim != want:
            raise ShapeError(f"{name} must have shape {tuple(shape)}, got {tuple(tensor.shape)}")
        if isinstance(want, str):
            if want in sizes and sizes[want] != dim:
                raise ShapeError(f"{name}: dimension {want} is {dim} here and {sizes[want]} elsewhere")
            sizes[want] = dim
    bound = {key: (value, name) for key, value in sizes.items()}
    if floating and not tensor.is_floating_point():
        raise ShapeError(f"{name} must be a floating-point tensor, got {tensor.dtype}")
    if integer and (tensor.is_floating_point() or tensor.dtype == torch.bool):
        raise ShapeError(f"{name} must be an integer tensor, got {tensor.dtype}")
    return bound


def _merge_dims(owner: str, *bindings: dict) -> dict:
    """Check that named dimensions agree across fields; returns ``{name: size}``.

    A binding maps a dimension name to ``(size, source)`` or to a bare size (source = owner).
    """
    merged: dict = {}
    for binding in bindings:
        for key, value in binding.items():
            size, source = value if isinstance(value, tuple) else (value, owner)
            if key in merged and merged[key][0] != size:
                raise ShapeError(f"{owner}: dimension {key} is {size} in {source} but {merged[key][0]} "
                                 f"in {merged[key][1]}")
            merged.setdefault(key, (size, source))
    return {key: size for key, (size, _) in merged.items()}


def _check_devices(owner: str, obj) -> None:
    devices = {f.name: getattr(obj, f.name).device for f in dataclasses.fields(obj)
               if isinstance(getattr(obj, f.name), Tensor)}
    if len(set(devices.values())) > 1:
        raise ShapeError(f"{owner}: tensors live on different devices: {devices}")


def _convert(obj, device=None, dtype=None):
    """Copy of a dataclass with floating tensors moved to ``device`` / cast to ``dtype``."""
    changes = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, (Tensor, PhotoStore)):
            cast = dtype if (dtype is not None and value.is_floating_point()) else None
            changes[f.name] = value.to(device=device, dtype=cast)
        elif dataclasses.is_dataclass(value) and hasattr(value, "to"):
            changes[f.name] = value.to(device=device, dtype=dtype)
    return dataclasses.replace(obj, **changes)


def camera_centres(world_to_camera):
    """Camera centres ``-R^T t`` in the world frame of OpenCV poses ``(..., 4, 4)`` (or
    ``(..., 3, 4)``), a tensor or a numpy array -> ``(..., 3)`` of the same kind."""
    rotation = world_to_camera[..., :3, :3]
    translation = world_to_camera[..., :3, 3:4]
    return -(rotation.swapaxes(-1, -2) @ translation)[..., 0]


@dataclass(frozen=True)
class Cameras:
    """Pinhole cameras.

    Attributes:
        intrinsics: ``(K, 3, 3)`` calibration matrices (fx, fy, cx, cy in pixels).
        world_to_camera: ``(K, 4, 4)`` rigid transforms, OpenCV convention.
        width, height: image size in pixels (shared by all photos).
    """
    intrinsics: Tensor
    world_to_camera: Tensor
    width: int
    height: int

    def __post_init__(self):
        _merge_dims("Cameras", _check("Cameras.intrinsics", self.intrinsics, ("K", 3, 3), floating=True),
                    _check("Cameras.world_to_camera", self.world_to_camera, ("K", 4, 4), floating=True))
        if self.width <= 0 or self.height <= 0:
            raise ShapeError(f"Cameras: image size must be positive, got {self.width}x{self.height}")
        _check_devices("Cameras", self)

    def __len__(self) -> int:
        return self.intrinsics.shape[0]

    @property
    def centres(self) -> Tensor:
        """``(K, 3)`` camera centres in the world frame."""
        return camera_centres(self.world_to_camera)

    def index(self, which) -> "Cameras":
        return dataclasses.replace(self, intrinsics=self.intrinsics[which],
                                   world_to_camera=self.world_to_camera[which])

    def to(self, device=None, dtype=None) -> "Cameras":
        return _convert(self, device, dtype)


@dataclass(frozen=True)
class Flash:
    """The flash of each photo: a point light rigidly attached to the camera.

    Attributes:
        position: ``(K, 3)`` flash position in the camera frame (scene units).
        intensity: ``(K, C)`` radiant intensity: irradiance at distance d is intensity / d².
        falloff_angles: ``(A,)`` optional angles (radians, from the camera's +z axis) at
            which ``falloff_values`` ``(A,)`` scale the intensity (linear interpolation).
    """
    position: Tensor
    intensity: Tensor
    falloff_angles: Optional[Tensor] = None
    falloff_values: Optional[Tensor] = None

    def __post_init__(self):
        _merge_dims("Flash", _check("Flash.position", self.position, ("K", 3), floating=True),
                    _check("Flash.intensity", self.intensity, ("K", "C"), floating=True))
        bound = _merge_dims("Flash falloff",
                            _check("Flash.falloff_angles", self.falloff_angles, ("A",), floating=True, optional=True),
                            _check("Flash.falloff_values", self.falloff_values, ("A",), floating=True, optional=True))
        if (self.falloff_angles is None) != (self.falloff_values is None):
            raise ShapeError("Flash: falloff_angles and falloff_values go together")
        if bound.get("A", 2) < 2:
            raise ShapeError("Flash: an angular falloff needs at least two samples")
        _check_devices("Flash", self)

    def __len__(self) -> int:
        return self.position.shape[0]

    def index(self, which) -> "Flash":
        return dataclasses.replace(self, position=self.position[which], intensity=self.intensity[which])

    def to(self, device=None, dtype=None) -> "Flash":
        return _convert(self, device, dtype)


def permute_rows_in_place(tensor: Tensor, order: list) -> Tensor:
    """``tensor`` ``(K, ...)`` with row i replaced by the old row ``order[i]`` (a permutation of
    range(K)), in place, following each cycle with one row of extra memory. Returns ``tensor``."""
    done = [False] * len(order)
    for start in range(len(order)):
        if done[start]:
            continue
        done[start] = True
        if order[start] == start:
            continue
        buffer, row = tensor[start].clone(), start
        while order[row] != start:
            tensor[row].copy_(tensor[order[row]])
            row = order[row]
            done[row] = True
        tensor[row].copy_(buffer)
    return tensor


def reordered(rows, order: list):
    """``rows`` (a tensor, reordered in place, or a ``PhotoStore``, whose order is only an index)
    with row i the old row ``order[i]``."""
    if isinstance(rows, PhotoStore):
        return rows[torch.as_tensor(order)]
    return permute_rows_in_place(rows, order)


class _DeviceOfField:
    """``device`` and ``dtype`` of ``Capture`` and ``State``: those of the field that the class
    names in ``_device_field`` (``photos``, ``vertices``)."""
    _device_field: ClassVar[str]

    @property
    def device(self) -> torch.device:
        return getattr(self, self._device_field).device

    @property
    def dtype(self) -> torch.dtype:
        return getattr(self, self._device_field).dtype


@dataclass(frozen=True)
class Capture(_DeviceOfField):
    """K flash photos of one object as linear radiance, with cameras, flash, masks and split.

    Attributes:
        names: K image names (file names as in the COLMAP model, e.g. ``view_000.exr``).
        photos: ``(K, C, H, W)`` linear radiance (exposure and gain already divided out): a tensor,
            or a ``PhotoStore`` (a large capture's photos in a file; ``photos[k]`` reads photo k).
        masks: ``(K, H, W)`` bool, True where the object is.
        cameras: the K cameras.
        flash: the K flashes.
        train: ``(K,)`` bool, True for training photos (the rest are held out).
        confidence: ``(K, H, W)`` optional per-pixel weight in [0, 1] (0 = saturated/unknown); a
            tensor or a ``PhotoStore`` as ``photos``.
        units: scene units (``"m"``, ``"cm"``, ``"mm"`` or ``"unit"``).
        source: the capture directory it was read from ("" if made in memory).
    """
    names: tuple
    photos: Union[Tensor, PhotoStore]
    masks: Tensor
    cameras: Cameras
    flash: Flash
    train: Tensor
    confidence: Optional[Union[Tensor, PhotoStore]] = None
    units: str = "unit"
    source: str = ""
    _device_field = "photos"

    def __post_init__(self):
        object.__setattr__(self, "names", tuple(self.names))
        dims = _merge_dims(
            "Capture",
            _check("Capture.photos", self.photos, ("K", "C", "H", "W"), floating=True),
            _check("Capture.masks", self.masks, ("K", "H", "W")),
            _check("Capture.train", self.train, ("K",)),
            _check("Capture.confidence", self.confidence, ("K", "H", "W"), floating=True, optional=True),
            {"K": (len(self.cameras), "Capture.cameras")}, {"K": (len(self.flash), "Capture.flash")},
            {"K": (len(self.names), "Capture.names")},
            {"H": (self.cameras.height, "Capture.cameras.height"), "W": (self.cameras.width, "Capture.cameras.width")},
            {"C": (self.flash.intensity.shape[1], "Capture.flash.intensity")},
        )
        if self.masks.dtype != torch.bool or self.train.dtype != torch.bool:
            raise ShapeError("Capture.masks and Capture.train must be bool tensors")
        if len(set(self.names)) != len(self.names):
            raise ShapeError("Capture.names must be unique")
        if dims["K"] == 0:
            raise ShapeError("Capture has no photos")
        _check_devices("Capture", self)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def test(self) -> Tensor:
        return ~self.train

    def subset(self, which: Tensor) -> "Capture":
        """The capture restricted to photos ``which`` (bool ``(K,)`` or indices). Consecutive
        ascending photos (``train_first``'s training photos) are views of these tensors, not copies."""
        index = which.nonzero().squeeze(-1) if which.dtype == torch.bool else which
        index_list = index.tolist()
        rows: Union[Tensor, slice] = index
        if index_list and index_list == list(range(index_list[0], index_list[-1] + 1)):
            rows = slice(index_list[0], index_list[-1] + 1)
        return dataclasses.replace(
            self, names=tuple(self.names[i] for i in index_list), photos=self.photos[rows],
            masks=self.masks[rows], cameras=self.cameras.index(index), flash=self.flash.index(index),
            train=self.train[index],
            confidence=None if self.confidence is None else self.confidence[rows])

    def train_first(self) -> "Capture":
        """The same photos with the training ones first (each group in its order), so that
        ``subset(train)`` is a view. The photo and confidence tensors are reordered in place
        (``permute_rows_in_place``: one photo of extra memory): this capture must not be used after."""
        order = torch.cat([self.train.nonzero().squeeze(-1), (~self.train).nonzero().squeeze(-1)]).cpu()
        order_list = order.tolist()
        if order_list == list(range(len(self))):
            return self
        photos, confidence = (reordered(self.photos, order_list),
                              None if self.confidence is None else reordered(self.confidence, order_list))
        index = order.to(self.train.device)
        return dataclasses.replace(
            self, names=tuple(self.names[i] for i in order_list), photos=photos, masks=self.masks[index],
            cameras=self.cameras.index(index.to(self.cameras.intrinsics.device)),
            flash=self.flash.index(index.to(self.flash.position.device)), train=self.train[index],
            confidence=confidence)

    def with_split(self, train: Tensor) -> "Capture":
        return dataclasses.replace(self, train=train.to(self.device))

    def to(self, device=None, dtype=None) -> "Capture":
        return _convert(self, device, dtype)


@dataclass(frozen=True)
class Observations:
    """Packed ragged observations of mesh vertices in photos (no dense K x P array).

    Row n says that vertex ``vertex[n]`` is visible in photo ``photo[n]``; rows are sorted by
    vertex, then photo. All directions are unit vectors in the world frame.

    Attributes:
        vertex: ``(N,)`` long vertex index.
        photo: ``(N,)`` long photo index (into the capture's photos).
        pixel: ``(N, 2)`` projected pixel position (x, y), pixel centres at +0.5.
        radiance: ``(N, C)`` bilinearly sampled photo radiance.
        light: ``(N, 3)`` unit direction from the vertex to the flash.
        view: ``(N, 3)`` unit direction from the vertex to the camera centre.
        light_distance: ``(N,)`` flash-to-vertex distance d.
        irradiance: ``(N, C)`` flash irradiance at the vertex: intensity · falloff / d².
        cos_light: ``(N,)`` cosine between the geometric normal and ``light``.
        cos_view: ``(N,)`` cosine between the geometric normal and ``view``.
        confidence: ``(N,)`` weight in [0, 1] of the sample (1 unless the photo says less).
        num_vertices, num_photos: sizes of the indexed sets.
    """
    vertex: Tensor
    photo: Tensor
    pixel: Tensor
    radiance: Tensor
    light: Tensor
    view: Tensor
    light_distance: Tensor
    irradiance: Tensor
    cos_light: Tensor
    cos_view: Tensor
    confidence: Tensor
    num_vertices: int
    num_photos: int

    def __post_init__(self):
        _merge_dims(
            "Observations",
            _check("Observations.vertex", self.vertex, ("N",), integer=True),
            _check("Observations.photo", self.photo, ("N",), integer=True),
            _check("Observations.pixel", self.pixel, ("N", 2), floating=True),
            _check("Observations.radiance", self.radiance, ("N", "C"), floating=True),
            _check("Observations.light", self.light, ("N", 3), floating=True),
            _check("Observations.view", self.view, ("N", 3), floating=True),
            _check("Observations.light_distance", self.light_distance, ("N",), floating=True),
            _check("Observations.irradiance", self.irradiance, ("N", "C"), floating=True),
            _check("Observations.cos_light", self.cos_light, ("N",), floating=True),
            _check("Observations.cos_view", self.cos_view, ("N",), floating=True),
            _check("Observations.confidence", self.confidence, ("N",), floating=True),
        )
        _check_devices("Observations", self)

    def __len__(self) -> int:
        return self.vertex.shape[0]

    def counts_per_vertex(self) -> Tensor:
        """``(P,)`` number of observations of each vertex."""
        return torch.bincount(self.vertex, minlength=self.num_vertices)

    def offsets(self) -> Tensor:
        """``(P + 1,)`` start of each vertex's rows (rows are sorted by vertex)."""
        counts = self.counts_per_vertex()
        return torch.cat([counts.new_zeros(1), counts.cumsum(0)])

    def select(self, rows: Tensor) -> "Observations":
        """The observations in ``rows`` (bool ``(N,)`` or indices), order kept."""
        changes = {f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self)
                   if isinstance(getattr(self, f.name), Tensor)}
        return dataclasses.replace(self, **changes)

    def in_photos(self, photos: Tensor) -> "Observations":
        """The observations made in the photos where bool ``photos`` ``(K,)`` is True."""
        return self.select(photos.to(self.photo.device)[self.photo])

    def to(self, device=None, dtype=None) -> "Observations":
        return _convert(self, device, dtype)


@dataclass(frozen=True)
class State(_DeviceOfField):
    """What the pipeline estimates. Replaced, never mutated.

    Attributes:
        vertices: ``(P, 3)`` mesh vertex positions (world frame).
        faces: ``(F, 3)`` long triangle indices, counter-clockwise seen from outside.
        normals: ``(P, 3)`` optional shading normals (unit); geometric normals when None.
        basis: ``(B, C, M + 1)`` optional basis BRDFs: ``[..., 0]`` = ρd,
            ``[..., 1:]`` = ρs·F·D at the M NDF nodes (see ``svflash.brdf``).
        weights: ``(P, B)`` optional blending weights (on the simplex).
        observations: optional packed observations of the current mesh.
        iteration: how many alternation iterations produced this state.
        brdf_model: the options ``basis`` was fitted with, as the brdf stage recorded them
            (``fresnel``, ``ior``, ``cutoff_degrees``, optionally ``diffuse_bases``, ``retro``;
            ``svflash.brdf.BrdfModel.as_dict``): a plain dict, kept as it is by ``basis.json``
            and checkpoints; ``BrdfModel.of(state)`` reads it (checked). Empty means the
            defaults (constant F, 60 degrees).
        info: facts of the last stage that ran (counts, flags) for logs and metrics; the
            pipeline empties it before each stage.
    """
    vertices: Tensor
    faces: Tensor
    normals: Optional[Tensor] = None
    basis: Optional[Tensor] = None
    weights: Optional[Tensor] = None
    observations: Optional[Observations] = None
    iteration: int = 0
    brdf_model: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    _device_field = "vertices"

    def __post_init__(self):
        dims = _merge_dims(
            "State",
            _check("State.vertices", self.vertices, ("P", 3), floating=True),
            _check("State.faces", self.faces, ("F", 3), integer=True),
            _check("State.normals", self.normals, ("P", 3), floating=True, optional=True),
            _check("State.basis", self.basis, ("B", "C", "M1"), floating=True, optional=True),
            _check("State.weights", self.weights, ("P", "B"), floating=True, optional=True),
        )
        if self.observations is not None and self.observations.num_vertices != dims["P"]:
            raise ShapeError(f"State.observations index {self.observations.num_vertices} vertices, "
                             f"the mesh has {dims['P']}")
        if self.faces.numel() and (int(self.faces.min()) < 0 or int(self.faces.max()) >= dims["P"]):
            raise ShapeError(f"State.faces index vertices outside 0..{dims['P'] - 1}")
        _check_devices("State", self)

    @property
    def num_vertices(self) -> int:
        return self.vertices.shape[0]

    def geometric_normals(self) -> Tensor:
        """``(P, 3)`` area-weighted unit vertex normals of the mesh."""
        from svflash.geometry.mesh import vertex_normals
        return vertex_normals(self.vertices, self.faces)

    def shading_normals(self) -> Tensor:
        """``(P, 3)`` the shading normals, or the geometric normals when none are set."""
        return self.normals if self.normals is not None else self.geometric_normals()

    def replace(self, **changes) -> "State":
        return dataclasses.replace(self, **changes)

    def to(self, device=None, dtype=None) -> "State":
        return _convert(self, device, dtype)
