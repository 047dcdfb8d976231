"""The flash position from photos of chrome balls of known radius: detect, reflect, triangulate.

Per ball: the silhouette (dark mirror ball against a brighter board, as in a flash-only
photo of a dark room) is found as a round dark blob; its edge is located to sub-pixel
precision along radial profiles; the back-projected edge rays form the cone tangent to the
sphere, whose axis a and half-angle alpha satisfy ``ray · a = cos(alpha)`` (one linear least
squares), giving the centre at distance ``R / sin(alpha)`` along a. When the balls rest on
the checkerboard, the centre is instead the point of that axis at height R above the board
plane (board pose by solvePnP), which is less sensitive to edge noise. The highlight is the
brightest blob inside the ball, located by its intensity-weighted centroid; its viewing ray
hits the sphere at p with normal n; the reflected ray ``d - 2 (d · n) n`` from p passes
through the flash. The flash is the least-squares point closest to all such lines.

Lengths in millimetres, the camera frame of OpenCV (x right, y down, z forward).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from svflash.calibrate.intrinsics import CalibrationError, Intrinsics, pixel_rays, to_uint8

__all__ = ["Circle", "BallObservation", "detect_balls", "silhouette_points", "sphere_from_silhouette",
           "centre_on_board", "highlight_centroid", "reflected_line", "closest_point_to_lines"]


@dataclass(frozen=True)
class Circle:
    """An image circle: centre (x, y) and radius, pixels."""
    x: float
    y: float
    radius: float


@dataclass(frozen=True)
class BallObservation:
    """One ball in one photo and the line towards the flash it gives (camera frame, mm)."""
    photo: str
    circle: Circle
    centre: np.ndarray          # (3,) sphere centre
    highlight: np.ndarray       # (2,) highlight pixel
    origin: np.ndarray          # (3,) the highlight's point on the sphere
    direction: np.ndarray       # (3,) unit reflected direction


def detect_balls(grey: np.ndarray, min_radius: float = 8.0, min_roundness: float = 0.85) -> List[Circle]:
    """Round dark blobs of ``grey`` ``(H, W)``: Otsu threshold, outer boundaries of dark components, kept when
    the area fills the enclosing circle and the outline is round (both >= ``min_roundness``)
    and they do not touch the image border; sorted left to right."""
    import cv2

    image = to_uint8(grey)
    _, dark = cv2.threshold(image, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    contours, hierarchy = cv2.findContours(dark, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    height, width = grey.shape
    circles = []
    outer = [contour for contour, links in zip(contours, hierarchy.reshape(-1, 4)) if links[3] < 0] \
        if hierarchy is not None else []
    for contour in outer:     # outer boundaries of dark components, also those inside a bright hole
        (x, y), radius = cv2.minEnclosingCircle(contour)
        area = cv2.contourArea(contour)
        perimeter = cv2.arcLength(contour, True)
        if radius < min_radius or perimeter <= 0:
            continue
        fill = area / (np.pi * radius ** 2)
        roundness = 4 * np.pi * area / perimeter ** 2
        inside = x - radius > 2 and y - radius > 2 and x + radius < width - 3 and y + radius < height - 3
        if fill >= min_roundness and roundness >= min_roundness and inside:
            circles.append(Circle(float(x), float(y), float(np.sqrt(area / np.pi))))
    return sorted(circles, key=lambda c: c.x)


def silhouette_points(grey: np.ndarray, circle: Circle, band: float = 4.0, step: float = 0.05,
                      min_contrast: float = 0.05) -> np.ndarray:
    """``(M, 2)`` sub-pixel edge points of a dark disc: along radial profiles (bilinear
    samples of the linear image), where the value crosses halfway between the inside and
    outside levels. Profiles without contrast (touching something dark) are dropped."""
    from scipy.ndimage import map_coordinates

    count = int(max(90, 4 * circle.radius))
    angles = 2 * np.pi * np.arange(count) / count
    radii = np.arange(circle.radius - band, circle.radius + band + step / 2, step)
    xs = circle.x + np.cos(angles)[:, None] * radii[None, :]
    ys = circle.y + np.sin(angles)[:, None] * radii[None, :]
    profiles = map_coordinates(grey, [ys.ravel(), xs.ravel()], order=1, mode="nearest").reshape(xs.shape)
    edge = max(1, int(round(1.5 / step)))
    inner = np.median(profiles[:, :edge], axis=1)
    outer = np.median(profiles[:, -edge:], axis=1)
    level = 0.5 * (inner + outer)
    above = profiles >= level[:, None]
    points = []
    for k in range(count):
        if outer[k] - inner[k] < min_contrast:
            continue
        hits = np.flatnonzero(above[k, 1:] & ~above[k, :-1])
        if len(hits) != 1:
            continue
        j = hits[0]
        a, b = profiles[k, j] - level[k], profiles[k, j + 1] - level[k]
        radius = radii[j] + step * a / (a - b)
        points.append((circle.x + np.cos(angles[k]) * radius, circle.y + np.sin(angles[k]) * radius))
    return np.asarray(points, dtype=np.float64).reshape(-1, 2)


def sphere_from_silhouette(rays: np.ndarray, radius: float) -> Tuple[np.ndarray, np.ndarray]:
    """Sphere centre ``(3,)`` from unit rays ``(M, 3)`` tangent to it, and the cone axis ``(3,)``.

    The tangent rays satisfy ``ray · axis = cos(alpha)``: ``w = axis / cos(alpha)`` solves
    ``rays @ w = 1`` by least squares; the centre is at ``radius / sin(alpha)`` along the axis.
    """
    if len(rays) < 5:
        raise CalibrationError("a ball's outline has fewer than 5 edge points")
    w, *_ = np.linalg.lstsq(rays, np.ones(len(rays)), rcond=None)
    norm = np.linalg.norm(w)
    axis = w / norm
    cos_alpha = min(1.0 / norm, 1.0 - 1e-12)
    distance = radius / np.sqrt(1.0 - cos_alpha ** 2)
    return distance * axis, axis


def centre_on_board(axis: np.ndarray, radius: float, board_to_camera: np.ndarray) -> np.ndarray:
    """``(3,)`` the point of the cone ``axis`` (unit, from the camera) at height ``radius``
    above the board plane, on the camera's side (a ball resting on the board)."""
    normal = board_to_camera[:3, 2]
    origin = board_to_camera[:3, 3]
    side = np.sign(normal @ (-origin))
    scale = (side * radius + normal @ origin) / (normal @ axis)
    return scale * axis


