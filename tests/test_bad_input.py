"""Bad input and faults as a new user meets them (issue 14): never a wrong answer with exit 0.

One table: each case breaks a copy of the synthetic capture, of a finished run, or an
argument, runs one command in this process and checks that it stops with exit status 2
(1 for `svflash check`, whose report lists errors; 130 for Ctrl-C), that exactly one line
says so and names the file or key, that no traceback is printed, and that the files of the
finished run in OUT are byte for byte as they were. The cases named after an issue item
("1 ...", "3 ...") were wrong or crashed before; "works" cases already stopped cleanly.
Then the behaviours that are not refusals: resume, sweeps, Ctrl-C of a real run, warnings.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from support import FINISHED_RUN_OVERRIDES, as_png16, uniform_mosaic, write_dng

from svflash.cli import main
from svflash.io.images import read_image, write_exr, write_png

RUN = FINISHED_RUN_OVERRIDES  # the finished run's overrides: the same command resumes it


@dataclass
class Paths:
    """What a case works on: ``capture`` (a copy it may break), ``clean`` (the session's
    capture, never changed), ``out`` (a copy of a finished run whose files must not change),
    ``tmp`` (an empty folder)."""
    capture: Path
    clean: Path
    out: Path
    tmp: Path
    monkeypatch: pytest.MonkeyPatch


CASES = {}
# Cases that fail inside the run's Hydra job, which records itself (.hydra/, svflash.log) first.
IN_JOB = set()
HYDRA_RECORDS = (".hydra/", "svflash.log")


def case(name: str, code: int = 2, in_job: bool = False):
    """Register ``build(paths) -> (argv, [texts the error line must contain])``."""
    def register(build):
        CASES[name] = (build, code)
        if in_job:
            IN_JOB.add(name)
        return build
    return register


def run_args(capture, out, *extra):
    return ["run", f"capture={capture}", f"output={out}", *RUN, *extra]


def rewrite_photo(capture: Path, name: str, change) -> Path:
    path = capture / "images" / name
    write_exr(path, change(read_image(path)))
    return path


def zero_first_quaternion(model: Path) -> None:
    """Set QW QX QY QZ of the first pose to 0 wherever the text model stores poses."""
    for name, start in (("images.txt", 1), ("frames.txt", 2)):
        path = model / name
        if not path.is_file():
            continue
        lines = path.read_text().splitlines()
        first = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
        parts = lines[first].split()
        parts[start:start + 4] = ["0", "0", "0", "0"]
        lines[first] = " ".join(parts)
        path.write_text("\n".join(lines) + "\n")


def lights_file(folder: Path, data) -> Path:
    path = folder / "lights.json"
    path.write_text(json.dumps(data))
    return path


def render_args(paths: Paths, *extra):
    return ["render", f"result={paths.out}", f"cameras={paths.clean / 'sparse' / '0'}", f"out={paths.tmp / 'views'}",
            "png=false", *extra]


# --- 1. reusing an output folder returned the old result -------------------------------

@case("1 reused output, another config")
def _(p):
    return run_args(p.clean, p.out, "brdf.num_basis=3"), [str(p.out), "brdf.num_basis: 2 -> 3", "pipeline.resume=false"]


@case("1 reused output, another capture")
def _(p):
    rewrite_photo(p.capture, "view_003.exr", lambda image: image * 1.01)
    return run_args(p.capture, p.out), [str(p.out), "view_003.exr", "pipeline.resume=false"]


# --- 2. a failed run damaged a finished one ----------------------------------------------

@case("2 photo without a pose, resume=false")
def _(p):
    shutil.copy(p.capture / "images" / "view_000.exr", p.capture / "images" / "extra_photo.exr")
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["extra_photo.exr", "has no pose"]


@case("2 photo without a pose, into the finished output")
def _(p):
    shutil.copy(p.capture / "images" / "view_000.exr", p.capture / "images" / "extra_photo.exr")
    return run_args(p.capture, p.out), ["extra_photo.exr", "pipeline.resume=false"]


# --- 3. invalid values that passed -------------------------------------------------------

def falloff(p, values):
    flash = yaml.safe_load((p.capture / "flash.yaml").read_text())
    flash["falloff"] = {"angles_deg": [0, 30, 60], "values": values}
    (p.capture / "flash.yaml").write_text(yaml.safe_dump(flash))


@case("3 falloff negative")
def _(p):
    falloff(p, [1.0, -0.5, 0.2])
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["flash.yaml", "falloff.values"]


@case("3 falloff NaN")
def _(p):
    falloff(p, [1.0, float("nan"), 0.2])
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["flash.yaml", "falloff.values"]


@case("3 falloff negative, check", code=1)
def _(p):
    falloff(p, [1.0, -0.5, 0.2])
    return ["check", f"capture={p.capture}"], ["flash.yaml", "falloff.values"]


@case("3 negative pixels")
def _(p):
    rewrite_photo(p.capture, "view_002.exr", lambda image: -image)
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["view_002.exr", "negative"]


@case("3 zero quaternion")
def _(p):
    zero_first_quaternion(p.capture / "sparse" / "0")
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["sparse/0", "view_000.exr", "unit quaternion"]


@case("3 all-black photos")
def _(p):
    for path in sorted((p.capture / "images").glob("*.exr")):
        rewrite_photo(p.capture, path.name, np.zeros_like)
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["view_000.exr", "all-black"]


@case("3 negative light intensity")
def _(p):
    lights = lights_file(p.tmp, {"view_001.exr": {"position": [0, 0, 1], "intensity": [-1, 1, 1]}})
    return render_args(p, f"lights={lights}"), [str(lights), "view_001.exr", "negative"]


@case("3 synth exposures=[0]")
def _(p):
    return ["synth", f"out={p.tmp / 's'}", "exposures=[0]"], ["exposures=[0"]


@case("3 synth noise=-1")
def _(p):
    return ["synth", f"out={p.tmp / 's'}", "noise=-1"], ["noise=-1"]


def run_with_capture_yaml(p, extra: str) -> list:
    """A fresh run of the capture whose capture.yaml is metres, linear, and the ``extra`` lines."""
    (p.capture / "capture.yaml").write_text("units: m\ncolour_space: linear\n" + extra)
    return run_args(p.capture, p.out, "pipeline.resume=false")


@case("3 saturation 2.5")
def _(p):
    return run_with_capture_yaml(p, "saturation: 2.5\n"), ["capture.yaml", "saturation=2.5"]


# --- 5. crashes after work had begun -----------------------------------------------------

@case("5 fully saturated photo")
def _(p):
    as_png16(p.capture, white=("view_004",))  # the others as they are, view_004 all white
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["view_004.png", "clipped"]


@case("5 unknown stage kind")
def _(p):
    return run_args(p.clean, p.out, "pipeline.stages=[observe,banana]"), ["pipeline.stages", "'banana'"]


# --- 6. tracebacks instead of one line ---------------------------------------------------

@case("6 run output= is a file")
def _(p):
    return run_args(p.clean, p.out / "mesh.ply"), ["output=", "mesh.ply", "is a file"]


@case("6 run output= read-only")
def _(p):
    locked = p.tmp / "locked"
    locked.mkdir()
    real = os.access
    p.monkeypatch.setattr(os, "access", lambda path, mode, **kw: False if Path(path) == locked else real(path, mode))
    return run_args(p.clean, locked / "out"), ["output=", "not writable"]


@case("6 render out= is a file")
def _(p):
    return ["render", f"result={p.out}", "turntable=1", f"out={p.out / 'mesh.ply'}"], ["out=", "is a file"]


@case("6 render json= is a folder")
def _(p):
    return render_args(p, f"json={p.tmp}"), ["json=", "is a folder"]


@case("6 render supersample=0")
def _(p):
    return render_args(p, "supersample=0"), ["supersample=0", "between 1 and 8"]


@case("6 synth out= is a file")
def _(p):
    return ["synth", f"out={p.out / 'mesh.ply'}"], ["out=", "is a file"]


@case("6 export out= is a file")
def _(p):
    return ["export", f"result={p.out}", f"out={p.out / 'mesh.ply'}"], ["out=", "is a file"]


@case("6 export up= is the zero vector")
def _(p):
    return ["export", f"result={p.out}", f"out={p.tmp / 'export_up'}", "up=[0,0,0]"], ["up=", "non-zero axis"]


@case("6 export up= has two numbers")
def _(p):
    return ["export", f"result={p.out}", f"out={p.tmp / 'export_up2'}", "up=[0,1]"], ["up"]


@case("6 check json= is a folder")
def _(p):
    return ["check", f"capture={p.clean}", f"json={p.tmp}"], ["json=", "is a folder"]


@case("6 plugins json= is a folder")
def _(p):
    return ["plugins", f"json={p.tmp}"], ["json=", "is a folder"]


@case("6 report out= is a folder")
def _(p):
    return ["report", f"result={p.out}", f"out={p.tmp}"], ["out=", "is a folder"]


@case("6 sweep-report out= is a file")
def _(p):
    return ["sweep-report", str(p.tmp), f"out={p.out / 'mesh.ply'}"], ["out=", "is a file"]


@case("6 calibrate out= is a folder")
def _(p):
    return ["calibrate", f"checkerboard={p.tmp}", f"out={p.tmp}"], ["out=", "is a folder"]


@case("6 render onto a full disk")
def _(p):
    real = os.replace

    def full(source, target, *args, **kwargs):
        if Path(target).parent == p.tmp / "views":
            raise OSError(errno.ENOSPC, "No space left on device", str(target))
        return real(source, target, *args, **kwargs)
    p.monkeypatch.setattr("svflash.io.outputs.os.replace", full)
    return render_args(p), ["view_000.exr", "the disk is full"]


@case("6 check on a read-only capture")
def _(p):
    shutil.copy(p.capture / "ground_truth" / "mesh.ply", p.capture / "mesh.ply")
    real = os.access
    p.monkeypatch.setattr(os, "access", lambda path, mode, **kw: False if Path(path) == p.capture else real(path, mode))
    return ["check", f"capture={p.capture}"], ["check", "pass out=DIR"]


@case("6 corrupt checkpoint")
def _(p):
    (p.out / "metrics.json").unlink()  # not finished: the run resumes from its checkpoint
    arrays = p.out / "checkpoints" / "iteration_1.npz"  # the tensors of checkpoints/latest.json
    arrays.write_bytes(arrays.read_bytes()[:1000])
    return run_args(p.clean, p.out), ["iteration_1.npz", "truncated", "pipeline.resume=false"]


@case("6 render without basis.json")
def _(p):
    (p.out / "basis.json").unlink()
    return render_args(p), ["basis.json is missing"]


@case("6 export without basis.json")
def _(p):
    (p.out / "basis.json").unlink()
    return ["export", f"result={p.out}", f"out={p.tmp / 'export'}"], ["basis.json is missing"]


@case("6 render, basis count differs from the mesh")
def _(p):
    document = json.loads((p.out / "basis.json").read_text())
    weights = document["num_basis"]
    document["basis"], document["num_basis"] = document["basis"][:1], 1
    (p.out / "basis.json").write_text(json.dumps(document))
    return render_args(p), ["basis.json has 1 bases", f"{weights} weights"]


@case("6 string intensity in a lights file")
def _(p):
    lights = lights_file(p.tmp, {"view_005.exr": {"position": [0, 0, 1], "intensity": ["bright", 1, 1]}})
    return render_args(p, f"lights={lights}"), [str(lights), "view_005.exr", "intensity"]


@case("6 synth num_photos=0")
def _(p):
    return ["synth", f"out={p.tmp / 's'}", "num_photos=0"], ["num_photos=0"]


@case("6 synth resolution=0")
def _(p):
    return ["synth", f"out={p.tmp / 's'}", "resolution=0"], ["resolution=0"]


@case("6 synth format=jpg")
def _(p):
    return ["synth", f"out={p.tmp / 's'}", "format=jpg"], ["format='jpg'", "exr, png16, png8"]


@case("6 +brdf.foo=1")
def _(p):
    return run_args(p.clean, p.out, "+brdf.foo=1"), ["brdf.foo", "num_basis"]


@case("6 Ctrl-C in render", code=130)
def _(p):
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt
    p.monkeypatch.setattr("svflash.render.shade.render_view", interrupt)
    return render_args(p), ["interrupted"]


@case("6 output= is the capture folder")
def _(p):
    return run_args(p.capture, p.capture), ["output=", "capture folder"]


# --- 7. misleading messages --------------------------------------------------------------

@case("7 every mask empty")
def _(p):
    for path in (p.capture / "masks").glob("*.png"):
        write_png(path, np.zeros((96, 96)), srgb=False)
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["masks", "every mask is empty"]


@case("7 incomplete sparse/0")
def _(p):
    (p.capture / "sparse" / "0" / "cameras.txt").unlink()
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["sparse/0", "incomplete", "cameras"]


@case("7 paths with a space and non-ASCII letters")
def _(p):
    capture = shutil.copytree(p.clean, p.tmp / "my captures" / "tête")
    out = shutil.copytree(p.out, p.tmp / "résultats 1")
    p.out = out  # the copy must stay unchanged
    return run_args(capture, out, "brdf.num_basis=3"), [str(out), "brdf.num_basis: 2 -> 3"]


@case("2 resume=false, the init stage fails: the finished result comes back", in_job=True)
def _(p):
    from svflash.errors import UserError

    def failing_init(*args, **kwargs):
        raise UserError("masks: the visual hull is empty (a test's init failure)")
    p.monkeypatch.setattr("svflash_plugins.init_visual_hull.VisualHullInit.__call__", failing_init)
    return run_args(p.clean, p.out, "pipeline.resume=false", "init=visual_hull"), ["visual hull is empty"]


@case("2 resume=false, Ctrl-C while the capture is prepared (SfM)", code=130, in_job=True)
def _(p):
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt
    p.monkeypatch.setattr("svflash_plugins.init_auto.AutoInit.prepare", classmethod(interrupt))
    return run_args(p.capture, p.out, "pipeline.resume=false", "brdf.num_basis=3"), ["interrupted"]


# --- 8. check stopped at the first missing file ------------------------------------------

@case("8 check: RAW photos without flash.yaml", code=1)
def _(p):
    raw = p.tmp / "raw"
    (raw / "images").mkdir(parents=True)
    for k in range(2):
        write_dng(raw / "images" / f"IMG_{k}.dng", uniform_mosaic(16, 16, 900, 1200, 800),
                  exposure_time=0.01, iso=100, f_number=4.0)
    return ["check", f"capture={raw}"], ["flash.yaml: missing"]


# --- 9. found by the reliability audit (stop 26): exit 0 with a wrong result, or a traceback ---

def capture_listing(capture: Path) -> dict:
    return {str(path.relative_to(capture)): path.read_bytes() for path in sorted(capture.rglob("*")) if path.is_file()}


@case("9 render into the capture's photo folder")
def _(p):
    return ["render", f"result={p.out}", f"cameras={p.capture / 'sparse' / '0'}", f"out={p.capture / 'images'}",
            "png=false"], ["out=", "images/ folder", "choose a new folder"]


@case("9 export into the run's own folder")
def _(p):   # mesh.ply would be replaced by the y-up export (the table checks that OUT is unchanged)
    return ["export", f"result={p.out}", f"out={p.out}", "format=ply"], ["out=", "the result of a run"]


@case("9 export into a capture")
def _(p):
    return ["export", f"result={p.out}", f"out={p.capture}", "format=ply"], ["out=", "is a capture"]


@case("9 synth into a capture")
def _(p):
    return ["synth", f"out={p.capture}", "num_photos=2", "resolution=16", "subdivisions=1"], \
        ["out=", "is a capture", "overwrite=true"]


@case("9 an empty value in capture.yaml")
def _(p):
    return run_with_capture_yaml(p, "saturation:\n"), ["capture.yaml", "`saturation` has no value"]


@case("9 flash_ev far beyond a camera's range")
def _(p):
    return run_with_capture_yaml(p, "tags: {view_000.exr: {flash_ev: 1000}}\n"), \
        ["view_000.exr", "flash_ev=1000", "out of range"]


def flash_in_millimetres(p) -> Path:
    """The capture's flash.yaml with its position written in millimetres (the poses are in metres)."""
    flash = yaml.safe_load((p.capture / "flash.yaml").read_text())
    (p.capture / "flash.yaml").write_text(yaml.safe_dump({**flash, "position": [1000 * v for v in flash["position"]]}))
    return p.capture


