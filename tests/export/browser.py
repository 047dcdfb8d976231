"""Test helpers for the JavaScript side: the Khronos glTF-Validator (node) and a three.js
render of a .glb in headless Chromium, both from the npm packages in ``.ci/node``."""
from __future__ import annotations

import functools
import http.server
import json
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
NODE_DIR = REPO / ".ci" / "node"
CHROMIUM = "/usr/bin/chromium"
PAGE = Path(__file__).with_name("render_page.html")
INSTALL_HINT = "run `bash .ci/install.sh` (it installs node's packages with `npm ci --prefix .ci/node`)"


def require_node_package(name: str) -> Path:
    """The package's folder under .ci/node/node_modules; AssertionError (a failure) if missing."""
    assert shutil.which("node"), f"node is not installed; {INSTALL_HINT}"
    folder = NODE_DIR / "node_modules" / name
    assert folder.is_dir(), f"{folder} is missing; {INSTALL_HINT}"
    return folder


def validate_gltf(paths) -> list:
    """glTF-Validator reports (one dict per file: numErrors, numWarnings, messages)."""
    require_node_package("gltf-validator")
    completed = subprocess.run(["node", str(NODE_DIR / "validate.mjs"), *map(str, paths)], capture_output=True,
                               text=True, timeout=60)
    assert completed.stdout.strip(), f"the validator printed nothing: {completed.stderr}"
    return json.loads(completed.stdout)


def opengl_projection(intrinsics: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """``(4, 4)`` OpenGL projection of an OpenCV pinhole ``intrinsics (3, 3)`` (pixel (0, 0)
    the top-left corner) for a camera looking down -z with y up."""
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    return np.array([[2 * fx / width, 0, 1 - 2 * cx / width, 0],
                     [0, 2 * fy / height, 2 * cy / height - 1, 0],
                     [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
                     [0, 0, -1, 0]])


class _Handler(http.server.SimpleHTTPRequestHandler):
    results: dict

    def do_POST(self):  # noqa: N802 (http.server's name)
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        self.results[self.path] = body
        self.send_response(204)
        self.end_headers()
        self.results["done"].set()

    def log_message(self, *args):
        pass


def render_glb_threejs(glb: Path, intrinsics: np.ndarray, world_to_camera: np.ndarray, width: int, height: int,
                       light_position: np.ndarray, light_intensity: np.ndarray, near: float, far: float,
                       timeout: float = 60.0) -> np.ndarray:
    """Linear RGBA ``(H, W, 4)`` float32 (row 0 at the top) of ``glb`` rendered by three.js.

    The camera is the OpenCV camera ``intrinsics``/``world_to_camera``; the light is a
    three.js PointLight (decay 2, physically based units) with radiant ``light_intensity (3,)``.
    """
    from svflash.render.rasterize import opencv_to_opengl_pose

    three = require_node_package("three")
    assert Path(CHROMIUM).exists(), f"{CHROMIUM} is missing; {INSTALL_HINT} (apt package chromium)"
    with tempfile.TemporaryDirectory(prefix="svflash_threejs_") as root:
        root = Path(root)
        shutil.copy(PAGE, root / "index.html")
        shutil.copy(glb, root / "model.glb")
        os.symlink(three, root / "three")
        peak = float(np.max(light_intensity))
        params = {"width": width, "height": height,
                  "projection": opengl_projection(intrinsics, width, height, near, far).T.reshape(-1).tolist(),
                  "camera_to_world": opencv_to_opengl_pose(world_to_camera).T.reshape(-1).tolist(),
                  "light_position": np.asarray(light_position, float).tolist(), "light_intensity": peak,
                  "light_colour": (np.asarray(light_intensity, float) / peak).tolist()}
        (root / "params.json").write_text(json.dumps(params))
        results = {"done": threading.Event()}
        handler = type("Handler", (_Handler,), {"results": results})
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=str(root)))
        threading.Thread(target=server.serve_forever, daemon=True).start()
        profile = root / "profile"
        command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                   "--disable-background-networking", "--disable-component-update", "--disable-sync",
                   "--use-angle=swiftshader", "--enable-unsafe-swiftshader", f"--user-data-dir={profile}",
                   f"--window-size={width},{height}", f"http://127.0.0.1:{server.server_address[1]}/index.html"]
        browser = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            finished = results["done"].wait(timeout)
        finally:
            browser.terminate()
            try:
                _, stderr = browser.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                browser.kill()
                _, stderr = browser.communicate()
            server.shutdown()
            server.server_close()
        assert finished, f"three.js did not report within {timeout} s; chromium said: {stderr.decode()[-2000:]}"
        assert "/error" not in results, f"three.js page failed: {results['/error'].decode()}"
        pixels = np.frombuffer(results["/result"], np.float32).reshape(height, width, 4)
        return pixels[::-1].copy()
