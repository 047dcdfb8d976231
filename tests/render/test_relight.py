"""Relighting: point/directional lights, environment maps with importance sampling, shadows, the CLI."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from svflash.brdf import BrdfModel, evaluate_brdf, make_basis
from svflash.geometry.mesh import safe_normalize
from svflash.render.envmap import (
    EnvironmentMap,
    build_sampler,
    envmap_frame,
    envmap_pdf,
    lookup_envmap,
    pixel_directions,
    sample_envmap,
)
from svflash.render.lights import DirectionalLight
from svflash.render.rasterize import Rasterizer
from svflash.render.relight import estimate_envmap, render_relit, shade_surface
from svflash.render.shade import PointLight, render_view, visible_surface
from svflash.render.shadows import ShadowCaster
from svflash.synth import look_at
from svflash.types import State

REPO = Path(__file__).resolve().parents[2]
F64 = torch.float64


def sphere_state(basis, subdivisions=3):
    """A unit-radius icosphere with exact (radial) shading normals and one basis everywhere."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    vertices = torch.as_tensor(mesh.vertices, dtype=F64)
    weights = torch.ones(len(vertices), basis.shape[0], dtype=F64) / basis.shape[0]
    return State(vertices, torch.as_tensor(mesh.faces, dtype=torch.long), normals=safe_normalize(vertices),
                 basis=basis, weights=weights)


def diffuse_basis(albedo):
    basis = torch.zeros(1, 3, 91, dtype=F64)
    basis[0, :, 0] = torch.as_tensor(albedo, dtype=F64)
    return basis


def glossy_basis():
    return make_basis(torch.tensor([[0.4, 0.3, 0.2]], dtype=F64), torch.tensor([[0.3, 0.3, 0.3]], dtype=F64),
                      torch.tensor([0.3], dtype=F64))


def camera(centre, target=(0.0, 0.0, 0.0), resolution=32, fov_deg=40.0, up=(0.0, 0.0, 1.0)):
    focal = 0.5 * resolution / math.tan(math.radians(fov_deg) / 2)
    intrinsics = torch.tensor([[focal, 0, resolution / 2], [0, focal, resolution / 2], [0, 0, 1.0]], dtype=F64)
    pose = look_at(np.asarray(centre, float), np.asarray(target, float), np.asarray(up, float))
    return intrinsics, torch.as_tensor(pose), resolution, resolution


def test_far_point_light_equals_directional_light_and_the_closed_form():
    state = sphere_state(glossy_basis())
    view = camera((0.5, -3.0, 1.5))
    propagation = torch.tensor([-0.3, 0.6, -1.0], dtype=F64)
    irradiance = torch.tensor([1.0, 0.8, 0.6], dtype=F64)
    far = 1e5
    point = PointLight(-safe_normalize(propagation) * far, irradiance * far ** 2)
    raster = Rasterizer(state.vertices, state.faces, view[2], view[3])
    directional, covered = render_relit(state, *view, [DirectionalLight(propagation, irradiance)], shadows=True,
                                        rasterizer=raster)
    from_point, _ = render_relit(state, *view, [point], shadows=True, rasterizer=raster)
    assert covered.sum() > 300 and directional.max() > 0.05
    # the directions to a light 1e5 away differ by at most 1e-5 rad over the unit sphere
    assert torch.allclose(directional, from_point, rtol=1e-4, atol=1e-4 * float(directional.max()))
    # closed form on a diffuse sphere: rho_d / pi * E * max(n . l, 0) with n the radial normal
    albedo = torch.tensor([0.5, 0.3, 0.2], dtype=F64)
    diffuse = sphere_state(diffuse_basis(albedo))
    image, _ = render_relit(diffuse, *view, [DirectionalLight(propagation, irradiance)], shadows=False,
                            rasterizer=raster)
    surface, _ = visible_surface(diffuse, *view, rasterizer=raster)
    raster.close()
    cosine = (surface.normals(diffuse) @ -safe_normalize(propagation)).clamp_min(0)
    expected = albedo / math.pi * irradiance * cosine.unsqueeze(-1)
    assert torch.allclose(image[:, surface.ys, surface.xs].T, expected, rtol=1e-9, atol=1e-12)


