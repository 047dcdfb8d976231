"""`svflash export` end to end on a small synthetic result: the files and their relations,
the Khronos glTF-Validator on every glb, and a three.js render of the glb in headless
Chromium against svflash's own render of the same view and light."""
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.ndimage import binary_erosion

from svflash.cli import main
from svflash.io.images import read_image
from svflash.io.result import load_mesh, load_result, save_result

from .browser import render_glb_threejs, validate_gltf

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from viewers import blender_available, in_export_frame, render_glb_blender  # noqa: E402 (benchmarks/viewers.py)

RESOLUTION = 256
RENDER_SIZE = 256
THREEJS_VIEW = 4  # the worst of the six views at 256² (measured 39.5 dB; the others 40-49 dB)
# three.js vs svflash on the same view and light, both linear float radiance (three.js renders
# into a float render target: no tone mapping, no sRGB output encoding, no 8-bit readback).
# They differ by: three.js's specular anti-aliasing, which adds max|d(normal)/d(pixel)| to the
# roughness (the largest term at low resolution: 34-40 dB at 128², 44-47 dB at 384² for one
# exactly-GGX basis); one least-squares GGX per vertex instead of the blend of tabulated NDFs
# (the summary's vertex_fit_error); Smith height-correlated visibility and a multiple-scattering
# boost instead of the V-groove G; Schlick Fresnel instead of a constant F (the diffuse is
# compensated for F0 only at v·h = 1); 8-bit textures (sRGB base colour, linear normal map,
# ~0.2° normal error) sampled bilinearly with mip maps. Hence a tolerance well below the
# measured value, and far above a render that ignores the normal map (~23-28 dB).
PSNR_TOLERANCE_DB = 35.0


def perturbed_normals(state):
    """Shading normals that differ from the geometric ones by up to ~15°, smoothly."""
    geometric = state.geometric_normals()
    points = state.vertices / state.vertices.abs().max()
    offset = 0.25 * torch.stack([torch.sin(7 * points[:, 1]), torch.cos(5 * points[:, 2]),
                                 torch.sin(6 * points[:, 0])], dim=-1)
    normals = geometric + offset - (offset * geometric).sum(-1, keepdim=True) * geometric
    return normals / normals.norm(dim=-1, keepdim=True)


@pytest.fixture(scope="module")
def scene(small_scene, tmp_path_factory):
    capture, truth = small_scene
    truth = truth.replace(normals=perturbed_normals(truth))
    root = tmp_path_factory.mktemp("export")
    save_result(root / "result", truth)
    code = main(["export", f"result={root / 'result'}", f"out={root / 'out'}", f"resolution={RESOLUTION}",
                 f"json={root / 'summary.json'}", "progress=false"])
    assert code == 0
    return {"capture": capture, "result": root / "result", "out": root / "out",
            "summary": json.loads((root / "summary.json").read_text())}


def test_files_and_their_relations(scene):
    out, summary = scene["out"], scene["summary"]
    state, _ = load_result(scene["result"], dtype=torch.float64)
    basis = state.basis.numpy()
    assert sorted(summary["files"]) == sorted(
        [f"textures/{n}.exr" for n in ("diffuse_albedo", "specular_albedo", "normal_tangent", "normal_object",
                                       "roughness", "weight_0", "weight_1")]
        + [f"textures/{n}.png" for n in ("base_colour", "metallic", "roughness", "normal_tangent")]
        + ["basis_brdfs.json", "mesh_uv.obj", "mesh_uv.mtl", "model.glb", "mesh.ply"])
    weights = np.stack([read_image(out / f"textures/weight_{b}.exr")[..., 0] for b in range(2)], axis=-1)
    diffuse = read_image(out / "textures/diffuse_albedo.exr")
    normals = read_image(out / "textures/normal_object.exr")
    filled = weights.sum(-1) > 0
    assert filled.mean() > 0.2
    np.testing.assert_allclose(weights.sum(-1)[filled], 1.0, atol=1e-5)  # the simplex survives interpolation
    np.testing.assert_allclose(diffuse[filled], weights[filled] @ basis[:, :, 0], atol=1e-5)  # linear in w
    np.testing.assert_allclose(np.linalg.norm(normals[filled], axis=-1), 1.0, atol=1e-5)
    document = json.loads((out / "basis_brdfs.json").read_text())
    assert document["num_bins"] == 90 and len(document["basis"]) == 2
    np.testing.assert_allclose(np.array(document["basis"][1]["specular"]), basis[1, :, 1:])
    for entry, fit in zip(document["basis"], summary["basis_fits"]):
        assert entry["ggx"]["alpha"] == pytest.approx(fit["alpha"])
    # synth makes GGX bases with roughness geomspace(0.12, 0.45): the fit finds them
    assert [f["alpha"] for f in summary["basis_fits"]] == pytest.approx([0.12, 0.45], rel=0.01)
    ply = load_mesh(out / "mesh.ply")
    rotation = np.array(summary["frame"]["rotation"])
    np.testing.assert_allclose(ply["weights"], state.weights.numpy(), atol=1e-6)
    np.testing.assert_allclose(ply["normals"], state.normals.numpy() @ rotation.T, atol=1e-6)


