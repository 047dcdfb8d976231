"""``init=auto`` (the default): the start that fits what the capture holds.

- ``init.path=FILE`` is given, or the capture has a mesh (``mesh.ply`` / ``mesh.obj``, e.g. a
  phone scan): ``init=mesh`` (``init.path`` and ``init.subdivisions`` mean what they mean there,
  so commands written for the earlier default ``init=mesh`` keep working);
- it has no COLMAP model (photos + masks alone): ``init=colmap`` (SfM with pycolmap, then
  dense MVS where a CUDA build and a GPU exist, else the visual hull);
- it has a model but no mesh: ``init=visual_hull``.

Without ``masks/`` (and without a mesh), the masks are made first from the flash-lit photos
(``svflash masks``, after SfM so its points seed them) into ``output/masks``, and the run reads
the capture through ``output/masked_capture`` (links; nothing is written into the capture);
``init.make_masks=false`` turns that off. Stored in metrics.json as ``init.auto_masks`` (the folder),
``init.auto_masks_photos`` and ``init.auto_masks_flagged``.

The choice is logged and stored in metrics.json (``init.init_choice``). Pick one of those
stages by name to force it.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

from svflash.config import switch, value_range
from svflash.registry import get_stage, register
from svflash.stage import Stage
from svflash.types import Capture, State
from svflash_plugins.hull_options import hull_resolution_option, mask_subpixel_option, max_rejections_option
from svflash_plugins.mesh_options import mesh_path_option, subdivisions_option

__all__ = ["AutoInit", "choose_init", "auto_masks_summary"]

log = logging.getLogger(__name__)


def choose_init(capture_dir: Path, sfm_ran: bool) -> str:
    """``mesh``, ``colmap`` or ``visual_hull`` for a capture directory (see the module docstring)."""
    from svflash_plugins.init_mesh import DEFAULT_NAMES

    if any((Path(capture_dir) / name).is_file() for name in DEFAULT_NAMES):
        return "mesh"
    return "colmap" if sfm_ran else "visual_hull"


def forwarded_options(cfg, stage, exclude=()) -> dict:
    """The keys of ``cfg`` (init=auto's config) that ``stage``'s Config also has, with their values."""
    accepted = {item.name for item in dataclasses.fields(stage.Config)} - set(exclude)
    options = {}
    for item in dataclasses.fields(cfg):
        if item.name in accepted:
            value = getattr(cfg, item.name)
            options[item.name] = list(value) if isinstance(value, (list, tuple)) else value
    return options


@register("init", "auto")
class AutoInit(Stage):
    """The capture's mesh if it has one; else SfM (no poses) or the visual hull (posed)."""

    @dataclass
    class Config:
        path: str = mesh_path_option("init=mesh: the start mesh (relative to the capture folder); empty: the "
                                     "capture's mesh.ply or mesh.obj")
        subdivisions: int = subdivisions_option("init=mesh: midpoint subdivision levels")
        target_vertices: int = value_range(40000, 0, 10_000_000, help="about how many vertices for a hull or "
                                                                      "MVS start (a given mesh is kept as is)")
        resolution: int = hull_resolution_option()
        camera_distance: float = value_range(0.0, 0.0, None, help="SfM only: typical camera-to-object distance "
                                             "in capture units, to scale the SfM model")
        camera_params: List[float] = field(default_factory=list,
                                           metadata={"help": "SfM only: known intrinsics "
                                                             "(init=colmap's camera_params)"})
        refine_intrinsics: bool = switch(True, help="SfM only: false keeps camera_params fixed")
        mask_subpixel: float = mask_subpixel_option("visual hull")
        max_rejections: float = max_rejections_option("visual hull")
        make_masks: bool = switch(True, help="a capture without masks/ (and without a mesh): make them from the "
                                             "flash-lit photos (svflash masks) into output/masks first")

    outputs = ("vertices", "faces", "normals", "basis", "weights", "observations", "iteration", "info")

    @classmethod
    def prepare(cls, capture_dir, output_dir, cfg=None, progress: bool = True) -> Path:
        from svflash.geometry.poses import sfm_report
        from svflash.io.colmap import find_model_dir

        cfg = cls(cfg).cfg
        posed = Path(capture_dir)
        if find_model_dir(posed) is None:
            colmap = get_stage("init", "colmap")
            log.info("init=auto: %s has no COLMAP model; running SfM (init=colmap)", capture_dir)
            posed = colmap.prepare(capture_dir, output_dir, forwarded_options(cfg, colmap), progress)
        if not cfg.make_masks or cfg.path or choose_init(posed, sfm_report(posed) is not None) == "mesh":
            return posed
        from svflash.masks import ensure_masks

        return ensure_masks(posed, output_dir, progress)[0]

    def __call__(self, capture: Capture, state=None) -> State:
        root = Path(capture.source) if capture.source else Path.cwd()
        from svflash.geometry.poses import sfm_report

        choice = "mesh" if self.cfg.path else choose_init(root, sfm_report(root) is not None)
        stage = get_stage("init", choice)
        # a given mesh is kept as is: target_vertices is the hull's / MVS mesh's size
        options = forwarded_options(self.cfg, stage, exclude=("target_vertices",) if choice == "mesh" else ())
        log.info("init=auto: starting with init=%s", choice)
        result = stage(options)(capture, None)
        info = {**result.info, "init_choice": choice}
        return result.replace(info={**info, **auto_masks_summary(root)})


def auto_masks_summary(capture_dir: Path) -> dict:
    """``{"auto_masks": folder, "auto_masks_photos": count, "auto_masks_flagged": count}`` when the
    capture's ``masks`` is the link ``ensure_masks`` made to masks it computed (``output/masks``),
    else ``{}``."""
    import json

    from svflash.geometry.auto_masks import SUMMARY_NAME
    from svflash.masks import AUTO_MASKS_DIR

    masks = Path(capture_dir) / "masks"
    if not (masks.is_symlink() and masks.resolve().name == AUTO_MASKS_DIR and (masks / SUMMARY_NAME).is_file()):
        return {}
    summary = json.loads((masks / SUMMARY_NAME).read_text())
    return {"auto_masks": str(masks.resolve()), "auto_masks_photos": len(summary["photos"]),
            "auto_masks_flagged": len(summary.get("flagged", {}))}
