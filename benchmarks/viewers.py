"""svflash's glb in Blender against svflash's own render: what a user importing the export sees.

    python benchmarks/viewers.py --result RUN --capture DIR [--views 0,4] [--size 256]
        [--samples 64] [--shading NORMALS|SMOOTH] [--out DIR] [--json FILE]

exports ``RUN`` (``svflash export``, y-up), renders each chosen photo's view of ``DIR`` in
Blender (headless, Cycles on the CPU) with a point light at the photo's flash, renders the same
with svflash, and prints per view the PSNR (linear, over the pixels both cover, eroded by one
pixel) and the display PSNR (clip to [0, 1], gamma 1/2.2); ``--out`` gets each pair side by side
as PNG (Blender left, svflash right). The test suite uses ``render_glb_blender``.

Blender comes from Debian's package (``.ci/install.sh``). The scene: the glb imported with
Blender's own glTF importer, a black world, one point light of radius 0, direct light only
(``max_bounces = 0``, as svflash renders), a box pixel filter, the Standard view transform,
and a 32-bit linear EXR out, so the pixels are linear radiance comparable with svflash's.

NUMPY_NOTE: Debian 12's Blender 3.4 with its numpy 1.24 cannot import any glb that has normals
with the importer's default "Shading: Use Normal Data" (``AttributeError: module 'numpy' has no
attribute 'bool'`` in ``set_poly_smoothing``, Blender's bug, whatever the file). The render here
restores the alias before importing, to test the default path; a user picks "Shading: Smooth"
(``import_shading="SMOOTH"``), which ``shading="SMOOTH"`` tests.

Units: svflash's point light of intensity I (radiance = f·I·cos/d²) is a Blender point light
of power 4π·I watts (Blender's point-light watts are radiant flux: irradiance P / (4π d²)).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

BLENDER = shutil.which("blender", path="/usr/local/bin:/usr/bin:/bin") or "blender"
INSTALL_HINT = "install Debian's blender package (`bash .ci/install.sh` does: apt-get install blender)"
# glTF's y-up frame to Blender's z-up one, as Blender's importer turns it: (x, y, z) -> (x, -z, y)
GLTF_TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

SCRIPT = r'''
import json, math, sys
import bpy, mathutils, numpy
params = json.load(open(sys.argv[sys.argv.index("--") + 1]))
if "bool" not in vars(numpy):
    numpy.bool = bool  # Blender 3.4's importer uses np.bool, gone in numpy 1.24 (Debian 12's); see NUMPY_NOTE
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=params["glb"], import_shading=params["shading"])
scene = bpy.context.scene
scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = params["samples"]
scene.cycles.use_denoising = False
scene.cycles.max_bounces = 0
scene.cycles.pixel_filter_type = "BOX"
scene.cycles.seed = 0
scene.render.threads_mode = "FIXED"
scene.render.threads = params["threads"]
scene.render.resolution_x, scene.render.resolution_y = params["width"], params["height"]
scene.render.resolution_percentage = 100
scene.render.film_transparent = True
scene.view_settings.view_transform = "Standard"
scene.view_settings.look = "None"
scene.view_settings.exposure = 0.0
scene.view_settings.gamma = 1.0
scene.render.image_settings.file_format = "OPEN_EXR"
scene.render.image_settings.color_depth = "32"
scene.render.image_settings.color_mode = "RGBA"
world = bpy.data.worlds.new("black")
world.use_nodes = True
world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
scene.world = world
camera = bpy.data.cameras.new("camera")
camera.sensor_fit = "HORIZONTAL"
camera.sensor_width = 36.0
camera.lens = params["lens_mm"]
camera.shift_x, camera.shift_y = params["shift"]
camera.clip_start, camera.clip_end = params["clip"]
camera_object = bpy.data.objects.new("camera", camera)
camera_object.matrix_world = mathutils.Matrix(params["camera_to_world"])
scene.collection.objects.link(camera_object)
scene.camera = camera_object
light = bpy.data.lights.new("flash", "POINT")
light.energy = params["power_watts"]
light.color = params["colour"]
light.shadow_soft_size = 0.0
light_object = bpy.data.objects.new("flash", light)
light_object.location = params["light_position"]
scene.collection.objects.link(light_object)
scene.render.filepath = params["out"]
bpy.ops.render.render(write_still=True)
'''


def blender_available() -> bool:
    return shutil.which(BLENDER) is not None


def render_glb_blender(glb: Path, intrinsics: np.ndarray, world_to_camera: np.ndarray, width: int, height: int,
                       light_position: np.ndarray, light_intensity: np.ndarray, near: float, far: float,
                       samples: int = 64, threads: int = 2, timeout: float = 300, shading: str = "NORMALS") -> tuple:
    """Render ``glb`` in Blender. The camera ``intrinsics (3, 3)``, ``world_to_camera (4, 4)``
    and the light's ``position (3,)`` are in the glb's own (glTF, y-up) frame; ``intensity (3,)``
    is svflash's. Returns ``(H, W, 4)`` float32 linear RGBA (alpha: coverage) and Blender's
    output (stdout + stderr), for checking the importer's messages."""
    if not blender_available():
        raise RuntimeError(f"blender is not installed; {INSTALL_HINT}")
    if width < height:
        raise ValueError(f"width {width} < height {height}: the principal point's shift is in units of the width")
    to_blender = np.eye(4)
    to_blender[:3, :3] = GLTF_TO_BLENDER
    # Blender's camera looks down its -z with y up, OpenCV's down +z with y down
    camera_to_world = to_blender @ np.linalg.inv(world_to_camera) @ np.diag([1.0, -1.0, -1.0, 1.0])
    intensity = np.asarray(light_intensity, np.float64)
    peak = float(intensity.max())
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        params = {"glb": str(glb), "out": str(folder / "render.exr"), "shading": shading,
                  "width": int(width), "height": int(height),
                  "samples": int(samples), "threads": int(threads),
                  "lens_mm": float(intrinsics[0, 0]) * 36.0 / width,   # a 36 mm wide sensor
                  # the principal point's offset, in units of the larger side (the width), y up
                  "shift": [(width / 2 - float(intrinsics[0, 2])) / width,
                            (float(intrinsics[1, 2]) - height / 2) / width],
                  "clip": [float(near), float(far)], "camera_to_world": camera_to_world.tolist(),
                  "power_watts": 4 * math.pi * peak, "colour": (intensity / peak).tolist(),
                  "light_position": (GLTF_TO_BLENDER @ np.asarray(light_position, np.float64)).tolist()}
        (folder / "params.json").write_text(json.dumps(params))
        (folder / "render.py").write_text(SCRIPT)
        completed = subprocess.run([BLENDER, "-b", "--factory-startup", "--python-exit-code", "3",
                                    "--python", str(folder / "render.py"), "--", str(folder / "params.json")],
                                   capture_output=True, text=True, timeout=timeout, env=blender_environment())
        log = completed.stdout + completed.stderr
        if completed.returncode != 0:
            raise RuntimeError(f"blender exited {completed.returncode}:\n{log[-3000:]}")
        image = read_rgba_exr(folder / "render.exr")
    return image, log