def test_scene_point_light_unshadowed_matches_render_view():
    state = sphere_state(glossy_basis())
    view = camera((2.0, 1.0, 2.0))
    light = PointLight(torch.tensor([1.5, -0.5, 2.0], dtype=F64), torch.tensor([3.0, 2.0, 1.0], dtype=F64))
    relit, _ = render_relit(state, *view, [light], shadows=False)
    reference, _ = render_view(state, *view, light)
    assert torch.allclose(relit, reference, rtol=1e-12, atol=1e-15)


def constant_envmap(radiance, height=16):
    values = torch.as_tensor(radiance, dtype=F64).view(3, 1, 1).expand(3, height, 2 * height).contiguous()
    return EnvironmentMap(values, envmap_frame((0.0, 0.0, 1.0)))


def test_envmap_layout_is_blenders_and_rotation_turns_it_about_up():
    from svflash.render.envmap import direction_to_uv

    env = constant_envmap([1.0, 1.0, 1.0], height=8)
    directions = safe_normalize(torch.randn(1000, 3, generator=torch.Generator().manual_seed(0), dtype=F64))
    x, y, z = directions.unbind(-1)
    # Cycles' direction_to_equirectangular: u = 0.5 - atan2(y, x) / 2 pi, v (from the top row) = acos(z) / pi
    expected = torch.stack([(0.5 - torch.atan2(y, x) / (2 * math.pi)) % 1.0, torch.acos(z) / math.pi], dim=-1)
    difference = (direction_to_uv(env, directions) - expected).abs()
    difference[:, 0] = torch.minimum(difference[:, 0], 1 - difference[:, 0])  # u wraps around
    assert float(difference.max()) < 1e-12
    centres = pixel_directions(env)
    uv = direction_to_uv(env, centres.reshape(-1, 3)).view(8, 16, 2)
    assert torch.allclose(uv[..., 0], (torch.arange(16, dtype=F64) + 0.5).expand(8, 16) / 16)
    assert torch.allclose(uv[..., 1], (torch.arange(8, dtype=F64) + 0.5).unsqueeze(-1).expand(8, 16) / 8)
    turned = EnvironmentMap(env.radiance, envmap_frame((0.0, 0.0, 1.0), rotation_deg=90.0))
    quarter_turn = torch.stack([-y, x, z], dim=-1)  # 90 degrees counter-clockwise about +z
    assert torch.allclose(direction_to_uv(turned, quarter_turn), direction_to_uv(env, directions), atol=1e-9)


def test_diffuse_sphere_under_constant_envmap_is_radiance_times_albedo():
    albedo = torch.tensor([0.6, 0.4, 0.2], dtype=F64)
    level = torch.tensor([2.0, 1.0, 0.5], dtype=F64)
    state = sphere_state(diffuse_basis(albedo))
    samples = 128
    surface, _ = visible_surface(state, *camera((0.3, -3.0, 1.0)))
    expected = (level * albedo).expand(len(surface), 3)
    assert len(surface) > 300
    for sampling in ("envmap", "mis"):
        values = shade_surface(state, surface, [constant_envmap(level)], BrdfModel(), samples,
                               generator=torch.Generator().manual_seed(1), sampling=sampling)
        relative = values / expected
        # env-map sampling: one sample is 4 L rho cos(theta) or 0, standard deviation sqrt(5/3) L rho;
        # the mixture density of "mis" is larger everywhere, so its estimates are in [0, 2 L rho]
        sigma = math.sqrt(5.0 / 3.0) / math.sqrt(samples)
        assert abs(float(relative.mean()) - 1) < 4 * sigma / math.sqrt(values.numel())
        assert float((relative - 1).abs().max()) < 6 * sigma
    # shadow rays on a convex object block (almost) nothing
    shadowed = shade_surface(state, surface, [constant_envmap(level)], BrdfModel(), 32,
                             ShadowCaster(state.vertices, state.faces), torch.Generator().manual_seed(1))
    assert abs(float((shadowed / expected).mean()) - 1) < 0.02


