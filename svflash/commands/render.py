"""``svflash render result=DIR (cameras=COLMAP_MODEL_DIR | turntable=N) [lights=JSON] [envmap=EXR] out=DIR``.

Renders a result for a COLMAP model's cameras (lit by the capture's flash, per-image point
lights from ``lights=``, or a scene of point, directional and environment-map lights) or for
a turntable orbit (a GIF beside the frames).
"""
from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

from svflash.config import CommandOptions, output_path, parse_options
from svflash.errors import some_of
from svflash.io.outputs import write_json_summary
from svflash.render import DEFAULT_SUPERSAMPLE

__all__ = ["RenderOptions", "command_render"]

log = logging.getLogger("svflash")


@dataclass
class RenderOptions(CommandOptions):
    result: str = "???"
    cameras: str = ""
    out: str = output_path("dir", "???")
    lights: str = ""
    flash: str = ""
    envmap: str = ""
    envmap_scale: float = dataclasses.field(default=1.0, metadata={"range": (0.0, None)})
    envmap_rotation_deg: float = 0.0
    up: List[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 1.0],
                                        metadata={"length": 3, "range": (None, None)})
    samples: int = dataclasses.field(default=64, metadata={"range": (1, 1 << 16)})
    supersample: int = dataclasses.field(default=DEFAULT_SUPERSAMPLE, metadata={"range": (1, 8)})
    sampling: str = dataclasses.field(default="envmap", metadata={"choices": ("envmap", "mis")})
    shadows: bool = True
    background: bool = False
    seed: int = 0
    turntable: int = dataclasses.field(default=0, metadata={"range": (0, 10000)})
    elevation_deg: float = dataclasses.field(default=20.0, metadata={"range": (-89.0, 89.0)})
    fov_deg: float = dataclasses.field(default=30.0, metadata={"range": (1.0, 170.0)})
    resolution: int = dataclasses.field(default=256, metadata={"range": (8, 8192)})
    gif: bool = True
    fps: float = dataclasses.field(default=12.0, metadata={"range": (0.1, 100.0)})
    device: str = "auto"
    dtype: str = "float32"
    png: bool = True
    exposure: float = dataclasses.field(default=1.0, metadata={"range": (0.0, None)})


def _model_folder(folder: Path) -> Path:
    """``cameras=``'s COLMAP model: the folder itself, or, for a capture folder, its ``sparse/0``
    (or ``sparse``) as the capture format has it."""
    from svflash.io.colmap import find_model_dir

    found = find_model_dir(folder) if folder.is_dir() else None
    if found is not None and found != folder:
        log.info("cameras=%s: using the capture's model %s", folder, found)
    return found or folder


