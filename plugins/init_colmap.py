"""``init=colmap``: poses by structure from motion (pycolmap), then a starting mesh.

The capture loader needs poses, so SfM runs *before* loading: ``ColmapInit.prepare``
(``svflash.geometry.poses.ensure_poses``) turns a capture without ``sparse/`` into
``output/sfm/capture/`` (links to the registered photos, masks, flash.yaml, capture.yaml and
the new PINHOLE model) and the pipeline loads that. The stage itself then builds the
starting mesh. METHOD.md's recipe is dense MVS + screened Poisson depth 7 + subdivision
(``svflash.geometry.mvs``); pycolmap's MVS (``patch_match_stereo``) needs a CUDA build and a
GPU, probed in a subprocess first. Without them (the CPU wheel), or when MVS fails, the stage
falls back to the visual hull of the masks (``init=visual_hull``) and says so in the log and
in ``state.info`` (``mvs``, ``init_fallback``).
"""
from __future__ import annotations

import json
import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

from svflash.config import choices, switch, value_range
from svflash.errors import UserError
from svflash.geometry.cuda_probe import cuda_mvs_available
from svflash.geometry.poses import ensure_poses, sfm_report
from svflash.geometry.sfm import CAMERA_MODELS, MAPPERS
from svflash.registry import register
from svflash.stage import Stage
from svflash.types import Capture, State
from svflash_plugins.hull_options import hull_resolution_option, mask_subpixel_option, max_rejections_option

__all__ = ["ColmapInit"]

log = logging.getLogger(__name__)

FALLBACK = "visual_hull (no CUDA build for dense MVS)"


@register("init", "colmap")
class ColmapInit(Stage):
    """Poses by SfM (pycolmap) when the capture has none, then dense MVS (CUDA) or the visual hull."""

    @dataclass
    class Config:
        camera_model: str = choices("PINHOLE", *[m for m in CAMERA_MODELS if m != "PINHOLE"],
                                    help="SfM camera model (distorted models are undistorted to PINHOLE)")
        mapper: str = choices(*MAPPERS, help="incremental (COLMAP) or global (GLOMAP)")
        refine_focal_per_image: bool = switch(True, help="bundle adjustment refines each photo's focal length")
        camera_params: List[float] = field(default_factory=list,
                                           metadata={"help": "known intrinsics [fx, fy, cx, cy] for PINHOLE (COLMAP's "
                                                             "parameters of camera_model, pixels, COLMAP's convention: "
                                                             "svflash calibrate's calibration.json matrix_colmap); "
                                                             "empty: estimated"})
        refine_intrinsics: bool = switch(True, help="false: camera_params stay fixed in bundle adjustment")
        min_registered: int = value_range(3, 1, None, help="fewer registered photos stop with an error")
        use_masks: bool = switch(True, help="SfM features only inside the masks (when the capture has masks/)")
        camera_distance: float = value_range(0.0, 0.0, None, help="typical camera-to-object distance in capture "
                                             "units: scales the SfM model to them (0: SfM's own unit, warned)")
        seed: int = field(default=0, metadata={"help": "random seed of SfM (pycolmap)"})
        resolution: int = hull_resolution_option()
        target_vertices: int = value_range(40000, 0, 10_000_000, help="about how many vertices")
        mask_subpixel: float = mask_subpixel_option("visual hull fallback")
        max_rejections: float = max_rejections_option("visual hull fallback")
        mvs: bool = switch(True, help="dense MVS + Poisson where pycolmap has CUDA and a GPU (else the visual "
                                          "hull)")
        mvs_depth: int = value_range(7, 4, 12, help="screened Poisson depth of the MVS points")

    outputs = ("vertices", "faces", "normals", "basis", "weights", "observations", "iteration", "info")

    @classmethod
    def prepare(cls, capture_dir, output_dir, cfg=None, progress: bool = True) -> Path:
        """The capture directory to load: ``capture_dir`` itself if it has a COLMAP model,
        else the SfM result under ``output_dir/sfm/capture`` (see ``ensure_poses``)."""
        cfg = cls(cfg).cfg
        return ensure_poses(capture_dir, output_dir, min_registered=cfg.min_registered,
                            camera_model=cfg.camera_model, mapper=cfg.mapper,
                            refine_focal_per_image=cfg.refine_focal_per_image, use_masks=cfg.use_masks,
                            progress=progress, seed=cfg.seed, camera_distance=cfg.camera_distance,
                            camera_params=list(cfg.camera_params), refine_intrinsics=cfg.refine_intrinsics)

    @staticmethod
    def _sfm_counts(capture: Capture) -> dict:
        """Counts from ``sfm.json`` next to an SfM capture, else (the capture's own model) all posed."""
        report = sfm_report(capture.source)
        if report is not None:
            data = json.loads(report.read_text())
            return {"sfm_registered": int(data["sfm_registered"]), "sfm_unregistered": int(data["sfm_unregistered"]),
                    "sfm_scale": data.get("sfm_scale")}
        return {"sfm_registered": len(capture), "sfm_unregistered": 0, "sfm": False}

    def _dense(self, capture: Capture):
        """The MVS start mesh as a State, or None (and the reason) when MVS cannot run here."""
        if not self.cfg.mvs:
            return None, "visual_hull (init.mvs=false)"
        if not cuda_mvs_available():
            return None, FALLBACK
        if not capture.source:
            return None, "visual_hull (the capture has no directory for MVS)"
        import torch

        from svflash.geometry.mesh import vertex_normals
        from svflash.geometry.mvs import dense_mesh

        root = Path(capture.source)
        # next to the SfM output when SfM ran (output/sfm/mvs), else a temporary folder: never
        # inside the user's capture
        work = root.parent / "mvs" if sfm_report(root) else Path(tempfile.mkdtemp(prefix="svflash_mvs_"))
        try:
            vertices, faces, facts = dense_mesh(root, work, self.cfg.mvs_depth, self.cfg.target_vertices)
        except Exception as error:  # noqa: BLE001 - MVS failing must not lose the run
            log.warning("init=colmap: dense MVS failed (%s); using the visual hull", error)
            return None, f"visual_hull (dense MVS failed: {error})"
        vertices = torch.as_tensor(vertices, dtype=capture.dtype, device=capture.device)
        faces = torch.as_tensor(faces, device=capture.device)
        state = State(vertices=vertices, faces=faces, normals=vertex_normals(vertices, faces), iteration=0,
                      info={**facts, "mvs": True})
        return state, None

    def __call__(self, capture: Capture, state=None) -> State:
        info = self._sfm_counts(capture)
        dense, reason = self._dense(capture)
        if dense is not None:
            log.info("init=colmap: dense MVS start mesh of %d vertices", len(dense.vertices))
            return dense.replace(info={**dense.info, **info})
        info.update(mvs=False, init_fallback=reason)
        log.info("init=colmap: starting from the visual hull: %s", reason)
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
        hull = hull_cls({"resolution": self.cfg.resolution, "target_vertices": self.cfg.target_vertices,
                         "mask_subpixel": self.cfg.mask_subpixel, "max_rejections": self.cfg.max_rejections})
        result = hull(capture, None)
        return result.replace(info={**result.info, **info})
