"""The alternating loop: init, then (observe -> brdf -> weights -> normals -> geometry) repeated.

Photos are split into train and test by a seeded shuffle; stages see only the training
photos. After each iteration the train/test photometric RMSE is measured with the package's
renderer (when the state has a basis and weights), logged, stored in ``metrics.json`` and the
state is checkpointed, so an interrupted run resumes from its last finished iteration. The
loop stops when the test RMSE rises (the best iteration's state is kept) or at
``pipeline.max_iterations``.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Dict, Optional

import torch

from svflash.types import Capture, State

__all__ = ["split_photos", "resolve_device", "run_pipeline", "CHECKPOINT_DIR"]

log = logging.getLogger("svflash")
CHECKPOINT_DIR = "checkpoints"


def split_photos(count: int, test_fraction: float, seed: int) -> torch.Tensor:
    """``(K,)`` bool train mask: a seeded shuffle, ``round(test_fraction * K)`` held out
    (at least one when ``test_fraction > 0`` and K > 1)."""
    test_count = int(round(test_fraction * count))
    if test_fraction > 0 and count > 1:
        test_count = max(1, min(test_count, count - 1))
    order = torch.randperm(count, generator=torch.Generator().manual_seed(seed))
    train = torch.ones(count, dtype=torch.bool)
    train[order[:test_count]] = False
    return train


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        from svflash.config import ConfigError
        raise ConfigError("device=cuda but no CUDA device is available; use device=cpu or device=auto")
    return torch.device(name)


def _json_ready(value):
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, torch.Tensor):
        return value.tolist()
    return value


def _summarise_info(info: dict) -> dict:
    return {k: v for k, v in info.items() if isinstance(v, (int, float, str, bool))}


def _checkpoint(output: Path, state: State, metrics: dict, best: Optional[State]) -> None:
    directory = output / CHECKPOINT_DIR
    directory.mkdir(parents=True, exist_ok=True)
    payload = {"state": dataclasses.replace(state, observations=None), "metrics": metrics,
               "best": None if best is None else dataclasses.replace(best, observations=None)}
    temporary = directory / "latest.pt.tmp"
    torch.save(payload, temporary)
    temporary.replace(directory / "latest.pt")


def _load_checkpoint(output: Path, device, dtype):
    path = output / CHECKPOINT_DIR / "latest.pt"
    if not path.is_file():
        return None
    payload = torch.load(path, weights_only=False, map_location=device)
    state = payload["state"].to(device, dtype)
    best = payload["best"].to(device, dtype) if payload["best"] is not None else None
    return state, payload["metrics"], best


def mean_normal_angle(state: State) -> float:
    """Mean angle (degrees) between the geometric and the shading normals."""
    cosine = (state.geometric_normals() * state.shading_normals()).sum(-1).clamp(-1.0, 1.0)
    return float(torch.rad2deg(torch.arccos(cosine)).mean())


def mesh_change(previous: tuple, state: State) -> Dict[str, Optional[float]]:
    """Hausdorff distance (mean, max) from the new mesh to the previous one; 0 if unchanged."""
    vertices, faces = previous
    if vertices.shape == state.vertices.shape and faces.shape == state.faces.shape and \
            torch.equal(vertices, state.vertices) and torch.equal(faces, state.faces):
        return {"hausdorff_mean": 0.0, "hausdorff_max": 0.0}
    from svflash.geometry.surface import hausdorff

    distance = hausdorff(state.vertices.cpu().numpy(), state.faces.cpu().numpy(), vertices.cpu().numpy(),
                         faces.cpu().numpy())
    return {"hausdorff_mean": distance["mean"], "hausdorff_max": distance["max"]}


def _photometric(state: State, capture: Capture, progress: bool) -> Dict[str, Optional[float]]:
    from svflash.render.shade import photometric_error

    if state.basis is None or state.weights is None:
        return {"train_rmse": None, "test_rmse": None, "test_psnr_db": None}
    train = photometric_error(state, capture, capture.train, progress=progress)
    result = {"train_rmse": train["rmse"], "test_rmse": None, "test_psnr_db": None,
              "train_psnr_db": train["psnr_db"]}
    if capture.test.any():
        test = photometric_error(state, capture, capture.test, progress=progress)
        result.update(test_rmse=test["rmse"], test_psnr_db=test["psnr_db"])
    return result


def patience_spent(iteration: int, best_iteration: int, patience: int) -> bool:
    """Whether to stop: ``patience`` iterations in a row have passed without a new best test RMSE."""
    return iteration - best_iteration >= patience


def run_pipeline(cfg, output: Path) -> dict:
    """Run the configured reconstruction and write its outputs into ``output``.

    Args:
        cfg: the composed run config (``svflash.config.RunConfig`` layout, DictConfig).
    Returns:
        the metrics dict also written to ``output/metrics.json``.
    """
    from omegaconf import OmegaConf

    from svflash.config import stage_from_config
    from svflash.io.capture import load_capture
    from svflash.io.result import save_result
    from svflash.registry import KINDS

    from svflash.progress import set_enabled

    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    set_enabled(cfg.progress)
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    dtype = getattr(torch, cfg.dtype)
    stages = {kind: stage_from_config(kind, cfg[kind]) for kind in KINDS}
    for kind in ("init", "observe"):
        if stages[kind] is None:
            from svflash.config import ConfigError
            raise ConfigError(f"{kind}=none is not allowed: every run needs an {kind} stage")
    (output / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))

    started = time.perf_counter()
    capture_dir = type(stages["init"]).prepare(cfg.capture, output, stages["init"].cfg, cfg.progress)
    capture = load_capture(capture_dir, dtype=dtype, device=device, progress=cfg.progress)
    capture = capture.with_split(split_photos(len(capture), cfg.pipeline.test_fraction, cfg.pipeline.split_seed))
    train_capture = capture.subset(capture.train)
    log.info("capture %s: %d photos (%d train, %d test), %dx%d, on %s/%s", cfg.capture, len(capture),
             int(capture.train.sum()), int(capture.test.sum()), capture.cameras.width, capture.cameras.height,
             device, cfg.dtype)

    resumed = _load_checkpoint(output, device, dtype) if cfg.pipeline.resume else None
    if resumed is not None:
        state, metrics, best = resumed
        log.info("resuming from %s after iteration %d", output / CHECKPOINT_DIR, state.iteration)
    else:
        metrics = {"capture": str(cfg.capture), "photos": {"train": [n for n, t in zip(capture.names, capture.train) if t],
                                                           "test": [n for n, t in zip(capture.names, capture.train) if not t]},
                   "init": {}, "iterations": [], "stopped": None}
        best = None
        tick = time.perf_counter()
        state = stages["init"](train_capture, None)
        metrics["init"] = {"seconds": time.perf_counter() - tick, **_summarise_info(state.info)}
        from svflash.io.result import save_mesh
        save_mesh(output / "init_mesh.ply", state.vertices, state.faces)
        log.info("init=%s: %d vertices, %d faces (%.1f s)", stages["init"].name, state.num_vertices,
                 len(state.faces), metrics["init"]["seconds"])

    best_test = min((it["test_rmse"] for it in metrics["iterations"] if it.get("test_rmse") is not None),
                    default=math.inf)
    stopped = metrics.get("stopped")
    while stopped is None and state.iteration < cfg.pipeline.max_iterations:
        record = {"iteration": state.iteration + 1, "seconds": {}, "stages": {}}
        previous_mesh = (state.vertices, state.faces)
        for kind in cfg.pipeline.stages:
            stage = stages[kind]
            if stage is None:
                continue
            if kind == "geometry" and state.normals is not None:
                record["normal_angle_deg"] = mean_normal_angle(state)
            tick = time.perf_counter()
            state = stage(train_capture, state.replace(info={}))
            seconds = time.perf_counter() - tick
            facts = _summarise_info(state.info)
            record["seconds"][kind] = seconds
            record["stages"][kind] = {"name": stage.name, **facts}
            log.info("iteration %d %s=%s: %.2f s %s", record["iteration"], kind, stage.name, seconds,
                     " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in facts.items()))
        state = state.replace(iteration=state.iteration + 1)
        if "normal_angle_deg" not in record and state.normals is not None:
            record["normal_angle_deg"] = mean_normal_angle(state)
        record.update(mesh_change(previous_mesh, state))
        tick = time.perf_counter()
        record.update(_photometric(state, capture, cfg.progress))
        record["seconds"]["evaluate"] = time.perf_counter() - tick
        metrics["iterations"].append(record)
        test_rmse = record.get("test_rmse")
        if test_rmse is not None:
            log.info("iteration %d: train RMSE %.5g, test RMSE %.5g (test PSNR %.2f dB)", record["iteration"],
                     record["train_rmse"], test_rmse, record["test_psnr_db"])
        if test_rmse is None or test_rmse <= best_test:
            best, best_test = state, (test_rmse if test_rmse is not None else best_test)
        elif cfg.pipeline.stop_when_test_rises:
            if patience_spent(record["iteration"], best.iteration, cfg.pipeline.patience):
                stopped = {"reason": "test RMSE rose", "iteration": record["iteration"],
                           "best_iteration": best.iteration}
                log.info("test RMSE rose at iteration %d; keeping iteration %d", record["iteration"], best.iteration)
            else:
                log.info("test RMSE rose at iteration %d (best: iteration %d); going on (pipeline.patience=%d)",
                         record["iteration"], best.iteration, cfg.pipeline.patience)
        metrics["stopped"] = stopped
        _checkpoint(output, state, metrics, best)
    if stopped is None:
        metrics["stopped"] = {"reason": "max_iterations", "iteration": state.iteration,
                              "best_iteration": (best or state).iteration}
    final = state if cfg.pipeline.keep == "last" or best is None else best
    metrics["best_iteration"] = final.iteration
    metrics["seconds_total"] = metrics.get("seconds_total", 0.0) + time.perf_counter() - started
    save_result(output, final)
    (output / "metrics.json").write_text(json.dumps(_json_ready(metrics), indent=1))
    from svflash.plots import plot_iterations
    plot_iterations(metrics, output / "iterations.png")
    log.info("wrote %s (mesh.ply%s, metrics.json, config.yaml) in %.1f s", output,
             ", basis.json" if final.basis is not None else "", metrics["seconds_total"])
    return metrics