@case("9 flash position in millimetres")
def _(p):
    return run_args(flash_in_millimetres(p), p.out, "pipeline.resume=false"), ["flash.yaml", "from the lens", "units"]


@case("9 flash position in millimetres, check", code=1)
def _(p):
    return ["check", f"capture={flash_in_millimetres(p)}"], ["flash.yaml", "from the lens"]


@case("9 a key written twice in capture.yaml")
def _(p):
    return run_with_capture_yaml(p, "units: mm\n"), ["capture.yaml", "`units` is written twice"]


@case("9 a scene lights file with no lights")
def _(p):
    return render_args(p, f"lights={lights_file(p.tmp, {'lights': []})}"), ["lights=", "list is empty"]


@case("9 per-image lights that name no camera's image")
def _(p):
    lights = lights_file(p.tmp, {"view_00.exr": {"position": [0, 0, 1], "intensity": [1, 1, 1]}})
    return render_args(p, f"lights={lights}"), [str(lights), "view_00.exr", "name the lights after the images"]


@case("9 check with a no_flash folder that is not there")
def _(p):
    return ["check", f"capture={p.capture}", f"no_flash={p.tmp / 'no_flsh'}"], ["no_flash=", "no such folder"]


@case("9 hydra.run.dir instead of output=")
def _(p):   # the result went to hydra.run.dir, while output= was checked (and stayed empty)
    return run_args(p.clean, p.tmp / "A", f"hydra.run.dir={p.tmp / 'B'}"), ["hydra.run.dir", "set output="]


