"""Corrupted input files, byte by byte (issue 14; slow: ``python -m pytest -m slow tests/test_fuzz.py``).

Every reader's input is damaged over a few hundred seeds: an EXR photo, a 16-bit PNG photo,
a PNG mask, a DNG (RAW) photo, the capture's PLY mesh and a result's PLY mesh, a COLMAP
model as text and as binary, flash.yaml and capture.yaml, a lights file and a basis.json.
A damage is a truncation, a few random bytes overwritten, or bits flipped. Each case runs
`svflash check` on the capture (or `svflash render` on the result) in a worker process with
a time limit per case, and must:

- never print a traceback or raise out of ``main()``, never hang, and exit with a documented
  status (check: 0, 1 = the report lists errors, 2 = refused; render: 0 or 2);
- never exit 0 with a truncated binary file (EXR, PNG, DNG, PLY, COLMAP .bin);
- when it exits 0, report what the clean input gives, unless the damaged file is still a
  valid file of other values (a digit changed in a text file, a pixel in an uncompressed
  DNG): then its values, read by the format's own library, must be ones svflash accepts
  (finite, a unit quaternion, a positive focal length); a damage that slips a NaN, a zero
  quaternion or a negative focal length past svflash fails the test.

A handful of full `svflash run`s on damaged captures must fail, or give the clean run's result.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import select
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import as_png16, uniform_mosaic, write_dng

HERE = Path(__file__).resolve().parent
SEEDS = int(os.environ.get("SVFLASH_FUZZ_SEEDS", 22))  # per target: 13 targets, 286 cases
CASE_SECONDS = 90     # a case that takes longer is a hang
BINARY = {".exr", ".png", ".dng", ".ply", ".bin"}


# ----------------------------------------------------------------------------- the worker

def worker() -> None:
    """Read one JSON case per line on stdin, run ``svflash.cli.main`` on it, answer one JSON line."""
    import logging

    logging.basicConfig(level=logging.WARNING, stream=sys.__stderr__)
    os.environ.setdefault("SVFLASH_GL", "osmesa")
    from svflash.cli import main

    for line in sys.stdin:
        argv = json.loads(line)
        out, err = io.StringIO(), io.StringIO()
        status, raised = None, None
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                status = main(argv)
            except BaseException as error:  # noqa: BLE001 - reported to the parent as a failure
                import traceback
                raised = "".join(traceback.format_exception(error))[-3000:]
        print(json.dumps({"status": status, "raised": raised, "out": out.getvalue()[-4000:],
                          "err": err.getvalue()[-4000:]}), flush=True)


class Worker:
    """A ``worker()`` process; a case past ``CASE_SECONDS`` kills it (reported as a hang)."""

    def __init__(self, log: Path):
        self.log = log
        self.process = None

    def start(self):
        self.process = subprocess.Popen([sys.executable, __file__, "--worker"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=open(self.log, "a"), text=True,
                                        cwd=HERE.parent, env=dict(os.environ, PYTHONPATH=str(HERE)))

    def run(self, argv: list) -> dict:
        if self.process is None or self.process.poll() is not None:
            self.start()
        self.process.stdin.write(json.dumps([str(a) for a in argv]) + "\n")
        self.process.stdin.flush()
        ready, _, _ = select.select([self.process.stdout], [], [], CASE_SECONDS)
        if not ready:
            self.process.kill()
            self.process.wait()
            self.process = None
            return {"hang": True}
        line = self.process.stdout.readline()
        if not line:
            self.process = None
            return {"died": True}
        return json.loads(line)

    def close(self):
        if self.process is not None and self.process.poll() is None:
            self.process.stdin.close()
            self.process.wait(timeout=60)


# ----------------------------------------------------------------------------- damage

def damage(data: bytes, seed: int) -> tuple[bytes, str]:
    """``data`` truncated, partly overwritten or bit-flipped (chosen by ``seed``); never unchanged."""
    generator = np.random.default_rng(seed)
    kind = ("truncate", "overwrite", "flip")[seed % 3]
    for _ in range(100):
        if kind == "truncate":
            damaged = data[:int(generator.integers(0, len(data)))]
        elif kind == "overwrite":
            start = int(generator.integers(0, len(data)))
            span = generator.integers(0, 256, size=int(generator.integers(1, 17)), dtype=np.uint8).tobytes()
            damaged = data[:start] + span + data[start + len(span):]
        else:
            array = np.frombuffer(data, np.uint8).copy()
            where = generator.integers(0, len(array), size=int(generator.integers(1, 9)))
            array[where] ^= (1 << generator.integers(0, 8, size=len(where))).astype(np.uint8)
            damaged = array.tobytes()
        if damaged != data:
            return damaged, kind
    raise AssertionError("could not damage the data")


# ----------------------------------------------------------------------------- validity by the formats' own readers

def values_svflash_accepts(path: Path) -> bool:
    """Whether ``path`` (damaged) still holds a valid file of values svflash would accept, read by
    the format's own library; False when it is invalid, or holds NaN, a zero quaternion, ..."""
    suffix = path.suffix.lower()
    try:
        if suffix in (".exr", ".png"):
            import cv2
            if suffix == ".exr":
                import OpenEXR
                with OpenEXR.File(str(path)) as exr:
                    values = np.concatenate([np.asarray(c.pixels, np.float64).ravel() for c in exr.channels().values()])
            else:
                image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                values = None if image is None else image.astype(np.float64).ravel()
            return values is not None and bool(np.isfinite(values).all())
        if suffix == ".dng":
            import rawpy
            with rawpy.imread(str(path)) as raw:
                return bool(np.isfinite(raw.raw_image_visible.astype(np.float64)).all())
        if suffix == ".ply":
            import trimesh
            mesh = trimesh.load(str(path), process=False, force="mesh")
            return bool(len(mesh.faces)) and bool(np.isfinite(mesh.vertices).all()) and \
                int(mesh.faces.max()) < len(mesh.vertices)
        if suffix in (".txt", ".bin"):
            import pycolmap
            model = pycolmap.Reconstruction(str(path.parent))
            for image in model.images.values():
                pose = image.cam_from_world()
                if abs(float(np.linalg.norm(pose.rotation.quat)) - 1) > 1e-3 or \
                        not np.isfinite(np.asarray(pose.translation)).all():
                    return False
            return all(np.isfinite(np.asarray(c.params)).all() and c.calibration_matrix()[0, 0] > 0
                       for c in model.cameras.values())
        if suffix == ".yaml":
            import yaml
            return isinstance(yaml.safe_load(path.read_text()), dict)
        if suffix == ".json":
            json.loads(path.read_text())
            return True
    except Exception:  # noqa: BLE001 - unreadable by its own library: not a valid file
        return False
    raise AssertionError(f"no reference reader for {path}")


