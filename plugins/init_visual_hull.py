"""``init=visual_hull``: start from the visual hull of the object masks.

The masks are carved into a voxel grid (``svflash.geometry.visual_hull.carve``), the hull's
surface is extracted by marching cubes, and, as in the paper's recipe for its MVS points,
a coarse screened Poisson surface (octree depth 7) is refined to the working resolution.

``init.max_rejections = f`` lets a voxel stay inside while at most ``floor(f * views)`` of the
photos that see it put it outside their masks (thresholded masks of dark, shadowed parts miss
them in a few views); the voxels kept only thanks to that, and the photos that rejected the
most of them, are logged and stored in ``state.info``.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import torch

from svflash.config import ConfigError, choices, value_range
from svflash.geometry.start_mesh import REFINE_METHODS, poisson_refine
from svflash.geometry.visual_hull import (
    MAX_REJECTIONS,
    VisualHullError,
    carve,
    hull_surface,
    mask_distance_maps,
    remove_small_components,
    tolerated_voxels,
)
from svflash.registry import register
from svflash.stage import Stage
from svflash.types import Capture, State

__all__ = ["VisualHullInit", "most_rejecting", "tolerance_facts"]

log = logging.getLogger(__name__)

MASKS_HINT = "init=visual_hull needs object masks: add masks/ (same stems as images, nonzero = object)"


def _check_masks(capture: Capture, min_photos: int = 3) -> dict:
    """Counts of the capture's masks; raises ``VisualHullError`` when they cannot make a hull."""
    count = len(capture)
    if count < min_photos:
        raise VisualHullError(f"init=visual_hull needs at least {min_photos} photos with masks, the capture has "
                              f"{count}; add photos from other directions")
    flat = capture.masks.reshape(count, -1)
    full = int(flat.all(dim=1).sum())
    empty = int((~flat.any(dim=1)).sum())
    if full == count:
        folder = Path(capture.source) / "masks" if capture.source else None
        why = (f"{folder} is there: is their background nonzero? it must be 0" if folder is not None
               and folder.is_dir() else "no masks/ folder?")
        raise VisualHullError(f"{MASKS_HINT}; every one of the {count} masks is all object ({why})")
    informative = count - full
    if informative < min_photos:
        raise VisualHullError(f"init=visual_hull needs at least {min_photos} masks that separate the object from "
                              f"the background; {full} of {count} masks are all object. {MASKS_HINT}")
    masks = capture.masks
    framed = masks[:, 0, :].any(1) & masks[:, -1, :].any(1) & masks[:, :, 0].any(1) & masks[:, :, -1].any(1)
    if count - int(framed.sum()) < min_photos:
        raise VisualHullError(
            f"the masks cover the whole image: {int(framed.sum())} of {count} masks run into all four image edges "
            f"(mean coverage {100 * float(masks.to(torch.float64).mean()):.0f}%), so they do not outline the object; "
            f"a visual hull needs at least {min_photos} photos with background around the object. Are the masks "
            "inverted? (nonzero = object, zero = background)")
    return {"photos": count, "masks_all_object": full, "masks_empty": empty, "masks_frame_filling": int(framed.sum()),
            "empty_names": _names(capture, ~flat.any(dim=1)),
            "mask_coverage": float(capture.masks.to(torch.float64).mean())}


def most_rejecting(names: List[str], per_photo: torch.Tensor, limit: int = 3) -> str:
    """``"IMG_7 (812), IMG_3 (40)"``: the ``limit`` photos with the most rejections ``(K,)``
    (ties in photo order), those with none left out."""
    order = sorted(range(len(names)), key=lambda k: (-int(per_photo[k]), k))[:limit]
    return ", ".join(f"{names[k]} ({int(per_photo[k])})" for k in order if int(per_photo[k]) > 0)


