"""``init=colmap``: poses by structure from motion (pycolmap), then a starting mesh.

The capture loader needs poses, so SfM runs *before* loading: ``ColmapInit.prepare``
(``svflash.geometry.sfm.ensure_poses``) turns a capture without ``sparse/`` into
``output/sfm/capture/`` (links to the registered photos, masks, flash.yaml, capture.yaml and
the new PINHOLE model) and the pipeline loads that. The stage itself then builds the
starting mesh. METHOD.md's recipe is dense MVS + screened Poisson; pycolmap's MVS
(``patch_match_stereo``) needs a CUDA build and a GPU, so without one (this CPU wheel) the
stage falls back to the visual hull of the masks (``init=visual_hull``) and says so in
``state.info``.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

from svflash.config import choices, value_range
from svflash.errors import UserError
from svflash.geometry.sfm import CAMERA_MODELS, MAPPERS, cuda_mvs_available, ensure_poses
from svflash.registry import register
from svflash.stage import Stage
from svflash.types import Capture, State

__all__ = ["ColmapInit"]

log = logging.getLogger(__name__)

FALLBACK = "visual_hull (no CUDA build for dense MVS)"


@register("init", "colmap")
class ColmapInit(Stage):
    """Poses by SfM (pycolmap) when the capture has none, then the visual hull (MVS needs CUDA)."""

    @dataclass
    class Config:
        camera_model: str = choices("PINHOLE", *[m for m in CAMERA_MODELS if m != "PINHOLE"],
                                    help="SfM camera model (distorted models are undistorted to PINHOLE)")
        mapper: str = choices(*MAPPERS, help="incremental (COLMAP) or global (GLOMAP)")
        refine_focal_per_image: bool = True
        min_registered: int = value_range(3, 1, None, help="fewer registered photos stop with an error")
        use_masks: bool = True
        seed: int = 0
        resolution: int = value_range(128, 16, 512, help="visual hull voxels along the longest side")
        target_vertices: int = value_range(40000, 0, 10_000_000, help="about how many vertices")

    outputs = ("vertices", "faces", "normals", "basis", "weights", "observations", "iteration", "info")

    @classmethod
    def prepare(cls, capture_dir, output_dir, cfg=None, progress: bool = True) -> Path:
        """The capture directory to load: ``capture_dir`` itself if it has a COLMAP model,
        else the SfM result under ``output_dir/sfm/capture`` (see ``ensure_poses``)."""
        cfg = cls(cfg).cfg
        return ensure_poses(capture_dir, output_dir, min_registered=cfg.min_registered,
                            camera_model=cfg.camera_model, mapper=cfg.mapper,
                            refine_focal_per_image=cfg.refine_focal_per_image, use_masks=cfg.use_masks,
                            progress=progress, seed=cfg.seed)

    @staticmethod
    def _sfm_counts(capture: Capture) -> dict:
        """Counts from ``sfm.json`` next to an SfM capture, else (the capture's own model) all posed."""
        root = Path(capture.source) if capture.source else None
        report = root.parent / "sfm.json" if root is not None else None
        if report is not None and report.is_file():
            data = json.loads(report.read_text())
            return {"sfm_registered": int(data["sfm_registered"]), "sfm_unregistered": int(data["sfm_unregistered"])}
        return {"sfm_registered": len(capture), "sfm_unregistered": 0, "sfm": False}

    def __call__(self, capture: Capture, state=None) -> State:
        info = {**self._sfm_counts(capture), "mvs": False}
        if cuda_mvs_available():
            # A CUDA pycolmap could run patch_match_stereo + stereo_fusion + Poisson here; that
            # path is not implemented yet, so the visual hull is used on every machine.
            log.info("init=colmap: pycolmap has CUDA, but dense MVS is not implemented; using the visual hull")
            info["init_fallback"] = "visual_hull (dense MVS not implemented)"
        else:
            log.info("init=colmap: no CUDA build of pycolmap for dense MVS; starting from the visual hull")
            info["init_fallback"] = FALLBACK
        from svflash.registry import get_stage

        try:
            hull_cls = get_stage("init", "visual_hull")
        except UserError as error:
            try:
                import svflash_plugins.init_visual_hull  # noqa: F401  (registers it when not installed)
                hull_cls = get_stage("init", "visual_hull")
            except Exception:
                raise UserError(f"init=colmap needs init=visual_hull for its starting mesh (no dense MVS without "
                                f"CUDA), and it is not available: {error}; reinstall svflash "
                                "(pip install -e .) or use init=mesh") from error
        hull = hull_cls({"resolution": self.cfg.resolution, "target_vertices": self.cfg.target_vertices})
        result = hull(capture, None)
        return result.replace(info={**result.info, **info})