# ----------------------------------------------------------------------------- captures

def posed_raw_capture(root: Path, synthetic: Path) -> Path:
    """Three uniform DNGs with the synthetic capture's first three poses and masks."""
    from svflash.io.colmap import read_model, write_model

    poses = read_model(synthetic / "sparse" / "0")
    names = sorted(poses)[:3]
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    for k, name in enumerate(names):
        stem = Path(name).stem
        write_dng(root / "images" / f"{stem}.dng", uniform_mosaic(96, 96, 900 + 100 * k, 1200, 800),
                  exposure_time=0.01, iso=100, f_number=4.0)
        shutil.copy(synthetic / "masks" / f"{stem}.png", root / "masks" / f"{stem}.png")
    write_model(root / "sparse" / "0", [f"{Path(n).stem}.dng" for n in names],
                np.stack([poses[n].intrinsics for n in names]), np.stack([poses[n].world_to_camera for n in names]),
                96, 96)
    shutil.copy(synthetic / "flash.yaml", root / "flash.yaml")
    (root / "capture.yaml").write_text("units: m\nraw_white_balance: [1, 1, 1]\n")
    return root


def binary_model_capture(root: Path, synthetic: Path) -> Path:
    import pycolmap

    shutil.copytree(synthetic, root, ignore=shutil.ignore_patterns("mesh.ply", "ground_truth"))
    model = root / "sparse" / "0"
    reconstruction = pycolmap.Reconstruction(str(model))
    for path in model.iterdir():
        path.unlink()
    reconstruction.write_binary(str(model))
    return root