def tolerance_facts(capture: Capture, grid, max_rejections: float, subpixel_sigma: float,
                    maps: Optional[torch.Tensor] = None) -> dict:
    """``state.info`` facts of what ``init.max_rejections`` kept in the (cleaned) ``grid``: the
    voxels inside only thanks to it, their share of the hull, and the photos that rejected
    the most of them; logged in one line. Zeros without tolerance."""
    facts = {"max_rejections": float(max_rejections), "tolerated_voxels": 0, "tolerated_share": 0.0,
             "most_rejecting": ""}
    if max_rejections <= 0:
        return facts
    tolerated, per_photo = tolerated_voxels(grid, capture.masks, capture.cameras.intrinsics,
                                            capture.cameras.world_to_camera, subpixel_sigma, maps)
    count = int(tolerated.sum())
    facts.update(tolerated_voxels=count, tolerated_share=count / max(1, int(grid.occupancy.sum())),
                 most_rejecting=most_rejecting(capture.names, per_photo))
    if count:
        log.info("init.max_rejections=%g kept %d voxels (%.1f%% of the hull) that some masks put outside; "
                 "the photos rejecting the most: %s", max_rejections, count, 100 * facts["tolerated_share"],
                 facts["most_rejecting"])
    else:
        log.info("init.max_rejections=%g kept no voxel beyond the strict hull: every mask agrees", max_rejections)
    return facts


def _names(capture: Capture, which: torch.Tensor, limit: int = 5) -> str:
    index = which.nonzero().squeeze(-1).tolist()
    names = [capture.names[i] for i in index[:limit]]
    return ", ".join(names) + (f" and {len(index) - limit} more" if len(index) > limit else "")