@case("9 a COLMAP model in both text and binary")
def _(p):   # COLMAP reads the .bin: an edited .txt beside it was silently ignored
    import pycolmap

    model = p.capture / "sparse" / "0"
    pycolmap.Reconstruction(str(model)).write_binary(str(model))
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["sparse/0", "both cameras.bin and cameras.txt"]


@case("9 a photo listed twice in images.txt")
def _(p):   # one of the two poses was used, silently
    model = p.capture / "sparse" / "0"
    for name in ("frames.txt", "rigs.txt"):
        (model / name).unlink(missing_ok=True)
    lines = (model / "images.txt").read_text().splitlines()
    second = next(line for line in lines if line.endswith("view_001.exr")).split()
    second[0], second[9] = "99", "view_000.exr"
    (model / "images.txt").write_text("\n".join(lines + [" ".join(second), ""]) + "\n")
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["sparse/0", "view_000.exr twice"]


@case("9 capture= with no value")
def _(p):   # read as the current folder, so the error was about a missing flash.yaml
    return ["run", "capture=", f"output={p.tmp / 'o'}", *RUN], ["capture= has no value"]


@case("9 synth mesh= a misspelt built-in shape")
def _(p):
    return ["synth", f"out={p.tmp / 's'}", "mesh=bumpy-sphere"], ["mesh=bumpy-sphere", "bumpy_sphere", "twisted_box"]


