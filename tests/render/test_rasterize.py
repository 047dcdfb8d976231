"""Face ids and depth from pyrender on both headless platforms, against embree ray casting."""
import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import json, numpy as np, trimesh
    from svflash.render.rasterize import Rasterizer
    from trimesh.ray.ray_pyembree import RayMeshIntersector
    mesh = trimesh.creation.icosphere(4)
    K = np.array([[300.0, 0, 128], [0, 300.0, 96], [0, 0, 1]])
    pose = np.eye(4); pose[:3, :3] = trimesh.transformations.rotation_matrix(0.4, [1, 1, 0])[:3, :3]
    pose[2, 3] = 3.0
    with Rasterizer(mesh.vertices, mesh.faces, 256, 192) as raster:
        ids, depth = raster.face_ids(K, pose)
        platform = raster.platform
    ys, xs = np.mgrid[0:192, 0:256] + 0.5
    rays = np.stack([(xs - 128) / 300, (ys - 96) / 300, np.ones_like(xs)], -1).reshape(-1, 3)
    rotation, translation = pose[:3, :3], pose[:3, 3]
    origin = -rotation.T @ translation
    directions = rays @ rotation
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    hits, index, triangles = RayMeshIntersector(mesh).intersects_location(
        np.repeat(origin[None], len(rays), 0), directions, multiple_hits=False)
    reference = -np.ones(len(rays), int); reference[index] = triangles
    z = ((hits - origin) @ rotation.T)[:, 2]
    depth_error = np.abs(depth.reshape(-1)[index] - z).max()
    print(json.dumps({"platform": platform, "agreement": float((reference == ids.reshape(-1)).mean()),
                      "depth_error": float(depth_error)}))
""")


@pytest.mark.parametrize("platform", ["osmesa", "egl"])
def test_face_ids_and_depth_match_ray_casting(platform):
    env = dict(os.environ, SVFLASH_GL=platform)
    env.pop("PYOPENGL_PLATFORM", None)
    result = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["platform"] == platform
    assert report["agreement"] >= 0.999  # multisampling off: ids are never blended
    assert report["depth_error"] < 1e-3  # 24-bit depth over a tight near/far range


def test_back_faces_are_rendered_for_open_meshes():
    """An open sphere seen through its hole: the inside (back faces) covers the same pixels
    as the closed side, for depth and for face ids (masks of open scans have no holes)."""
    import numpy as np
    import trimesh

    from svflash.render.rasterize import Rasterizer

    sphere = trimesh.creation.icosphere(3)
    keep = sphere.vertices[sphere.faces].mean(1)[:, 2] < 0.5
    vertices, faces = sphere.vertices, sphere.faces[keep]
    intrinsics = np.array([[300.0, 0, 128], [0, 300.0, 128], [0, 0, 1]])
    from_below = np.eye(4)
    from_below[2, 3] = 3.0
    from_above = np.diag([1.0, -1.0, -1.0, 1.0])
    from_above[2, 3] = 3.0
    with Rasterizer(vertices, faces, 256, 256) as raster:
        below = raster.face_ids(intrinsics, from_below)[0] >= 0
        above = raster.face_ids(intrinsics, from_above)[0] >= 0
        depth_above = raster.depth(intrinsics, from_above) > 0
    assert below.mean() > 0.5 and above.sum() == below.sum()
    assert (depth_above == above).all()