def export_positions(out):
    """Vertex positions of each export (glb, OBJ, PLY) as numpy arrays."""
    import trimesh

    return {"glb": np.asarray(trimesh.load(out / "model.glb", process=False, force="mesh").vertices),
            "obj": np.asarray(trimesh.load(out / "mesh_uv.obj", process=False, force="mesh").vertices),
            "ply": load_mesh(out / "mesh.ply")["vertices"]}


@pytest.mark.parametrize("up", [None, [0.0, -1.0, 0.0], [1.0, 2.0, 2.0]])
def test_every_export_is_y_up_in_one_frame(scene, tmp_path, up):
    """glTF is y up: the capture's up (+z unless up= says otherwise) becomes +y in the glb, the
    OBJ and the PLY alike (each vertex is the rotated capture vertex, none mirrored)."""
    from scipy.spatial import cKDTree

    if up is None:
        out, summary, axis = scene["out"], scene["summary"], np.array([0.0, 0.0, 1.0])
    else:
        out = tmp_path / "out"
        assert main(["export", f"result={scene['result']}", f"out={out}", "resolution=64", "progress=false",
                     f"up=[{','.join(map(str, up))}]", f"json={tmp_path / 'summary.json'}"]) == 0
        summary, axis = json.loads((tmp_path / "summary.json").read_text()), np.array(up) / np.linalg.norm(up)
    state, _ = load_result(scene["result"], dtype=torch.float64)
    world = state.vertices.numpy()
    rotation = np.array(summary["frame"]["rotation"])
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation @ axis, [0.0, 1.0, 0.0], atol=1e-12)
    if up is None:  # the default: (x, y, z) -> (x, z, -y), as Blender's glTF exporter writes
        np.testing.assert_allclose(rotation, [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    expected = world @ rotation.T
    for name, positions in export_positions(out).items():
        distance, _ = cKDTree(expected).query(positions)
        assert distance.max() < 1e-5 * np.ptp(expected), name
        # the highest point along the capture's up is the highest along the export's +y
        assert positions[:, 1].max() == pytest.approx((world @ axis).max(), abs=1e-5 * np.ptp(expected)), name


def test_obj_names_its_material_and_textures(scene):
    out = scene["out"]
    lines = (out / "mesh_uv.obj").read_text().splitlines()
    assert "mtllib mesh_uv.mtl" in lines and "usemtl svflash" in lines
    assert lines.index("usemtl svflash") < next(i for i, line in enumerate(lines) if line.startswith("f "))
    material = (out / "mesh_uv.mtl").read_text().splitlines()
    assert "newmtl svflash" in material
    maps = {line.split()[0]: line.split()[-1] for line in material if line.startswith(("map_", "norm"))}
    assert set(maps) == {"map_Kd", "map_Pr", "map_Pm", "norm", "map_Bump"}
    for name in maps.values():
        assert (out / name).is_file(), name


def test_obj_uvs_are_the_glb_uvs_flipped(scene):
    import trimesh

    obj = trimesh.load(scene["out"] / "mesh_uv.obj", process=False, force="mesh")
    glb = trimesh.load(scene["out"] / "model.glb", process=False, force="mesh")
    assert len(obj.vertices) == len(glb.vertices) == scene["summary"]["atlas"]["vertices"]
    np.testing.assert_allclose(obj.vertices, glb.vertices, atol=1e-6)
    # trimesh flips glTF's v (down) into its own (OBJ, up) convention on load: both agree
    np.testing.assert_allclose(obj.visual.uv, glb.visual.uv, atol=1e-6)


def test_gltf_validator_finds_no_errors(scene, tmp_path):
    from svflash.export.writer import export_result

    schlick = tmp_path / "schlick"
    state, _ = load_result(scene["result"], dtype=torch.float64)
    save_result(schlick, state.replace(brdf_model={"fresnel": "schlick", "ior": 1.5, "cutoff_degrees": 60.0}))
    export_result(schlick, tmp_path / "out", {"gltf"}, resolution=64)
    glbs = [scene["out"] / "model.glb", tmp_path / "out" / "model.glb"]
    reports = validate_gltf(glbs)
    assert len(reports) == len(glbs)
    for report in reports:
        assert report["numErrors"] == 0, report["messages"]
    broken = tmp_path / "broken.glb"  # the validator does report errors: a truncated file
    broken.write_bytes(glbs[0].read_bytes()[: 4000])
    assert validate_gltf([broken])[0]["numErrors"] > 0


def render_svflash(state, intrinsics, world_to_camera, light, shadows=False):
    """svflash's render ``(H, W, 3)`` and coverage; ``shadows``: the light's shadows too (as Cycles
    renders them; three.js, without a shadow map, does not)."""
    from svflash.render.shade import render_view
    from svflash.render.shadows import ShadowCaster

    caster = ShadowCaster(state.vertices, state.faces) if shadows else None
    image, covered = render_view(state, intrinsics, world_to_camera, RENDER_SIZE, RENDER_SIZE, light, shadows=caster)
    return image.permute(1, 2, 0).numpy(), covered.numpy()


def psnr(image, reference, mask):
    error = np.sqrt(np.mean((image[mask] - reference[mask]) ** 2))
    return 20 * math.log10(reference[mask].max() / error)


def photo_view(scene, shadows=False):
    """Photo THREEJS_VIEW's camera at RENDER_SIZE with its flash: svflash's render of the result
    and the camera and light in the exports' frame, for a viewer to render the glb."""
    from svflash.render.shade import flash_light

    capture, k = scene["capture"], THREEJS_VIEW
    intrinsics = capture.cameras.intrinsics[k].clone()
    intrinsics[:2] *= RENDER_SIZE / capture.cameras.width
    world_to_camera = capture.cameras.world_to_camera[k]
    light = flash_light(capture, k)
    state, _ = load_result(scene["result"], dtype=torch.float64)
    reference, covered = render_svflash(state, intrinsics, world_to_camera, light, shadows)
    camera, light_position = in_export_frame(np.array(scene["summary"]["frame"]["rotation"]), world_to_camera.numpy(),
                                             light.position.numpy())
    return {"state": state, "intrinsics": intrinsics, "world_to_camera": world_to_camera, "light": light,
            "reference": reference, "covered": covered, "camera": camera, "light_position": light_position,
            "distance": float(np.linalg.norm(np.linalg.inv(world_to_camera.numpy())[:3, 3]))}


def test_threejs_render_matches_svflash(scene):
    view = photo_view(scene)
    reference, covered, distance = view["reference"], view["covered"], view["distance"]
    three = render_glb_threejs(scene["out"] / "model.glb", view["intrinsics"].numpy(), view["camera"], RENDER_SIZE,
                               RENDER_SIZE, view["light_position"], view["light"].intensity.numpy(), 0.5 * distance,
                               2 * distance)
    mask = binary_erosion(covered & (three[..., 3] > 0))
    assert mask.sum() > 0.9 * binary_erosion(covered).sum()  # same silhouette: camera and pose agree
    score = psnr(three[..., :3], reference, mask)
    print(f"three.js vs svflash: PSNR {score:.2f} dB over {mask.sum()} pixels")
    assert score > PSNR_TOLERANCE_DB
    # the normal map carries the shading normals: without them svflash's render is farther away
    flat, _ = render_svflash(view["state"].replace(normals=None), view["intrinsics"], view["world_to_camera"],
                             view["light"])
    assert psnr(three[..., :3], flat, mask) < score - 3.0


def test_user_errors_exit_2(tmp_path, capsys):
    assert main(["export", f"result={tmp_path}", f"out={tmp_path / 'o'}"]) == 2
    assert "mesh.ply" in capsys.readouterr().err
    assert main(["export", f"result={tmp_path}", f"out={tmp_path / 'o'}", "format=fbx"]) == 2
    assert "format" in capsys.readouterr().err
    assert main(["export", f"result={tmp_path}", f"out={tmp_path / 'o'}", "resolution=3"]) == 2
    assert "resolution=3 is out of range" in capsys.readouterr().err


BLENDER_PSNR_DB = 30.0  # issue 16's target for Blender 3.4 (Debian's package), measured in the notes


def test_blender_render_matches_svflash(scene):
    """The glb imported by Blender's own glTF importer (headless, Cycles) and rendered from a
    photo's camera with a point light at the flash: within BLENDER_PSNR_DB of svflash's render
    of the result, and the importer prints no warning."""
    if not blender_available():
        pytest.skip("blender is not installed (Debian's package; .ci/install.sh installs it)")
    view = photo_view(scene, shadows=True)
    reference, covered, distance = view["reference"], view["covered"], view["distance"]
    image, log = render_glb_blender(scene["out"] / "model.glb", view["intrinsics"].numpy(), view["camera"],
                                    RENDER_SIZE, RENDER_SIZE, view["light_position"], view["light"].intensity.numpy(),
                                    0.1 * distance, 10 * distance)
    warnings = [line for line in log.splitlines() if "warning" in line.lower() or "error" in line.lower()]
    assert not warnings, "\n".join(warnings)
    mask = binary_erosion(covered & (image[..., 3] > 0.99))
    assert mask.sum() > 0.9 * binary_erosion(covered).sum()  # same silhouette: camera, pose and frame agree
    score = psnr(image[..., :3], reference, mask)
    print(f"Blender vs svflash: PSNR {score:.2f} dB over {mask.sum()} pixels")
    assert score > BLENDER_PSNR_DB