@case("9 inverted masks on a black background")
def _(p):   # was reported as an all-black photo
    from svflash.io.images import read_mask
    for path in sorted((p.capture / "masks").glob("*.png")):
        write_png(path, (~read_mask(path)).astype(np.float64), srgb=False)
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["view_000.exr", "is the mask inverted?"]


@case("9 masks whose background is not 0", in_job=True)
def _(p):   # said "(no masks/ folder?)" although the folder is there
    for path in sorted((p.capture / "masks").glob("*.png")):
        write_png(path, np.ones((96, 96)), srgb=False)
    return run_args(p.capture, p.tmp / "o", "init=visual_hull"), ["masks is all object",
                                                                   "is their background nonzero?"]


def test_refused_writes_leave_the_capture_as_it_was(paths):
    before = capture_listing(paths.capture)
    assert main(["render", f"result={paths.out}", f"cameras={paths.capture / 'sparse' / '0'}",
                 f"out={paths.capture / 'images'}", "png=false"]) == 2
    assert main(["synth", f"out={paths.capture}", "num_photos=2", "resolution=16", "subdivisions=1"]) == 2
    assert main(["export", f"result={paths.out}", f"out={paths.capture}", "format=ply"]) == 2
    assert capture_listing(paths.capture) == before


def test_synth_overwrite_replaces_a_capture_whole(tmp_path):
    """overwrite=true leaves no photo of the old capture beside the new ones."""
    first, second = ["num_photos=3", "resolution=16", "subdivisions=1"], ["num_photos=2", "resolution=24",
                                                                          "subdivisions=1"]
    assert main(["synth", f"out={tmp_path / 's'}", *first, "progress=false"]) == 0
    assert main(["synth", f"out={tmp_path / 's'}", *second, "overwrite=true", "progress=false"]) == 0
    photos = sorted(path.name for path in (tmp_path / "s" / "images").iterdir())
    assert photos == ["view_000.exr", "view_001.exr"]
    assert read_image(tmp_path / "s" / "images" / "view_000.exr").shape[:2] == (24, 24)
    assert len(list((tmp_path / "s" / "masks").iterdir())) == 2