@pytest.fixture(scope="module")
def bases(tmp_path_factory, synthetic_capture, finished_run):
    """The clean inputs each target damages a copy of."""
    root = tmp_path_factory.mktemp("fuzz_bases")
    plain = shutil.copytree(synthetic_capture, root / "plain",
                            ignore=shutil.ignore_patterns("mesh.ply", "ground_truth"))
    meshed = shutil.copytree(synthetic_capture, root / "meshed", ignore=shutil.ignore_patterns("ground_truth"))
    lights = root / "lights"
    lights.mkdir()
    (lights / "lights.json").write_text(json.dumps({"lights": [
        {"type": "point", "position": [0.0, 0.0, 0.4], "intensity": [0.05, 0.05, 0.05]},
        {"type": "directional", "direction": [0.0, 0.0, -1.0], "irradiance": [0.5, 0.5, 0.5]}]}))
    return {"plain": plain, "meshed": meshed, "raw": posed_raw_capture(root / "raw", synthetic_capture),
            "binary": binary_model_capture(root / "binary", synthetic_capture),
            "png": as_png16(shutil.copytree(synthetic_capture, root / "png", ignore=shutil.ignore_patterns(
                "mesh.ply", "ground_truth"))), "result": finished_run, "lights": lights,
            "cameras": synthetic_capture / "sparse" / "0"}


# (target, base, the file damaged inside it, the command)
TARGETS = [
    ("EXR photo", "plain", "images/view_002.exr", "check"),
    ("PNG photo", "png", "images/view_002.png", "check"),
    ("PNG mask", "plain", "masks/view_003.png", "check"),
    ("DNG photo", "raw", "images/view_001.dng", "check"),
    ("capture PLY mesh", "meshed", "mesh.ply", "check"),
    ("COLMAP images.txt", "plain", "sparse/0/images.txt", "check"),
    ("COLMAP cameras.txt", "plain", "sparse/0/cameras.txt", "check"),
    ("COLMAP images.bin", "binary", "sparse/0/images.bin", "check"),
    ("flash.yaml", "plain", "flash.yaml", "check"),
    ("capture.yaml", "plain", "capture.yaml", "check"),
    ("result PLY mesh", "result", "mesh.ply", "render"),
    ("basis.json", "result", "basis.json", "render"),
    ("lights file", "lights", "lights.json", "render"),
]


def command(kind: str, base: str, folder: Path, bases: dict, out: Path) -> list:
    if kind == "check":
        return ["check", f"capture={folder}", f"json={out / 'report.json'}", f"out={out / 'coverage'}"]
    result, lights = (folder, "") if base != "lights" else (bases["result"], folder / "lights.json")
    return ["render", f"result={result}", f"cameras={bases['cameras']}", f"out={out / 'views'}", "png=false",
            f"json={out / 'summary.json'}", *([f"lights={lights}"] if lights else [])]


def outcome(kind: str, out: Path, folder: Path):
    """What a successful command produced, comparable between a clean and a damaged copy."""
    if kind == "check":
        text = (out / "report.json").read_text().replace(str(folder), "CAPTURE")
        return json.loads(text)
    return {path.name: path.read_bytes() for path in sorted((out / "views").glob("*.exr"))}