def blender_environment() -> dict:
    """A plain environment for Blender: the system's PATH (Blender's embedded Python finds its
    home, and so Debian's numpy, from the ``python3`` on PATH: pyenv's or a venv's would hide it),
    HOME and the locale; no LD_LIBRARY_PATH (opencv sets one into this Python's prefix)."""
    keep = ("HOME", "LANG", "LC_ALL", "TMPDIR", "USER")
    environment = {key: os.environ[key] for key in keep if key in os.environ}
    environment["PATH"] = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
    return environment


def read_rgba_exr(path: Path) -> np.ndarray:
    """``(H, W, 4)`` float32 RGBA of an EXR (OpenEXR)."""
    import OpenEXR

    with OpenEXR.File(str(path)) as file:
        channels = file.channels()
        if "RGBA" in channels:
            return np.asarray(channels["RGBA"].pixels, np.float32)
        return np.stack([np.asarray(channels[name].pixels, np.float32) for name in "RGBA"], axis=-1)


def in_export_frame(rotation: np.ndarray, world_to_camera: np.ndarray, position: np.ndarray) -> tuple:
    """A capture camera ``(4, 4)`` and a point ``(3,)`` moved into the exports' frame
    (``rotation`` ``(3, 3)``: the export summary's ``frame.rotation``)."""
    turn = np.eye(4)
    turn[:3, :3] = rotation
    return world_to_camera @ turn.T, rotation @ position


def psnr_db(image: np.ndarray, reference: np.ndarray, mask: np.ndarray, peak: float) -> float:
    """PSNR (dB) of ``image`` against ``reference`` ``(H, W, 3)`` over ``mask`` ``(H, W)``."""
    error = float(np.mean((image[mask] - reference[mask]) ** 2))
    return 10 * math.log10(peak ** 2 / max(error, 1e-30))