def test_importance_sampled_density_is_normalised_and_proportional_to_luminance():
    env = blob_envmap()
    sampler = build_sampler(env)
    directions = pixel_directions(env).reshape(-1, 3)
    pdf = envmap_pdf(env, sampler, directions).view(env.height, env.width)
    theta = (torch.arange(env.height, dtype=F64) + 0.5) / env.height * math.pi
    solid_angle = (2 * math.pi / env.width) * (math.pi / env.height) * theta.sin().unsqueeze(-1)
    assert abs(float((pdf * solid_angle).sum()) - 1) < 2e-3  # a midpoint rule of the sin(theta) Jacobian
    luminance = 0.2126 * env.radiance[0] + 0.7152 * env.radiance[1] + 0.0722 * env.radiance[2]
    ratio = pdf / luminance
    assert torch.allclose(ratio, ratio.mean().expand_as(ratio), rtol=1e-9)
    # drawn directions land in pixels with the frequencies the tables promise
    generator = torch.Generator().manual_seed(0)
    drawn, density, radiance = sample_envmap(env, sampler, torch.rand(200_000, 2, generator=generator, dtype=F64))
    assert torch.allclose(radiance, lookup_envmap(env, drawn), rtol=1e-6)
    assert torch.allclose(density, envmap_pdf(env, sampler, drawn), rtol=1e-6)
    rows = (torch.acos(drawn[:, 2].clamp(-1, 1)) / math.pi * env.height).long().clamp(0, env.height - 1)
    counts = torch.bincount(rows, minlength=env.height).double() / len(rows)
    expected = sampler.probability.sum(-1)
    assert float((counts - expected).abs().max()) < 5 * math.sqrt(float(expected.max()) / len(rows))


def blob_envmap(height=32):
    """A blue-to-orange sky gradient with a bright broad blob: smooth, strongly non-constant."""
    env = constant_envmap([1.0, 1.0, 1.0], height)
    directions = pixel_directions(env)
    sky = torch.stack([0.2 + 0.3 * directions[..., 2].clamp_min(0), 0.3 + 0.1 * directions[..., 2],
                       0.6 - 0.4 * directions[..., 2].clamp_min(0)]).clamp_min(0.02)
    centre = safe_normalize(torch.tensor([0.5, 0.3, 0.8], dtype=F64))
    blob = 40.0 * torch.exp((directions @ centre - 1.0) / 0.04)
    radiance = sky + blob.unsqueeze(0) * torch.tensor([1.0, 0.9, 0.7], dtype=F64).view(3, 1, 1)
    return EnvironmentMap(radiance, env.frame)


def uniform_hemisphere_estimates(basis, normal, view, env, samples, generator):
    """Reference estimator: directions uniform over the normal's hemisphere, pdf 1 / (2 pi)."""
    count = len(normal)
    u = torch.rand(count, samples, 2, generator=generator, dtype=F64)
    z = u[..., 0]
    radius = (1 - z * z).clamp_min(0).sqrt()
    phi = 2 * math.pi * u[..., 1]
    local = torch.stack([radius * phi.cos(), radius * phi.sin(), z], dim=-1)
    helper = torch.where(normal[:, :1].abs() < 0.9, torch.tensor([1.0, 0, 0], dtype=F64),
                         torch.tensor([0, 1.0, 0], dtype=F64))
    tangent = safe_normalize(torch.linalg.cross(helper, normal, dim=-1))
    bitangent = torch.linalg.cross(normal, tangent, dim=-1)
    directions = (local[..., :1] * tangent[:, None] + local[..., 1:2] * bitangent[:, None] +
                  local[..., 2:] * normal[:, None]).reshape(-1, 3)
    owner = torch.arange(count).repeat_interleave(samples)
    f = evaluate_brdf(basis, torch.ones(len(owner), 1, dtype=F64), directions, view[owner], normal[owner],
                      cutoff=math.radians(60))
    cosine = (directions * normal[owner]).sum(-1, keepdim=True).clamp_min(0)
    values = lookup_envmap(env, directions) * f * cosine * (2 * math.pi)
    return values.view(count, samples, 3)