def _read_lights(path: str, dtype, device) -> tuple[dict, list]:
    """A lights file: per-image point lights ``{name: {position, intensity}}`` (returned
    first, as name -> PointLight) or a scene ``{"lights": [...]}`` for every view (returned
    second, the raw entries). Every entry is checked here, before any view is rendered."""
    from svflash.config import ConfigError
    from svflash.render.lights import point_lights_from_json

    file = Path(path)
    try:
        data = json.loads(file.read_text())
    except FileNotFoundError:
        raise ConfigError(f"lights={path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"lights={path}: not valid JSON ({error})") from None
    if isinstance(data, dict) and isinstance(data.get("lights"), list):
        if not data["lights"]:
            raise ConfigError(f"lights={path}: its \"lights\" list is empty; add lights, or leave lights= out to "
                              "render with the flash")
        return {}, data["lights"]
    if not isinstance(data, dict):
        raise ConfigError(f"lights={path}: must map image names to {{\"position\": [x,y,z], \"intensity\": [r,g,b]}} "
                          "or be a scene file {\"lights\": [{\"type\": \"point\"|\"directional\"|\"envmap\", ...}]}")
    return point_lights_from_json(data, path, dtype, device), []


def _light_keys(name: str) -> tuple:
    """The lights-file names that mean image ``name``: itself, ``<stem>.exr`` and ``<stem>``."""
    stem = Path(name).stem
    return name, f"{stem}.exr", stem


def _light_for(lights: dict, name: str):
    return next((lights[key] for key in _light_keys(name) if key in lights), None)


def _unmatched_lights(lights: dict, names: List[str]) -> List[str]:
    """Names of a per-image lights file that match no view (a typo lights nothing)."""
    known = {key for name in names for key in _light_keys(name)}
    return [name for name in lights if name not in known]


def command_render(arguments: List[str]) -> int:
    import torch

    from svflash.config import ConfigError
    from svflash.io.capture import read_flash
    from svflash.io.colmap import read_model
    from svflash.io.images import write_exr, write_png
    from svflash.io.outputs import refuse_writing_over_inputs
    from svflash.io.result import load_result
    from svflash.pipeline import resolve_device
    from svflash.progress import progress_bar
    from svflash.render.envmap import load_envmap
    from svflash.render.lights import headlight, lights_from_json
    from svflash.render.rasterize import Rasterizer
    from svflash.render.relight import render_relit
    from svflash.render.shade import PointLight, render_view
    from svflash.render.shadows import ShadowCaster
    from svflash.render.turntable import turntable_views, write_gif

    options = parse_options(RenderOptions, arguments, "render")
    refuse_writing_over_inputs(options.out, "out", results=False)   # its frames are named after the photos
    if not any(options.up):  # its length: validate_fields
        raise ConfigError(f"up={options.up}: give a non-zero axis [x, y, z]")
    if bool(options.cameras) == bool(options.turntable):
        raise ConfigError("`svflash render` needs cameras=COLMAP_MODEL_DIR or turntable=N (frames orbiting the "
                          "object), one of the two")
    device = resolve_device(options.device)
    dtype = getattr(torch, options.dtype)
    state, _ = load_result(options.result, dtype=dtype, device=device)
    if state.basis is None:
        raise ConfigError(f"result={options.result}: has no basis.json and no weights; `svflash render` needs a "
                          "result with reflectance (a run with the brdf and weights stages)")
    if options.turntable:
        views, model_dir = turntable_views(state.vertices, options.turntable, options.resolution,
                                           options.elevation_deg, options.fov_deg, options.up, dtype, device), None
    else:
        model_dir = _model_folder(Path(options.cameras))
        views = [(name, torch.as_tensor(pose.intrinsics, dtype=dtype, device=device),
                  torch.as_tensor(pose.world_to_camera, dtype=dtype, device=device), pose.width, pose.height)
                 for name, pose in sorted(read_model(model_dir).items())]
    per_image, scene = _read_lights(options.lights, dtype, device) if options.lights else ({}, [])
    unmatched = _unmatched_lights(per_image, [name for name, *_ in views])
    if per_image and len(unmatched) == len(per_image):
        raise ConfigError(f"lights={options.lights}: none of its {len(per_image)} image names ({some_of(unmatched)}) "
                          f"is a camera's image name (such as {views[0][0]}); name the lights after the images")
    if unmatched:
        log.warning("lights=%s: %s match no camera's image name; those lights are not used", options.lights,
                    some_of(unmatched))
    scene_lights = lights_from_json(scene, options.lights, dtype, device, options.up) if scene else []
    if options.envmap:
        scene_lights.append(load_envmap(options.envmap, options.envmap_scale, options.envmap_rotation_deg,
                                        options.up, dtype, device))
    flash = None
    if not scene_lights and model_dir is not None and len(per_image) < len(views):
        flash_file = Path(options.flash) if options.flash else _find_flash_yaml(model_dir)
        if flash_file is None:
            raise ConfigError(f"no lights given and no flash.yaml found above {model_dir}; pass flash=FILE, "
                              "lights=JSON or envmap=FILE")
        flash = read_flash(flash_file)
    relit = bool(scene_lights) or model_dir is None
    caster = ShadowCaster(state.vertices, state.faces) if options.shadows else False  # every light's shadows
    samplers = {}
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    written, previews = [], []
    sizes = {(width, height) for _, _, _, width, height in views}
    rasterizers = {}
    try:
        for index, (name, intrinsics, world_to_camera, width, height) in enumerate(progress_bar(views, "rendering")):
            size = (width * options.supersample, height * options.supersample)
            if size not in rasterizers:
                rasterizers[size] = Rasterizer(state.vertices, state.faces, *size)
            if relit:
                lights = scene_lights or [headlight(world_to_camera, state.vertices, state.basis.shape[1])]
                image, _ = render_relit(state, intrinsics, world_to_camera, width, height, lights, options.samples,
                                        caster, options.seed + index, rasterizers[size], options.background,
                                        samplers=samplers, sampling=options.sampling,
                                        progress=len(views) == 1, supersample=options.supersample)
            else:
                light = _light_for(per_image, name)
                if light is None:
                    rotation, translation = world_to_camera[:3, :3], world_to_camera[:3, 3]
                    local = torch.as_tensor(flash["position"], dtype=dtype, device=device)
                    position = rotation.T @ (local - translation)
                    light = PointLight(position, torch.as_tensor(flash["intensity"], dtype=dtype, device=device))
                image, _ = render_view(state, intrinsics, world_to_camera, width, height, light,
                                       rasterizer=rasterizers[size], supersample=options.supersample,
                                       shadows=caster or None)
            array = image.permute(1, 2, 0).cpu().numpy()
            stem = Path(name).stem
            write_exr(out / f"{stem}.exr", array)
            if options.png or (model_dir is None and options.gif):
                write_png(out / "preview" / f"{stem}.png", array, exposure=options.exposure)
                previews.append(out / "preview" / f"{stem}.png")
            written.append(f"{stem}.exr")
    finally:
        for raster in rasterizers.values():
            raster.close()
    summary = {"out": str(out), "images": written, "sizes": sorted(sizes)}
    if model_dir is None and options.gif:
        write_gif(out / "turntable.gif", previews, options.fps)
        summary["gif"] = str(out / "turntable.gif")
    print(f"rendered {len(written)} views into {out}")
    write_json_summary(options.json, summary)
    return 0


def _find_flash_yaml(model_dir: Path) -> Optional[Path]:
    for parent in [model_dir, *model_dir.resolve().parents][:4]:
        if (parent / "flash.yaml").is_file():
            return parent / "flash.yaml"
    return None