def test_flash_distance_check_against_the_object_distance():
    from svflash.io.capture import flash_distance_problem, object_distance
    from svflash.synth import orbit_cameras

    cameras = orbit_cameras(12, 0.35, 64, 30.0, 0)
    poses = cameras.world_to_camera.numpy()
    assert abs(object_distance(poses) - 0.35) < 0.01            # every axis passes through the object
    assert flash_distance_problem(np.array([0.02, 0.0, 0.0]), poses) is None
    assert flash_distance_problem(np.array([0.15, 0.1, 0.0]), poses) is None   # a flash on a bracket
    assert "57x" in flash_distance_problem(np.array([20.0, 0.0, 0.0]), poses)  # millimetres in metres
    parallel = np.repeat(np.eye(4)[None], 5, axis=0)
    parallel[:, 0, 3] = np.linspace(-0.05, 0.05, 5)             # a flat scan: parallel axes, no convergence
    assert object_distance(parallel) > 0 and flash_distance_problem(np.array([0.0, 0.001, 0.0]), parallel) is None
    assert object_distance(poses[:2]) == 0.0 and flash_distance_problem(np.array([99.0, 0, 0]), poses[:2]) is None


# --- cases that already worked -----------------------------------------------------------

@case("works: missing images/")
def _(p):
    shutil.rmtree(p.capture / "images")
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["images", "missing"]


@case("works: unreadable photo")
def _(p):
    (p.capture / "images" / "view_002.exr").write_bytes(b"not an exr at all")
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["view_002.exr", "cannot be read"]


@case("works: truncated photo")
def _(p):
    path = p.capture / "images" / "view_002.exr"
    path.write_bytes(path.read_bytes()[:2000])
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["view_002.exr", "cannot be read"]


@case("works: mask of another size")
def _(p):
    write_png(p.capture / "masks" / "view_001.png", np.ones((10, 12)), srgb=False)
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["view_001.png", "mask is 12x10"]


@case("works: missing mask")
def _(p):
    (p.capture / "masks" / "view_001.png").unlink()
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["masks", "view_001.exr"]


@case("works: NaN pixels")
def _(p):
    def poke(image):
        image[3, 4, 1] = np.nan
        return image
    rewrite_photo(p.capture, "view_004.exr", poke)
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["view_004.exr", "NaN"]


@case("works: missing flash.yaml")
def _(p):
    (p.capture / "flash.yaml").unlink()
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["flash.yaml: missing"]


@case("works: flash.yaml position of 2 numbers")
def _(p):
    (p.capture / "flash.yaml").write_text("position: [0, 0]\nintensity: [1, 1, 1]\n")
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["flash.yaml", "`position`"]


@case("works: unknown units")
def _(p):
    (p.capture / "capture.yaml").write_text("units: furlong\n")
    return run_args(p.capture, p.out, "pipeline.resume=false"), ["capture.yaml", "units='furlong'"]


@case("works: unknown config key")
def _(p):
    return run_args(p.clean, p.out, "observe.foo=1"), ["observe.foo"]


@case("works: value out of range")
def _(p):
    return run_args(p.clean, p.out, "brdf.num_basis=0"), ["brdf.num_basis=0"]


@case("new keys: geometry.photometric_compare not a choice")
def _(p):
    return run_args(p.clean, p.out, "geometry=nehab", "geometry.photometric_compare=ncc"), \
        ["photometric_compare", "model", "patch"]


@case("new keys: init=mvs window out of range")
def _(p):
    return run_args(p.clean, p.out, "init=mvs", "init.window=99"), ["init.window=99"]


@case("new keys: init.max_rejections negative")
def _(p):
    return run_args(p.clean, p.out, "init=visual_hull", "init.max_rejections=-0.1"), \
        ["init.max_rejections=-0.1", ">= 0.0 and < 0.5"]


@case("new keys: init.max_rejections of half the photos")
def _(p):
    return run_args(p.clean, p.out, "init=visual_hull", "init.max_rejections=0.5"), \
        ["init.max_rejections=0.5", ">= 0.0 and < 0.5"]


@case("new keys: init=auto max_rejections above a half")
def _(p):
    return run_args(p.clean, p.out, "init.max_rejections=0.8"), ["init.max_rejections=0.8", "< 0.5"]