def compare_view(state, capture, index: int, glb: Path, rotation: np.ndarray, size: int, samples: int,
                 shading: str = "NORMALS") -> dict:
    """Blender's and svflash's renders of photo ``index``'s view, lit by its flash, and their
    PSNRs (linear: peak = svflash's brightest pixel; display: clip, gamma 1/2.2, peak 1)."""
    from scipy.ndimage import binary_erosion

    from svflash.render.shade import flash_light, render_view
    from svflash.render.shadows import ShadowCaster

    intrinsics = capture.cameras.intrinsics[index].clone()
    intrinsics[:2] *= size / capture.cameras.width
    height = int(round(capture.cameras.height * size / capture.cameras.width))
    world_to_camera = capture.cameras.world_to_camera[index]
    light = flash_light(capture, index)
    caster = ShadowCaster(state.vertices, state.faces)  # Cycles renders the light's shadows
    reference, covered = render_view(state, intrinsics.to(state.dtype), world_to_camera.to(state.dtype), size, height,
                                     light, shadows=caster)
    reference, covered = reference.permute(1, 2, 0).numpy(), covered.numpy()
    distance = float(np.linalg.norm(np.linalg.inv(world_to_camera.numpy())[:3, 3]))
    camera, position = in_export_frame(rotation, world_to_camera.double().numpy(), light.position.double().numpy())
    image, log = render_glb_blender(glb, intrinsics.double().numpy(), camera, size, height, position,
                                    light.intensity.double().numpy(), 0.1 * distance, 10 * distance, samples,
                                    shading=shading)
    mask = binary_erosion(covered & (image[..., 3] > 0.99))
    display = [np.clip(values, 0.0, 1.0) ** (1 / 2.2) for values in (image[..., :3], reference)]
    warnings = [line for line in log.splitlines() if "warning" in line.lower() or "error" in line.lower()]
    return {"view": capture.names[index], "pixels": int(mask.sum()),
            "coverage_agreement": float(mask.sum() / max(1, binary_erosion(covered).sum())),
            "psnr_db": psnr_db(image[..., :3], reference, mask, float(reference[mask].max())),
            "display_psnr_db": psnr_db(*display, mask, 1.0), "importer_warnings": warnings,
            "images": (image[..., :3], reference)}


def main(argv=None) -> dict:
    import argparse
    import sys
    import tempfile

    import torch

    from svflash.export.writer import export_result
    from svflash.io.capture import load_capture
    from svflash.io.images import write_png
    from svflash.io.result import load_result

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--result", required=True, type=Path)
    parser.add_argument("--capture", required=True, type=Path)
    parser.add_argument("--views", default="0", help="photo indices, comma-separated")
    parser.add_argument("--size", type=int, default=256, help="render width in pixels")
    parser.add_argument("--samples", type=int, default=64, help="Cycles samples per pixel")
    parser.add_argument("--resolution", type=int, default=1024, help="texture resolution of the export")
    parser.add_argument("--shading", default="NORMALS", choices=("NORMALS", "SMOOTH", "FLAT"),
                        help="Blender's glTF import shading (NORMALS: its default, the file's normals)")
    parser.add_argument("--out", type=Path, help="folder for the side-by-side PNGs and the export")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    if not blender_available():
        sys.exit(f"blender is not on PATH; {INSTALL_HINT}")
    capture = load_capture(args.capture)
    state, _ = load_result(args.result, dtype=torch.float64)
    with tempfile.TemporaryDirectory() as scratch:
        export_dir = (args.out / "export") if args.out else Path(scratch) / "export"
        summary = export_result(args.result, export_dir, {"gltf"}, args.resolution)
        rotation = np.array(summary["frame"]["rotation"])
        rows = []
        for index in [int(v) for v in args.views.split(",")]:
            row = compare_view(state, capture, index, export_dir / "model.glb", rotation, args.size, args.samples,
                               args.shading)
            blender_image, svflash_image = row.pop("images")
            if args.out:
                write_png(args.out / f"blender_vs_svflash_{index}.png",
                          np.concatenate([blender_image, svflash_image], axis=1))
            rows.append(row)
    print(f"{'view':>16} {'pixels':>7} {'PSNR dB':>8} {'display dB':>10} {'warnings':>8}")
    for row in rows:
        print(f"{row['view']:>16} {row['pixels']:>7} {row['psnr_db']:>8.2f} {row['display_psnr_db']:>10.2f} "
              f"{len(row['importer_warnings']):>8}")
    report = {"result": str(args.result), "capture": str(args.capture), "size": args.size, "samples": args.samples,
              "shading": args.shading,
              "material": summary["material"], "gltf": summary["gltf"], "views": rows}
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