def highlight_centroid(grey: np.ndarray, circle: Circle, inner_fraction: float = 0.85,
                       threshold: float = 0.1) -> Optional[np.ndarray]:
    """``(2,)`` centroid, weighted by the value above the ball's median, of the brightest
    blob inside ``circle`` (pixels above ``threshold`` of the way from the median to the
    maximum, connected to the maximum), or None when the ball shows no highlight."""
    import cv2

    height, width = grey.shape
    r = circle.radius * inner_fraction
    x0, x1 = max(0, int(circle.x - r)), min(width, int(circle.x + r) + 2)
    y0, y1 = max(0, int(circle.y - r)), min(height, int(circle.y + r) + 2)
    patch = grey[y0:y1, x0:x1]
    ys, xs = np.mgrid[y0:y1, x0:x1]
    inside = (xs - circle.x) ** 2 + (ys - circle.y) ** 2 <= r ** 2
    if not inside.any():
        return None
    base = float(np.median(patch[inside]))
    peak = float(patch[inside].max())
    if peak - base < 0.05:
        return None
    level = base + threshold * (peak - base)
    blob = (patch > level) & inside
    _, labels = cv2.connectedComponents(blob.astype(np.uint8), connectivity=8)
    at_peak = np.unravel_index(np.argmax(np.where(inside, patch, -np.inf)), patch.shape)
    chosen = labels == labels[at_peak]
    weight = (patch - base)[chosen]
    return np.array([np.sum(xs[chosen] * weight), np.sum(ys[chosen] * weight)]) / weight.sum()


def reflected_line(highlight: np.ndarray, centre: np.ndarray, radius: float,
                   intrinsics: Intrinsics) -> Tuple[np.ndarray, np.ndarray]:
    """The line ``(origin (3,), unit direction (3,))`` towards the light: the highlight's
    viewing ray hits the sphere at ``origin`` and is mirrored about the normal there."""
    ray = pixel_rays(highlight.reshape(1, 2), intrinsics)[0]
    along = ray @ centre
    disc = max(along ** 2 - centre @ centre + radius ** 2, 0.0)
    hit = (along - np.sqrt(disc)) * ray
    normal = (hit - centre) / np.linalg.norm(hit - centre)
    direction = ray - 2 * (ray @ normal) * normal
    return hit, direction / np.linalg.norm(direction)


def closest_point_to_lines(origins: np.ndarray, directions: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The point ``(3,)`` minimising the summed squared distances to lines ``origins`` ``(L, 3)``
    + t ``directions`` ``(L, 3)`` (unit), and each line's distance to it ``(L,)``."""
    if len(origins) < 2:
        raise CalibrationError(f"{len(origins)} highlight line(s): the flash needs at least 2 (photos x balls); "
                               "add ball photos or balls")
    projectors = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]     # (L, 3, 3)
    system = projectors.sum(axis=0)
    if np.linalg.cond(system) > 1e8:
        raise CalibrationError("the highlight lines are (nearly) parallel: place the balls further apart "
                               "or photograph them from different positions")
    point = np.linalg.solve(system, np.einsum("lij,lj->i", projectors, origins))
    residuals = np.linalg.norm(np.einsum("lij,lj->li", projectors, point[None] - origins), axis=1)
    return point, residuals