@case("new keys: init.max_rejections not a number")
def _(p):
    return run_args(p.clean, p.out, "init=visual_hull", "init.max_rejections=some"), \
        ["init.max_rejections", "some"]


@case("new keys: brdf=free_diffuse num_basis out of range")
def _(p):
    return run_args(p.clean, p.out, "brdf=free_diffuse", "brdf.num_basis=0"), ["brdf.num_basis=0"]


@case("new keys: observe.edge_margin negative")
def _(p):
    return run_args(p.clean, p.out, "observe.edge_margin=-1"), ["observe.edge_margin=-1"]


@case("new keys: geometry.photometric_smooth out of range")
def _(p):
    return run_args(p.clean, p.out, "geometry=nehab", "geometry.photometric=true", "geometry.photometric_smooth=100"), \
        ["geometry.photometric_smooth=100"]


@case("new keys: geometry.photometric_aggregate out of range")
def _(p):
    return run_args(p.clean, p.out, "geometry=nehab", "geometry.photometric=true",
                    "geometry.photometric_aggregate=-2"), \
        ["geometry.photometric_aggregate=-2"]


@case("new keys: geometry.photometric_inward_only not a boolean")
def _(p):
    return run_args(p.clean, p.out, "geometry=nehab", "geometry.photometric_inward_only=maybe"), \
        ["photometric_inward_only"]


@case("new keys: geometry.photometric_keep_silhouettes not a boolean")
def _(p):
    return run_args(p.clean, p.out, "geometry=nehab", "geometry.photometric_keep_silhouettes=often"), \
        ["photometric_keep_silhouettes"]


@case("new keys: geometry.cover_rounds negative")
def _(p):
    return run_args(p.clean, p.out, "geometry=nehab", "geometry.cover_rounds=-1"), ["geometry.cover_rounds=-1"]


@case("new keys: geometry.cover_step not a number")
def _(p):
    return run_args(p.clean, p.out, "geometry=poisson", "geometry.cover_step=quarter"), ["cover_step"]


@case("new keys: geometry.photometric_hull_margin negative")
def _(p):
    return run_args(p.clean, p.out, "geometry=nehab", "geometry.photometric_hull_margin=-0.5"), \
        ["geometry.photometric_hull_margin=-0.5"]


@case("new keys: pipeline.check_init_silhouettes not a boolean")
def _(p):
    return run_args(p.clean, p.out, "pipeline.check_init_silhouettes=sometimes"), ["check_init_silhouettes"]


@case("works: no such capture")
def _(p):
    return run_args(p.tmp / "nowhere", p.out), ["capture=", "no such directory"]


@case("works: render of a folder without a result")
def _(p):
    return ["render", f"result={p.tmp}", "turntable=1", f"out={p.tmp / 'views'}"], ["no mesh.ply"]


@case("works: lights file that is not JSON")
def _(p):
    (p.tmp / "lights.json").write_text("{nope")
    return render_args(p, f"lights={p.tmp / 'lights.json'}"), ["lights=", "not valid JSON"]


def error_lines(text: str) -> list:
    """The lines a person reads: progress bars (carriage-return redraws) left out."""
    return [line.split("\r")[-1].strip() for line in text.split("\n") if line.split("\r")[-1].strip()]


