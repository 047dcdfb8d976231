"""Per-pixel rendering of a reconstruction: pyrender face ids + exact barycentrics + torch
shading with the package's BRDF, for any cameras and point lights.

Also the photometric error that the pipeline reports (train/test RMSE) and its stop rule
uses: the same renderer compared with the photos inside the masks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Iterable, Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from svflash.brdf.options import BrdfModel
from svflash.geometry.mesh import safe_normalize
from svflash.types import Capture, State, camera_centres

__all__ = ["PointLight", "SurfacePoints", "pixel_rays", "ray_triangle_barycentrics",
           "visible_surface", "point_light_rays", "shade_direct", "supersampled_camera", "box_downsample",
           "check_supersample", "render_view", "render_capture_views", "photometric_error"]


@dataclass(frozen=True)
class PointLight:
    """A point light in the world frame: ``position`` (3,), ``intensity`` (C,)."""
    position: Tensor
    intensity: Tensor


def pixel_rays(pixels: Tensor, intrinsics: Tensor, world_to_camera: Tensor) -> tuple[Tensor, Tensor]:
    """World-space rays through pixel positions.

    Args:
        pixels: ``(N, 2)`` (x, y), pixel centres at +0.5.
    Returns:
        origin ``(3,)`` (the camera centre) and unit directions ``(N, 3)``.
    """
    rotation = world_to_camera[:3, :3]
    ones = torch.ones_like(pixels[:, :1])
    camera_dirs = torch.cat([pixels, ones], dim=-1) @ torch.linalg.inv(intrinsics).T
    directions = safe_normalize(camera_dirs @ rotation)  # R^T d, row form
    origin = camera_centres(world_to_camera)
    return origin, directions


def ray_triangle_barycentrics(origin: Tensor, directions: Tensor, triangles: Tensor) -> tuple[Tensor, Tensor]:
    """Barycentric coordinates of ray hits on given triangles (Möller-Trumbore, no culling).

    Args:
        origin: ``(3,)``; directions: ``(N, 3)``; triangles: ``(N, 3, 3)`` corner positions.
    Returns:
        barycentrics ``(N, 3)`` (clamped to the triangle, renormalised) and ray distance ``(N,)``.
    """
    edge1 = triangles[:, 1] - triangles[:, 0]
    edge2 = triangles[:, 2] - triangles[:, 0]
    p = torch.linalg.cross(directions, edge2, dim=-1)
    det = (edge1 * p).sum(-1)
    det = torch.where(det.abs() < 1e-20, torch.full_like(det, 1e-20), det)
    offset = origin - triangles[:, 0]
    u = (offset * p).sum(-1) / det
    q = torch.linalg.cross(offset, edge1, dim=-1)
    v = (directions * q).sum(-1) / det
    distance = (edge2 * q).sum(-1) / det
    bary = torch.stack([1 - u - v, u, v], dim=-1).clamp_min(0.0)
    bary = bary / bary.sum(-1, keepdim=True).clamp_min(1e-12)
    return bary, distance


@dataclass(frozen=True)
class SurfacePoints:
    """The surface seen through the covered pixels of one view (N covered pixels).

    Attributes:
        ys, xs: ``(N,)`` long pixel row and column.
        faces: ``(N, 3)`` long vertex indices of the hit triangle.
        bary: ``(N, 3)`` barycentric coordinates of the hit in that triangle.
        points: ``(N, 3)`` world positions of the hits.
        view: ``(N, 3)`` unit directions from the hits toward the camera.
    """
    ys: Tensor
    xs: Tensor
    faces: Tensor
    bary: Tensor
    points: Tensor
    view: Tensor

    def __len__(self) -> int:
        return len(self.ys)

    def select(self, part) -> "SurfacePoints":
        """The pixels ``part`` (a slice or index tensor) of this set."""
        return SurfacePoints(self.ys[part], self.xs[part], self.faces[part], self.bary[part], self.points[part],
                             self.view[part])

    def normals(self, state: State) -> Tensor:
        """``(N, 3)`` unit shading normals, interpolated as :func:`render_view` does."""
        return safe_normalize((state.shading_normals()[self.faces] * self.bary.unsqueeze(-1)).sum(1))

    def weights(self, state: State) -> Tensor:
        """``(N, B)`` interpolated blending weights."""
        return (state.weights[self.faces] * self.bary.unsqueeze(-1)).sum(1)


def visible_surface(state: State, intrinsics: Tensor, world_to_camera: Tensor, width: int, height: int,
                    rasterizer=None, chunk: int = 1 << 18) -> tuple[SurfacePoints, Tensor]:
    """The mesh points seen by one camera: pyrender face ids, then exact barycentrics by ray casting.

    Returns:
        :class:`SurfacePoints` of the covered pixels and coverage ``(H, W)`` bool.
    """
    from svflash.render.rasterize import Rasterizer

    own = rasterizer is None
    raster = Rasterizer(state.vertices, state.faces, width, height) if own else rasterizer
    try:
        ids, _ = raster.face_ids(intrinsics, world_to_camera)
    finally:
        if own:
            raster.close()
    ids = torch.from_numpy(ids).to(state.device)
    covered = ids >= 0
    ys, xs = covered.nonzero(as_tuple=True)
    pixels = torch.stack([xs, ys], dim=-1).to(state.dtype) + 0.5
    origin, directions = pixel_rays(pixels, intrinsics.to(state.dtype), world_to_camera.to(state.dtype))
    faces = state.faces[ids[ys, xs]]
    bary_parts, point_parts = [], []
    for start in range(0, len(pixels), chunk):
        part = slice(start, start + chunk)
        corners = state.vertices[faces[part]]
        bary, _ = ray_triangle_barycentrics(origin, directions[part], corners)
        bary_parts.append(bary)
        point_parts.append((corners * bary.unsqueeze(-1)).sum(1))
    empty = state.vertices.new_zeros(0, 3)
    bary = torch.cat(bary_parts) if bary_parts else empty
    points = torch.cat(point_parts) if point_parts else empty
    return SurfacePoints(ys, xs, faces, bary, points, -directions), covered


def point_light_rays(light: PointLight, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Unit directions ``(N, 3)`` from ``points`` ``(N, 3)`` toward ``light``, the distances
    ``(N,)`` and the irradiance ``(N, C)`` on a surface facing it (intensity / d²)."""
    to_light = light.position.to(points) - points
    distance = to_light.norm(dim=-1).clamp_min(1e-12)
    irradiance = light.intensity.to(points).expand(len(points), -1) / distance.square().unsqueeze(-1)
    return to_light / distance.unsqueeze(-1), distance, irradiance