@register("init", "visual_hull")
class VisualHullInit(Stage):
    """Start from the visual hull of the masks (voxel carving, marching cubes, screened Poisson)."""

    @dataclass
    class Config:
        resolution: int = value_range(128, 16, 512, help="voxels along the longest side of the hull's box")
        min_views: int = value_range(0, 0, None, help="a voxel seen by fewer photos is outside (0: half the "
                                                      "photos, rounded up)")
        smoothing: float = value_range(0.5, 0.0, 3.0, help="Gaussian sigma (voxels) of the hull's distance field "
                                                           "before marching cubes")
        mask_subpixel: float = value_range(1.0, 0.0, 4.0, help="Gaussian sigma (pixels) that places each mask's "
                                                               "outline between pixels (its blurred 0.5 level); "
                                                               "0: the binary staircase")
        max_rejections: float = value_range(0.0, 0.0, None, below=MAX_REJECTIONS,
                                            help="fraction of the photos that see a voxel allowed to put it outside "
                                                 "their masks (masks that miss dark parts in a few views); 0: every "
                                                 "photo must agree")
        min_component: float = value_range(0.05, 0.0, 1.0,
                                           help="drop hull pieces smaller than this fraction of the largest")
        poisson_depth: int = value_range(7, 0, 12, help="screened Poisson octree depth (0: keep the hull's "
                                                        "marching-cubes surface)")
        screening: float = value_range(4.0, 0.0, 100.0, help="Poisson screening weight (pymeshlab pointweight)")
        target_vertices: int = value_range(40000, 0, 10_000_000, help="about how many vertices (0: as Poisson "
                                                                      "gives)")
        refine: str = choices(*REFINE_METHODS, help="isotropic remeshing (up or down), loop or midpoint "
                                                    "subdivision (up only), or none")
        bounds: List[float] = field(default_factory=list,
                                    metadata={"help": "box to carve [xmin, ymin, zmin, xmax, ymax, zmax]; "
                                                      "empty: from the masks"})

    outputs = ("vertices", "faces", "normals", "basis", "weights", "observations", "iteration", "info")

    def __call__(self, capture: Capture, state=None) -> State:
        cfg = self.cfg
        _, hull_vertices, hull_faces, info = self.carve_surface(capture)
        vertices, faces = poisson_refine(hull_vertices, hull_faces, cfg.poisson_depth, cfg.target_vertices,
                                         cfg.refine, screening=cfg.screening)
        if len(faces) == 0:
            raise VisualHullError(f"screened Poisson (depth {cfg.poisson_depth}) returned no surface from the "
                                  f"hull's {len(hull_vertices)} vertices; try init.poisson_depth=0")
        info.update(vertices=int(len(vertices)), faces=int(len(faces)))
        return State(vertices=torch.as_tensor(vertices, dtype=capture.dtype, device=capture.device),
                     faces=torch.as_tensor(faces, dtype=torch.long, device=capture.device), info=info)

    def carve_surface(self, capture: Capture):
        """The carved ``HullGrid``, its marching-cubes surface's vertices ``(P, 3)`` and faces
        ``(F, 3)`` (numpy, outward) and the facts for ``state.info``."""
        cfg = self.cfg
        counts = _check_masks(capture)
        bounds = None
        if cfg.bounds:
            if len(cfg.bounds) != 6 or not all(float(lo) < float(hi) for lo, hi in zip(cfg.bounds[:3], cfg.bounds[3:])):
                raise ConfigError(f"init.bounds={list(cfg.bounds)} must be 6 numbers [xmin, ymin, zmin, xmax, ymax, "
                                  "zmax] with min < max, or empty")
            bounds = torch.tensor([float(b) for b in cfg.bounds], dtype=torch.float64).reshape(2, 3)
        min_views = cfg.min_views or max(1, math.ceil(len(capture) / 2))
        # the distance maps are computed once, for the carving and for the tolerance's report
        maps = mask_distance_maps(capture.masks, cfg.mask_subpixel) if cfg.max_rejections > 0 else None
        grid = carve(capture.masks, capture.cameras.intrinsics, capture.cameras.world_to_camera, bounds,
                     cfg.resolution, min_views, subpixel_sigma=cfg.mask_subpixel, max_rejections=cfg.max_rejections,
                     distance_maps=maps)
        inside = int(grid.occupancy.sum())
        if inside == 0:
            raise VisualHullError(
                f"the visual hull of the {len(capture)} masks is empty on its {'x'.join(map(str, grid.shape))} grid: "
                + ("no point projects inside the mask of every photo that sees it" if cfg.max_rejections <= 0 else
                   f"no point projects inside the masks of all but {100 * cfg.max_rejections:g}% of the photos that "
                   f"see it (init.max_rejections={cfg.max_rejections:g})")
                + (f" ({counts['masks_empty']} of {len(capture)} masks have no object pixels: "
                   f"{counts['empty_names']}; fix or remove them)" if counts["masks_empty"] else "")
                + ". Check that masks/ belong to the images (same stems) and the COLMAP poses are right"
                + ("" if bounds is None else ", and that init.bounds holds the object"))
        touching = grid.touches_boundary()
        if all(touching):
            raise VisualHullError(
                f"the visual hull fills its box ({inside} of {grid.occupancy.numel()} voxels inside, touching all 6 "
                f"sides): the masks cover {100 * counts['mask_coverage']:.0f}% of the images on average and "
                f"{counts['masks_all_object']} of {len(capture)} are all object; masks must separate the object "
                f"from the background (nonzero = object only), and each part of space must be seen by enough "
                f"photos (now init.min_views={min_views})")
        grid = remove_small_components(grid, cfg.min_component)
        hull_vertices, hull_faces = hull_surface(grid, cfg.smoothing)
        counts.pop("empty_names")
        info = {"hull_voxels": inside,
                "grid": "x".join(map(str, grid.shape)), "voxel_size": float(grid.voxel_size),
                "hull_vertices": int(len(hull_vertices)), "min_views": int(min_views),
                "mask_subpixel": float(cfg.mask_subpixel), **counts,
                **tolerance_facts(capture, grid, cfg.max_rejections, cfg.mask_subpixel, maps)}
        return grid, hull_vertices, hull_faces, info