def snapshot(folder: Path, skip: tuple = ()) -> dict:
    """``{relative path: bytes}`` of every file, but those whose path starts with one of ``skip``."""
    files = {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*")) if p.is_file()}
    return {name: path.read_bytes() for name, path in files.items() if not name.startswith(skip)}


@pytest.fixture
def paths(tmp_path, synthetic_capture, finished_run, monkeypatch):
    capture = shutil.copytree(synthetic_capture, tmp_path / "capture")
    out = shutil.copytree(finished_run, tmp_path / "out")
    (tmp_path / "tmp").mkdir()
    return Paths(capture, synthetic_capture, out, tmp_path / "tmp", monkeypatch)


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_stops_in_one_line_and_leaves_the_output(name, paths, capsys):
    build, code = CASES[name]
    argv, named = build(paths)
    skip = HYDRA_RECORDS if name in IN_JOB else ()
    before = snapshot(paths.out, skip)
    try:
        status = main(argv)
    except BaseException as error:  # noqa: BLE001 - a Ctrl-C or exit escaping main() is the failure here
        pytest.fail(f"main() raised {error!r} instead of returning an exit status")
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err + captured.out
    assert status == code, captured.err[-2000:]
    if code == 1:  # `svflash check`: the report (stdout) lists the errors; nothing on stderr but progress
        assert not error_lines(captured.err), captured.err
        reported = [line for line in error_lines(captured.out) if line.startswith("error:")]
        assert any(all(text in line for text in named) for line in reported), captured.out
    else:
        lines = error_lines(captured.err)
        assert len(lines) == 1, lines
        assert all(text in lines[0] for text in named), lines[0]
        assert lines[0].startswith("svflash: interrupted" if code == 130 else "svflash: error: ")
    assert snapshot(paths.out, skip) == before
    assert not (paths.out / ".previous_run").exists()
    assert not list(paths.tmp.rglob(".*partial*"))  # no half-written file left behind


def test_every_issue_item_has_a_case():
    items = {name.split()[0] for name in CASES}
    assert {"1", "2", "3", "5", "6", "7", "8", "9", "works:", "new"} <= items


# --- what is not a refusal -----------------------------------------------------------------

def run_cli(*arguments, **kwargs):
    return subprocess.run([sys.executable, "-m", "svflash.cli", *arguments], capture_output=True, text=True,
                          timeout=600, **kwargs)


def test_the_same_command_on_a_finished_run_changes_nothing(tmp_path, synthetic_capture, finished_run):
    out = shutil.copytree(finished_run, tmp_path / "out")
    before = snapshot(out)
    result = run_cli(*run_args(synthetic_capture, out))
    assert result.returncode == 0, result.stderr[-2000:]
    assert "already holds the finished result" in result.stderr + result.stdout
    assert snapshot(out) == before


def test_resume_false_starts_afresh_without_stale_files(tmp_path, synthetic_capture, finished_run):
    from svflash.api import run

    out = shutil.copytree(finished_run, tmp_path / "out")
    (out / "report.html").write_text("<html>a report of the old result</html>")
    metrics = run(synthetic_capture, out, [*RUN, "pipeline.resume=false", "brdf.num_basis=3", "geometry=none"])
    assert not (out / "report.html").exists()
    basis = json.loads((out / "basis.json").read_text())
    assert basis["num_basis"] == 3 + basis.get("diffuse_bases", 0)
    assert yaml.safe_load((out / "config.yaml").read_text())["brdf"]["num_basis"] == 3
    assert json.loads((out / "fingerprint.json").read_text())["config"]["geometry"]["name"] == "none"
    assert json.loads((out / "metrics.json").read_text())["iterations"] == json.loads(json.dumps(metrics["iterations"]))
    assert "geometry" not in metrics["iterations"][0]["seconds"]  # the old run's records are gone


def test_ctrl_c_is_one_line_and_the_rerun_resumes_counting_every_second(tmp_path, synthetic_capture):
    from svflash.io.checkpoint import read_checkpoint

    out = tmp_path / "out"
    command = [sys.executable, "-m", "svflash.cli", *run_args(synthetic_capture, out),
               "pipeline.max_iterations=4", "pipeline.stop_when_test_rises=false", "geometry=none"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    checkpoint = out / "checkpoints" / "latest.json"
    deadline = time.monotonic() + 300
    while not checkpoint.is_file() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    # three iterations are left after the first checkpoint, so the signal lands inside the run
    assert process.poll() is None, f"the run ended (exit {process.returncode}) before its first checkpoint was seen"
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=300)
    assert process.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr
    assert [line for line in error_lines(stderr) if line.startswith("svflash:")] == \
        ["svflash: interrupted; rerun the same command to resume"]
    before = read_checkpoint(checkpoint.parent)[1]
    assert before["stopped"] is None and len(before["iterations"]) >= 1
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["iterations"]) == 4
    later = sum(sum(record["seconds"].values()) for record in metrics["iterations"][len(before["iterations"]):])
    assert metrics["seconds_total"] > before["seconds_total"] + later  # both invocations counted


def test_a_sweep_runs_every_job_and_reports_the_failed_ones(tmp_path, synthetic_capture):
    out = tmp_path / "sweep"
    shutil.copy(synthetic_capture / "mesh.ply", tmp_path / "start.ply")
    result = run_cli("run", "-m", f"capture={synthetic_capture}", "output=sweep", *RUN, "geometry=none",
                     "init.path=nope.ply,start.ply", cwd=tmp_path)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = [line for line in error_lines(result.stderr) if line.startswith("svflash: error:")]
    assert len(lines) == 2 and "job 0" in lines[0] and "nope.ply" in lines[0], lines
    assert lines[1].startswith("svflash: error: 1 sweep jobs failed (the others ran): job 0"), lines
    finished = [job for job in out.iterdir() if (job / "metrics.json").is_file()]
    assert len(finished) == 1 and finished[0].name.startswith("1_"), list(out.iterdir())


def test_report_shows_the_runs_own_split_for_another_capture():
    from svflash.report.run_report import run_split

    metrics = {"photos": {"train": ["view_000.exr", "view_001.exr", "view_002.exr"], "test": ["view_003.exr"]}}
    other = ["view_003.exr", "view_001.exr", "view_009.exr", "view_000.exr"]
    # training photos by name; view_003 was held out and view_009 never fitted: both are held out
    assert run_split(other, metrics, {}).tolist() == [False, True, False, True]


def test_fingerprint_difference_says_what_changed():
    from svflash.pipeline import fingerprint_difference

    stored = {"config": {"brdf": {"num_basis": 9}, "seed": 0},
              "capture": {"images/a.exr": [10, 1], "flash.yaml": [5, 1]}}
    assert fingerprint_difference(stored, stored) is None
    other = {"config": {"brdf": {"num_basis": 3}, "seed": 0}, "capture": stored["capture"]}
    assert fingerprint_difference(stored, other) == "config brdf.num_basis: 9 -> 3"
    moved = {"config": stored["config"], "capture": {"images/a.exr": [10, 2], "images/b.exr": [10, 1]}}
    assert fingerprint_difference(stored, moved) == \
        "capture files 1 changed (images/a.exr), 1 added (images/b.exr), 1 removed (flash.yaml)"