def shade_direct(state: State, surface: "SurfacePoints", direction: Tensor, distance: Optional[Tensor],
                 irradiance: Tensor, brdf: BrdfModel, shadows=None) -> Tensor:
    """``(N, C)`` radiance of the surface points toward their view under light arriving from
    ``direction`` ``(N, 3)`` with ``irradiance`` ``(N, C)``; ``shadows`` (a
    ``svflash.render.shadows.ShadowCaster``, or None for none) zeroes it where the mesh blocks the ray up to
    ``distance`` ``(N,)`` (None: unbounded, a directional light)."""
    from svflash.brdf import shade

    if shadows is not None:
        from svflash.geometry.mesh import face_normals

        geometric = face_normals(state.vertices, surface.faces)
        seen = shadows.visible(surface.points, geometric, direction, distance)
        irradiance = irradiance * seen.unsqueeze(-1).to(irradiance)
    return shade(state.basis, surface.weights(state), direction, surface.view, surface.normals(state), irradiance,
                 **brdf.brdf_kwargs())


def _shade_points(state: State, surface: "SurfacePoints", light: PointLight, brdf: BrdfModel,
                  shadows=None) -> Tensor:
    """``(N, C)`` radiance of the surface points toward their view under one point light."""
    return shade_direct(state, surface, *point_light_rays(light, surface.points), brdf, shadows)


def supersampled_camera(intrinsics: Tensor, width: int, height: int, factor: int) -> tuple[Tensor, int, int]:
    """The camera of an image ``factor`` times larger in each direction, seeing the same view:
    intrinsics ``(3, 3)`` with the first two rows scaled (pixel centres at +0.5, so the scaling is
    exact), and the width and height times ``factor``."""
    scaled = intrinsics.clone()
    scaled[:2] *= factor
    return scaled, int(width) * factor, int(height) * factor


def box_downsample(image: Tensor, covered: Tensor, factor: int) -> tuple[Tensor, Tensor]:
    """Average ``factor`` x ``factor`` blocks: ``image`` ``(C, H*f, W*f)`` -> ``(C, H, W)`` (off the
    mesh counts as 0, so a silhouette pixel is the covered fraction of its radiance, as a camera
    integrates it) and ``covered`` ``(H*f, W*f)`` -> ``(H, W)``, True where any sub-pixel is covered."""
    if factor == 1:
        return image, covered
    pooled = F.avg_pool2d(image.unsqueeze(0), factor).squeeze(0)
    any_covered = F.max_pool2d(covered[None, None].to(image.dtype), factor)[0, 0] > 0
    return pooled, any_covered