def test_importance_sampling_agrees_with_uniform_hemisphere_sampling_with_lower_variance():
    env = blob_envmap()
    sampler = build_sampler(env)
    basis = glossy_basis()
    generator = torch.Generator().manual_seed(2)
    normal = safe_normalize(torch.tensor([[0, 0, 1.0], [0.4, 0.2, 0.9], [1, 0, 0.2], [-0.3, 0.5, 0.8],
                                          [0.5, 0.3, 0.8], [0, -1, 0.3]], dtype=F64))
    view = safe_normalize(normal + torch.tensor([0.3, -0.4, 0.2], dtype=F64))
    weights = torch.ones(len(normal), 1, dtype=F64)
    uniform = uniform_hemisphere_estimates(basis, normal, view, env, 60_000, generator)
    mean_uniform, error_uniform = uniform.mean(1), uniform.std(1) / math.sqrt(uniform.shape[1])
    assert (mean_uniform > 0.01).all()
    variances = {}
    for sampling in ("envmap", "mis"):
        estimates = estimate_envmap(basis, weights, normal, view, env, sampler, 10_000, generator,
                                    brdf=BrdfModel(), sampling=sampling)
        mean, error = estimates.mean(1), estimates.std(1) / math.sqrt(estimates.shape[1])
        z = (mean - mean_uniform).abs() / (error.square() + error_uniform.square()).sqrt()
        assert float(z.max()) < 5.0, (sampling, z)
        variances[sampling] = estimates.var(1)
    # per-sample variance: env-map sampling is lower where the blob is above the horizon
    # (all points but the last, which faces away from it); MIS is lower everywhere
    assert (variances["envmap"][:-1] < uniform.var(1)[:-1]).all()
    assert float(variances["envmap"].sum() / uniform.var(1).sum()) < 0.1
    assert (variances["mis"].sum(-1) < uniform.var(1).sum(-1)).all()
    assert (variances["mis"][-1] < variances["envmap"][-1]).all()


def box_on_plane():
    """A 4 x 4 plane at z = 0 (vertices 0-3) and a box [-0.2, 0.2]^2 x [0.2, 0.5] above it."""
    import trimesh

    box = trimesh.creation.box(extents=(0.4, 0.4, 0.3))
    box.apply_translation((0, 0, 0.35))
    plane = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], float)
    vertices = np.concatenate([plane, box.vertices])
    faces = np.concatenate([[[0, 1, 2], [0, 2, 3]], box.faces + 4])
    vertices_t = torch.as_tensor(vertices, dtype=F64)
    faces_t = torch.as_tensor(faces, dtype=torch.long)
    normals = torch.zeros_like(vertices_t)
    normals[:, 2] = 1.0  # the plane's normal; the box's shading does not matter here
    return State(vertices_t, faces_t, normals=normals, basis=diffuse_basis([0.5, 0.5, 0.5]),
                 weights=torch.ones(len(vertices), 1, dtype=F64))


def segment_hits_box(points, light, low=(-0.2, -0.2, 0.2), high=(0.2, 0.2, 0.5)):
    """Slab test: does the segment from each point (N, 3) to ``light`` (3,) or (N, 3) cross the box?"""
    low, high = torch.tensor(low, dtype=F64), torch.tensor(high, dtype=F64)
    direction = light - points
    with np.errstate(divide="ignore"):
        inverse = 1.0 / direction
    t0, t1 = (low - points) * inverse, (high - points) * inverse
    near = torch.minimum(t0, t1).amax(-1)
    far = torch.maximum(t0, t1).amin(-1)
    return (near <= far) & (far > 0) & (near < 1)