def test_warnings_for_an_empty_mask_a_grey_photo_and_a_folder_named_like_a_photo(tmp_path, synthetic_capture,
                                                                                  caplog):
    from svflash.io.capture import list_images, load_capture

    capture = shutil.copytree(synthetic_capture, tmp_path / "capture")
    write_png(capture / "masks" / "view_002.png", np.zeros((96, 96)), srgb=False)
    grey = read_image(capture / "images" / "view_005.exr").mean(-1)
    write_exr(capture / "images" / "view_005.exr", grey)  # a single-channel (Y) EXR among RGB ones
    (capture / "images" / "view_010.exr").mkdir()
    (capture / "images" / ".view_000.partial1.exr").write_bytes(b"half a file")
    assert [p.name for p in list_images(capture / "images")] == [f"view_{k:03d}.exr" for k in range(10)]
    with caplog.at_level("WARNING", logger="svflash"):
        loaded = load_capture(capture)
    assert len(loaded) == 10
    assert "view_002.exr: the mask is empty" in caplog.text
    assert "view_005.exr: grey" in caplog.text and "among 9 colour photos" in caplog.text


def test_render_warns_about_lights_for_no_camera(tmp_path, synthetic_capture, finished_run, caplog):
    lights = lights_file(tmp_path, {"view_000.exr": {"position": [0, 0, 1], "intensity": [1, 1, 1]},
                                    "veiw_001.exr": {"position": [0, 0, 1], "intensity": [1, 1, 1]}})
    with caplog.at_level("WARNING", logger="svflash"):
        assert main(["render", f"result={finished_run}", f"cameras={synthetic_capture / 'sparse' / '0'}",
                     f"lights={lights}", f"out={tmp_path / 'views'}", "png=false"]) == 0
    assert "veiw_001.exr match no camera's image name" in caplog.text
    assert len(list((tmp_path / "views").glob("*.exr"))) == 10


def test_render_cameras_may_name_the_capture_folder(tmp_path, synthetic_capture, finished_run):
    # cameras=CAPTURE was a pycolmap error about missing rigs; it now means the capture's sparse/0
    for name, cameras in (("model", synthetic_capture / "sparse" / "0"), ("capture", synthetic_capture)):
        assert main(["render", f"result={finished_run}", f"cameras={cameras}", f"out={tmp_path / name}",
                     "png=false", "progress=false", "supersample=1"]) == 0
    frames = sorted(path.name for path in (tmp_path / "model").glob("*.exr"))
    assert frames and frames == sorted(path.name for path in (tmp_path / "capture").glob("*.exr"))
    assert all(np.array_equal(read_image(tmp_path / "model" / name), read_image(tmp_path / "capture" / name))
               for name in frames)


def test_a_resume_may_raise_max_iterations_but_not_cut_a_run_back(tmp_path):
    from svflash.errors import UserError
    from svflash.pipeline import _finished_metrics

    records = [{"iteration": 1}, {"iteration": 2}]
    (tmp_path / "metrics.json").write_text(json.dumps({"iterations": records, "stopped": {"reason": "max_iterations"}}))
    assert _finished_metrics(tmp_path, 2) is None                    # its mesh.ply is missing: run again
    (tmp_path / "mesh.ply").write_text("ply")
    assert _finished_metrics(tmp_path, 2)["iterations"] == records  # finished: nothing to do
    assert _finished_metrics(tmp_path, 3) is None                    # goes on from its checkpoint
    with pytest.raises(UserError, match="holds a run of 2 iterations, more than pipeline.max_iterations=1"):
        _finished_metrics(tmp_path, 1)
    (tmp_path / "metrics.json").write_text(json.dumps({"iterations": records, "stopped": {"reason": "test RMSE rose"}}))
    assert _finished_metrics(tmp_path, 5)["iterations"] == records  # stopped by the rule: more would not run
    fitted = [{"iteration": 1, "seconds": {"brdf": 1.0}}]
    (tmp_path / "metrics.json").write_text(json.dumps({"iterations": fitted, "stopped": {"reason": "test RMSE rose"}}))
    assert _finished_metrics(tmp_path, 5) is None                    # a brdf stage ran, and basis.json is missing
    (tmp_path / "basis.json").write_text("{}")
    assert _finished_metrics(tmp_path, 5)["iterations"] == fitted


def test_a_checkpoint_on_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, small_scene, monkeypatch):
    from svflash.io.outputs import describe_os_error
    from svflash.pipeline import CHECKPOINT_DIR, _checkpoint

    _, state = small_scene

    def full(descriptor):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr("svflash.io.outputs.os.fsync", full)
    with pytest.raises(OSError) as raised:
        _checkpoint(tmp_path, state, {"iterations": []}, None)
    assert raised.value.errno == errno.ENOSPC
    assert list((tmp_path / CHECKPOINT_DIR).iterdir()) == []  # no NPZ, no latest.json, no temporary file
    assert "the disk is full" in describe_os_error(OSError(errno.ENOSPC, "No space left on device", "latest.json"))
