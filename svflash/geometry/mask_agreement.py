"""Whether a start mesh and the photos' masks agree: per photo, the intersection over union
(IoU) of the mesh's rendered silhouette and the mask.

A mesh given in another frame than the capture's poses (millimetres for metres, y up for z
up, another origin) fills whole frames or covers little of the masks in every photo; a photo
whose pose was swapped with another's sees the object where its mask does not, while the
other photos agree. The silhouette is the depth render of
``svflash.render.rasterize.Rasterizer`` (a pixel is covered when the surface is at its
centre), on up to ``views`` photos spread over the capture, as
``svflash.geometry.silhouette.silhouette_offset`` renders them.

- ``silhouette_iou(vertices, faces, masks, intrinsics, world_to_camera, photos)`` -> per photo IoU
- ``mask_agreement(vertices, faces, capture, views)`` -> ``MaskAgreement`` (IoUs, areas, names)
- ``MaskAgreement.problem(label, units)`` -> the one-line refusal, or None when they agree

The thresholds, measured on synthetic captures (``svflash synth``, 128 and 160 px): a correct
mesh has a median IoU of 1.0 (the masks are its renders), one off by 2 px along its normals
0.81 to 0.87, a visual hull 0.98 to 0.99; one scaled by 1000 0.09 to 0.21, by 1/1000 0,
shifted by half its size 0.29 to 0.54, turned 90 degrees about x 0.44 (torus) and 0.73
(twisted box); a round object turned about its centre (0.93) looks right to any silhouette.
Two swapped poses leave the other photos at 1.0 and put those two at 0.28 to 0.95.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np
from torch import Tensor

__all__ = ["evenly_spaced", "silhouette_areas", "silhouette_iou", "MaskAgreement", "mask_agreement",
           "MIN_MEDIAN_IOU", "MIN_PHOTO_MISS", "PHOTO_MISS_RATIO", "VIEWS"]

VIEWS = None             # photos rendered at the most (None: all; a swap shows only in the photos rendered)
MIN_MEDIAN_IOU = 0.7     # a lower median: the mesh is not in the capture's frame
MIN_PHOTO_MISS = 0.1     # a photo missing (1 - IoU) more than this and ...
PHOTO_MISS_RATIO = 3.0   # ... this many times the median photo's miss has a wrong pose (or mask)
UNIT_NAMES = {"m": "metres", "cm": "centimetres", "mm": "millimetres"}


def evenly_spaced(count: int, views: Optional[int]) -> np.ndarray:
    """``(n,)`` int: the indices of up to ``views`` of ``count`` items spread evenly from the
    first to the last (all of them when ``views`` is None or at least ``count``)."""
    if views is None or views >= count:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, max(int(views), 1)).round().astype(int))


def silhouette_areas(vertices: Tensor, faces: Tensor, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor,
                     photos: Optional[Sequence[int]] = None, platform: str = "auto") -> np.ndarray:
    """``(n, 3)`` int64 pixel counts per photo of ``photos`` (default all): the mesh's
    silhouette and the mask both, the silhouette, the mask.

    ``vertices`` ``(P, 3)``, ``faces`` ``(F, 3)``, ``masks`` ``(K, H, W)`` bool,
    ``intrinsics`` ``(K, 3, 3)``, ``world_to_camera`` ``(K, 4, 4)`` (OpenCV axes).
    """
    from svflash.render.rasterize import Rasterizer

    count, height, width = masks.shape
    photos = range(count) if photos is None else photos
    areas = []
    with Rasterizer(vertices.detach().cpu(), faces.cpu(), width, height, platform, face_ids=False) as raster:
        for k in photos:
            covered = raster.depth(intrinsics[k], world_to_camera[k]) > 0
            mask = masks[k].cpu().numpy().astype(bool)
            areas.append((int((covered & mask).sum()), int(covered.sum()), int(mask.sum())))
    return np.asarray(areas, np.int64).reshape(-1, 3)


def _iou(areas: np.ndarray) -> np.ndarray:
    both, silhouette, mask = areas.T
    union = silhouette + mask - both
    return np.where(union > 0, both / np.maximum(union, 1), 1.0)


def silhouette_iou(vertices: Tensor, faces: Tensor, masks: Tensor, intrinsics: Tensor, world_to_camera: Tensor,
                   photos: Optional[Sequence[int]] = None, platform: str = "auto") -> np.ndarray:
    """``(n,)`` float64: per photo of ``photos`` (default all) the IoU of the mesh's silhouette
    (the pixels whose centre sees the surface) and the mask; 1 where both are empty. Arguments
    as ``silhouette_areas``."""
    return _iou(silhouette_areas(vertices, faces, masks, intrinsics, world_to_camera, photos, platform))


@dataclass(frozen=True)
class MaskAgreement:
    """Per measured photo (``names``): the ``iou`` and the silhouette's area over the mask's
    (``area_ratio``)."""
    names: Tuple[str, ...]
    iou: np.ndarray
    area_ratio: np.ndarray

    @property
    def median(self) -> float:
        return float(np.median(self.iou)) if len(self.iou) else 1.0

    def far_photos(self) -> Tuple[str, ...]:
        """The photos missing (1 - IoU) more than ``MIN_PHOTO_MISS`` and more than
        ``PHOTO_MISS_RATIO`` times the median photo's miss."""
        limit = max(MIN_PHOTO_MISS, PHOTO_MISS_RATIO * (1.0 - self.median))
        return tuple(name for name, iou in zip(self.names, self.iou) if 1.0 - iou > limit)

    def problem(self, label: str, units: str = "unit", model: str = "sparse/0") -> Optional[str]:
        """The refusal, one line naming ``label`` (the mesh file) or the photos and ``model``
        (their poses), and the fix; None when the mesh and the masks agree."""
        measured = f"over {len(self.iou)} photos"
        if self.median < MIN_MEDIAN_IOU:
            ratio = float(np.median(self.area_ratio))
            if ratio > 2:
                hint = f"{ratio:.3g} times the masks' area: smaller units than the poses', millimetres for metres?"
            elif ratio < 0.5:
                hint = f"{ratio:.2g} times the masks' area: larger units than the poses', or out of view?"
            else:
                hint = "about the masks' area, elsewhere: another origin or up axis?"
            frame = UNIT_NAMES.get(units, "the units of the poses")
            return (f"{label}: the mesh's silhouettes do not match the masks (median IoU {self.median:.2f} "
                    f"{measured}; {hint}); is it in the capture's frame ({frame}, the axes of {model})?")
        far = self.far_photos()
        if not far:
            return None
        from svflash.errors import some_of

        ious = some_of(f"{self.iou[self.names.index(name)]:.2f}" for name in far)
        return (f"{model}: the start mesh {label} does not match the masks of {some_of(far)} (IoU {ious}; median "
                f"{self.median:.2f} {measured}): check {'its pose' if len(far) == 1 else 'their poses'} in {model} "
                f"(swapped with another photo's?) and {'its mask' if len(far) == 1 else 'their masks'}")


def mask_agreement(vertices: Tensor, faces: Tensor, capture, views: Optional[int] = VIEWS,
                   platform: str = "auto") -> Optional[MaskAgreement]:
    """``MaskAgreement`` of the mesh ``vertices`` ``(P, 3)``, ``faces`` ``(F, 3)`` and the
    ``capture``'s masks, on up to ``views`` of its photos whose mask separates object and
    background (``svflash.geometry.silhouette.separating_masks``), spread evenly over them in
    name order (the order they were taken, usually); None when the masks say little
    (``informative_masks``: those are not more than half of the photos)."""
    from svflash.geometry.silhouette import separating_masks

    masks = capture.masks
    separating = separating_masks(masks).cpu().numpy()
    usable = [k for k in np.argsort(capture.names, kind="stable") if separating[k]]
    if not 2 * len(usable) > len(masks):
        return None
    photos = [usable[i] for i in evenly_spaced(len(usable), views)]
    areas = silhouette_areas(vertices, faces, capture.masks, capture.cameras.intrinsics,
                             capture.cameras.world_to_camera, photos, platform)
    return MaskAgreement(tuple(capture.names[k] for k in photos), _iou(areas),
                         areas[:, 1] / np.maximum(areas[:, 2], 1))