@pytest.mark.slow
def test_damaged_files_never_crash_hang_or_pass_as_clean(tmp_path, bases):
    worker_ = Worker(tmp_path / "worker.log")
    failures, tally = [], {}
    try:
        clean = {}
        for target, base, relative, kind in TARGETS:
            folder, out = shutil.copytree(bases[base], tmp_path / "clean" / target.replace(" ", "_")), \
                tmp_path / "clean_out" / target.replace(" ", "_")
            answer = worker_.run(command(kind, base, folder, bases, out))
            assert answer.get("status") == 0, (target, answer)
            clean[target] = outcome(kind, out, folder)
        for index, (target, base, relative, kind) in enumerate(TARGETS):
            original = (bases[base] / relative).read_bytes()
            for seed in range(SEEDS):
                case = tmp_path / "cases" / f"{index}_{seed}"
                folder, out = shutil.copytree(bases[base], case / "input"), case / "out"
                damaged, how = damage(original, 1000 * index + seed)
                (folder / relative).write_bytes(damaged)
                answer = worker_.run(command(kind, base, folder, bases, out))
                label = f"{target} seed {seed} ({how})"
                status = answer.get("status")
                tally[(target, status)] = tally.get((target, status), 0) + 1
                text = answer.get("out", "") + answer.get("err", "")
                if answer.get("hang") or answer.get("died"):
                    failures.append(f"{label}: {'hang' if answer.get('hang') else 'the worker died'}")
                elif answer.get("raised") or "Traceback" in text:
                    failures.append(f"{label}: {answer.get('raised') or text[-1500:]}")
                elif status not in ((0, 1, 2) if kind == "check" else (0, 2)):
                    failures.append(f"{label}: exit status {status}")
                elif status == 0 and how == "truncate" and Path(relative).suffix in BINARY:
                    failures.append(f"{label}: a truncated file passed (exit 0)")
                elif status == 0 and outcome(kind, out, folder) != clean[target] and \
                        not values_svflash_accepts(folder / relative):
                    failures.append(f"{label}: exit 0 with another result from a file whose values are invalid")
                shutil.rmtree(case)
    finally:
        worker_.close()
    print("\n".join(f"{target}: exit {status}: {count}" for (target, status), count in sorted(tally.items(),
                                                                                            key=str)))
    assert not failures, "\n".join(failures[:20])


RUN = ["progress=false", "brdf.num_basis=2", "pipeline.max_iterations=1"]


@pytest.mark.slow
@pytest.mark.parametrize("relative, how", [("images/view_002.exr", "truncate"), ("masks/view_003.png", "truncate"),
                                           ("sparse/0/images.txt", "head"), ("flash.yaml", "head"),
                                           ("sparse/0/images.txt", "comment")])
def test_a_run_on_a_damaged_capture_fails_or_gives_the_clean_result(tmp_path, synthetic_capture, finished_run,
                                                                    relative, how):
    capture = shutil.copytree(synthetic_capture, tmp_path / "capture")
    path = capture / relative
    data = path.read_bytes()
    if how == "truncate":
        path.write_bytes(data[:len(data) // 2])
    elif how == "head":
        path.write_bytes(bytes(np.random.default_rng(7).integers(0, 256, 48, dtype=np.uint8)) + data[48:])
    else:  # a changed comment: a valid model, the same poses
        path.write_bytes(data.replace(b"# Image list", b"# image list", 1))
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "svflash.cli", "run", f"capture={capture}", f"output={out}", *RUN],
                            capture_output=True, text=True, timeout=900)
    assert "Traceback" not in result.stderr + result.stdout
    assert result.returncode in (0, 2), result.stderr[-2000:]
    if result.returncode == 2:
        assert not (out / "mesh.ply").exists()  # refused before any work
        assert len([line for line in result.stderr.splitlines() if line.startswith("svflash: error:")]) == 1
    else:
        assert how == "comment", "a damaged capture gave a result"
        for name in ("mesh.ply", "basis.json"):
            assert (out / name).read_bytes() == (finished_run / name).read_bytes(), name


if __name__ == "__main__" and sys.argv[1:] == ["--worker"]:
    worker()