def check_supersample(supersample: int, width: int, height: int, rasterizer) -> None:
    """Refuse a ``supersample`` below 1, or a ``rasterizer`` not of the supersampled size."""
    if int(supersample) != supersample or supersample < 1:
        raise ValueError(f"supersample={supersample}: must be a whole number >= 1 (1 = one sample per pixel)")
    if rasterizer is not None and (rasterizer.width, rasterizer.height) != (width * supersample, height * supersample):
        raise ValueError(f"the rasterizer is {rasterizer.width}x{rasterizer.height}, the supersampled image "
                         f"{width * supersample}x{height * supersample}; make it of that size")


def render_view(state: State, intrinsics: Tensor, world_to_camera: Tensor, width: int, height: int,
                light: PointLight, brdf: Optional[BrdfModel] = None, rasterizer=None,
                chunk: int = 1 << 18, supersample: int = 1, shadows=None) -> tuple[Tensor, Tensor]:
    """Render one view of ``state`` lit by ``light`` (BRDF options: ``BrdfModel.of(state)``, its
    ``brdf_model``, unless ``brdf`` is given).

    ``shadows``: a ``svflash.render.shadows.ShadowCaster`` of the mesh (the light's shadow
    rays, one a pixel), or None to render unshadowed (as the photos' model does).

    ``supersample``: render ``supersample``² samples per pixel on a regular grid and average them
    (antialiased silhouettes and occlusion edges, as a camera's pixels integrate light); the
    ``rasterizer``, if given, must be of the supersampled size.

    Returns:
        radiance ``(C, H, W)`` (0 off the mesh) and coverage ``(H, W)`` bool.
    """
    if state.basis is None or state.weights is None:
        raise ValueError("cannot render a state without basis BRDFs and weights; run the brdf and weights stages")
    check_supersample(supersample, width, height, rasterizer)
    brdf = BrdfModel.of(state) if brdf is None else brdf
    fine, fine_width, fine_height = supersampled_camera(intrinsics, width, height, supersample)
    surface, covered = visible_surface(state, fine, world_to_camera, fine_width, fine_height, rasterizer, chunk)
    channels = state.basis.shape[1]
    image = torch.zeros(channels, fine_height, fine_width, dtype=state.dtype, device=state.device)
    values = []
    for start in range(0, len(surface), chunk):
        part = surface.select(slice(start, start + chunk))
        values.append(_shade_points(state, part, light, brdf, shadows))
    if values:
        image[:, surface.ys, surface.xs] = torch.cat(values).T
    return box_downsample(image, covered, supersample)


def flash_light(capture: Capture, index: int) -> PointLight:
    from svflash.render.observe import flash_positions

    return PointLight(flash_positions(capture)[index], capture.flash.intensity[index])


def render_capture_views(state: State, capture: Capture, indices: Optional[Iterable[int]] = None,
                         brdf: Optional[BrdfModel] = None, progress: bool = False):
    """Yield ``(index, radiance (C, H, W), coverage (H, W))`` for photos of ``capture`` lit by their
    flash, one sample per pixel (as ``svflash synth`` renders its photos; the pipeline's RMSE)."""
    from svflash.progress import progress_bar
    from svflash.render.rasterize import Rasterizer

    indices = list(range(len(capture))) if indices is None else list(indices)
    width, height = capture.cameras.width, capture.cameras.height
    with Rasterizer(state.vertices, state.faces, width, height) as raster:
        for k in progress_bar(indices, "rendering", progress):
            image, covered = render_view(state, capture.cameras.intrinsics[k], capture.cameras.world_to_camera[k],
                                         width, height, flash_light(capture, k), brdf, raster)
            yield k, image, covered


def photometric_error(state: State, capture: Capture, which: Tensor, brdf: Optional[BrdfModel] = None,
                      progress: bool = False) -> Dict[str, float]:
    """RMSE and PSNR of renders against photos where bool ``which`` ``(K,)`` is True.

    Pixels count where the mask, the render's coverage and the photo's confidence agree.
    PSNR uses the 99th percentile of the compared photo radiance as the peak.
    """
    squared, count, peaks = 0.0, 0, []
    indices = which.nonzero().squeeze(-1).tolist()
    for k, image, covered in render_capture_views(state, capture, indices, brdf, progress):
        valid = covered & capture.masks[k]
        if capture.confidence is not None:
            valid &= capture.confidence[k] > 0
        difference = (image - capture.photos[k].to(image))[:, valid]
        squared += float(difference.square().sum())
        count += difference.numel()
        if valid.any():
            peaks.append(torch.quantile(capture.photos[k][:, valid].flatten().float()[:1_000_000], 0.99).item())
    if count == 0:
        return {"rmse": float("nan"), "psnr_db": float("nan"), "pixels": 0}
    import math

    rmse = math.sqrt(squared / count)
    peak = max(peaks) if peaks else 1.0
    psnr = 20 * math.log10(peak / rmse) if rmse > 0 else float("inf")
    return {"rmse": rmse, "psnr_db": psnr, "pixels": count // max(1, state.basis.shape[1])}