@pytest.mark.parametrize("kind", ["point", "directional"])
def test_box_casts_the_ray_cast_shadow_on_the_plane(kind):
    state = box_on_plane()
    view = camera((0.0, -0.5, 4.0), resolution=48, fov_deg=50.0, up=(0, 1.0, 0))
    surface, _ = visible_surface(state, *view)
    on_plane = (surface.faces < 4).all(-1)
    plane = surface.select(on_plane.nonzero().squeeze(-1))
    if kind == "point":
        position = torch.tensor([0.8, 0.3, 1.5], dtype=F64)
        light = PointLight(position, torch.tensor([2.0, 2.0, 2.0], dtype=F64))
        far_point = position
    else:
        propagation = torch.tensor([-1.0, -0.3, -1.0], dtype=F64)
        light = DirectionalLight(propagation, torch.tensor([1.0, 1.0, 1.0], dtype=F64))
        far_point = plane.points - safe_normalize(propagation) * 100.0  # (N, 3): parallel rays
    shadowed = shade_surface(state, plane, [light], BrdfModel(), shadows=ShadowCaster(state.vertices, state.faces))
    unshadowed = shade_surface(state, plane, [light], BrdfModel(), shadows=None)
    blocked = segment_hits_box(plane.points, far_point)
    assert blocked.sum() > 30 and (~blocked).sum() > 300  # a visible shadow and lit floor
    assert (unshadowed > 0.01).all()
    agree = torch.where(blocked, shadowed[:, 0] == 0, torch.isclose(shadowed[:, 0], unshadowed[:, 0], rtol=1e-12))
    assert agree.float().mean() > 0.99  # only pixels on the shadow's edge may differ
    assert float(shadowed[blocked, 0].mean()) < 0.1 * float(unshadowed[blocked, 0].mean())


def write_envmap(path, height=8):
    from svflash.io.images import write_exr

    rows = np.linspace(1.5, 0.2, height)[:, None, None]
    image = np.broadcast_to(rows * np.array([1.0, 0.9, 0.8]), (height, 2 * height, 3))
    write_exr(path, image)
    return path


def test_cli_turntable_under_an_envmap_writes_frames_and_a_gif(tmp_path, capsys):
    from PIL import Image

    from svflash.cli import main
    from svflash.io.images import read_image

    envmap = write_envmap(tmp_path / "sky.exr")
    out = tmp_path / "turntable"
    arguments = ["render", f"result={REPO / 'tests/data/bumpy_sphere/ground_truth'}", f"envmap={envmap}",
                 "turntable=3", "resolution=24", "samples=4", "gif=true", "background=true", f"out={out}",
                 f"json={tmp_path / 'summary.json'}"]
    assert main(arguments) == 0, capsys.readouterr().err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["images"] == ["frame_000.exr", "frame_001.exr", "frame_002.exr"]
    frames = [read_image(out / name) for name in summary["images"]]
    assert all(frame.shape == (24, 24, 3) for frame in frames)
    assert all((out / "preview" / f"frame_{k:03d}.png").is_file() for k in range(3))
    assert not np.allclose(frames[0], frames[1])  # the camera moved
    corner = frames[0][0, 0]  # the background shows the map (radiance between 0.2 and 1.5)
    assert 0.19 < corner.max() < 1.51 and frames[0][12, 12].max() > 0
    with Image.open(out / "turntable.gif") as gif:
        assert gif.n_frames == 3 and gif.size == (24, 24)


def test_cli_scene_lights_file(tmp_path, capsys):
    from svflash.cli import main
    from svflash.io.images import read_image

    write_envmap(tmp_path / "sky.exr")
    lights = tmp_path / "lights.json"
    lights.write_text(json.dumps({"lights": [
        {"type": "point", "position": [0.0, 0.0, 1.0], "intensity": [0.05, 0.05, 0.05]},
        {"type": "directional", "direction": [0.0, 0.0, -1.0], "irradiance": [0.5, 0.5, 0.5]},
        {"type": "envmap", "path": "sky.exr", "scale": 0.5, "rotation_deg": 30}]}))
    result = REPO / "tests/data/bumpy_sphere/ground_truth"
    out = tmp_path / "scene"
    assert main(["render", f"result={result}", f"lights={lights}", "turntable=1", "resolution=16", "samples=2",
                 "gif=false", f"out={out}"]) == 0, capsys.readouterr().err
    assert read_image(out / "frame_000.exr").max() > 0
    lights.write_text(json.dumps({"lights": [{"type": "spot", "position": [0, 0, 1]}]}))
    assert main(["render", f"result={result}", f"lights={lights}", "turntable=1", f"out={out}"]) == 2
    error = capsys.readouterr().err
    assert str(lights) in error and "'spot'" in error and "point, directional or envmap" in error
    assert main(["render", f"result={result}", "turntable=1", "cameras=x", f"out={out}"]) == 2
    assert "cameras=COLMAP_MODEL_DIR or turntable=N" in capsys.readouterr().err
    assert main(["render", f"result={result}", "turntable=1", f"envmap={tmp_path / 'none.exr'}", f"out={out}"]) == 2
    assert "none.exr: environment map not found" in capsys.readouterr().err


def test_point_light_under_the_box_is_not_shadowed_by_it():
    """Shadow rays stop at the light: the box beyond it casts nothing on the plane."""
    state = box_on_plane()
    view = camera((0.0, -0.5, 4.0), resolution=32, fov_deg=50.0, up=(0, 1.0, 0))
    surface, _ = visible_surface(state, *view)
    plane = surface.select((surface.faces < 4).all(-1).nonzero().squeeze(-1))
    light = PointLight(torch.tensor([0.1, 0.05, 0.12], dtype=F64), torch.tensor([1.0, 1.0, 1.0], dtype=F64))
    assert not segment_hits_box(plane.points, light.position).any()
    shadowed = shade_surface(state, plane, [light], BrdfModel(), shadows=ShadowCaster(state.vertices, state.faces))
    unshadowed = shade_surface(state, plane, [light], BrdfModel(), shadows=None)
    assert len(plane) > 300 and torch.allclose(shadowed, unshadowed, rtol=1e-12)


def test_cli_scene_point_light_on_colmap_cameras_matches_the_per_image_lights_file(tmp_path, capsys):
    """The relit path (scene file) and the original path (per-image file) agree for one point light."""
    from svflash.cli import main
    from svflash.io.colmap import write_model
    from svflash.io.images import read_image
    from svflash.io.result import load_result
    from svflash.render.turntable import orbit_poses

    result = REPO / "tests/data/bumpy_sphere/ground_truth"
    state, _ = load_result(result, dtype=F64)
    intrinsics, poses = orbit_poses(state.vertices, 2, 24, elevation_deg=35.0)
    write_model(tmp_path / "model", ["a.png", "b.png"], intrinsics.numpy(), poses.numpy(), 24, 24)
    light = {"position": [0.3, -0.2, 0.4], "intensity": [0.05, 0.04, 0.03]}
    (tmp_path / "scene.json").write_text(json.dumps({"lights": [dict(type="point", **light)]}))
    (tmp_path / "per_image.json").write_text(json.dumps({"a.png": light, "b.png": light}))
    for kind in ("scene", "per_image"):
        assert main(["render", f"result={result}", f"cameras={tmp_path / 'model'}", f"lights={tmp_path / kind}.json",
                     "shadows=false", "dtype=float64", f"out={tmp_path / kind}"]) == 0, capsys.readouterr().err
    for name in ("a.exr", "b.exr"):
        relit, original = read_image(tmp_path / "scene" / name), read_image(tmp_path / "per_image" / name)
        assert original.max() > 0.01
        np.testing.assert_allclose(relit, original, rtol=1e-6, atol=1e-9)
