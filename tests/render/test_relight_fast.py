"""The batched relighting estimator and shadows for every light (issue 16, item 5): the fast
estimator against a per-sample loop and closed forms, shadows against explicit rays cast by
trimesh's own (numpy, not embree) intersector, and per-image point lights and the flash of
`svflash render` casting shadows."""
import json
import math

import numpy as np
import pytest
import torch
from test_relight import F64, box_on_plane, camera, diffuse_basis, segment_hits_box

from svflash.brdf import BrdfModel, make_basis, shade
from svflash.geometry.mesh import face_normals
from svflash.render.envmap import (
    EnvironmentMap,
    build_sampler,
    envmap_frame,
    envmap_pdf,
    lookup_envmap,
    sample_envmap,
)
from svflash.render.relight import cosine_hemisphere, estimate_envmap, render_relit, sample_uniforms
from svflash.render.shade import PointLight, render_view, visible_surface
from svflash.render.shadows import ShadowCaster
from svflash.types import State

LIGHT = (0.8, 0.3, 1.5)  # the point light whose shadow the box throws on the plane
VIEW = dict(centre=(0.0, -0.5, 4.0), resolution=40, fov_deg=50.0, up=(0, 1.0, 0))


def glossy_box_on_plane():
    """:func:`box_on_plane` with three glossy bases blended differently at every vertex."""
    state = box_on_plane()
    basis = make_basis(torch.tensor([[0.5, 0.4, 0.3], [0.1, 0.2, 0.3], [0.3, 0.3, 0.1]], dtype=F64),
                       torch.tensor([[0.2, 0.2, 0.2], [0.6, 0.5, 0.4], [0.1, 0.1, 0.1]], dtype=F64),
                       torch.tensor([0.5, 0.15, 0.3], dtype=F64))
    weights = torch.rand(len(state.vertices), 3, generator=torch.Generator().manual_seed(5), dtype=F64)
    weights = weights / weights.sum(-1, keepdim=True)
    return State(state.vertices, state.faces, normals=state.normals, basis=basis, weights=weights)


def sky_with_sun(height=16, sun=(3, 10), sun_radiance=40.0):
    """A ``(3, H, 2H)`` map: a dim gradient sky and one bright pixel ``sun`` (row, column)."""
    rows = torch.linspace(0.6, 0.05, height, dtype=F64).view(1, height, 1)
    radiance = (rows * torch.tensor([0.5, 0.6, 0.8], dtype=F64).view(3, 1, 1)).expand(3, height, 2 * height).clone()
    radiance[:, sun[0], sun[1]] = sun_radiance
    return EnvironmentMap(radiance, envmap_frame((0.0, 0.0, 1.0)))


def reference_estimates(state, surface, env, samples, seed, sampling, caster, brdf):
    """``(N, S, C)``: :func:`estimate_envmap`'s samples, one sample at a time for every point
    with ``svflash.brdf.shade`` and the caster's rays, from the same uniforms."""
    normal, weights = surface.normals(state), surface.weights(state)
    sampler = build_sampler(env)
    uniforms = sample_uniforms(len(surface), samples, torch.Generator().manual_seed(seed))
    from_envmap = (samples + 1) // 2 if sampling == "mis" else samples
    geometric = face_normals(state.vertices, surface.faces)
    columns = []
    for s in range(samples):
        if s < from_envmap:
            directions, density, radiance = sample_envmap(env, sampler, uniforms[:, s])
        else:
            directions = cosine_hemisphere(normal, uniforms[:, s])
        if sampling == "mis":
            radiance = lookup_envmap(env, directions)
            cosine = (normal * directions).sum(-1).clamp_min(0) / math.pi
            density = (from_envmap * envmap_pdf(env, sampler, directions) + (samples - from_envmap) * cosine) / samples
        seen = caster.visible(surface.points, geometric, directions).unsqueeze(-1).to(F64)
        columns.append(shade(state.basis, weights, directions, surface.view, normal, radiance / density.unsqueeze(-1)
                             * seen, **brdf.brdf_kwargs()))
    return torch.stack(columns, dim=1)


@pytest.mark.parametrize("sampling, samples", [("envmap", 12), ("mis", 12), ("mis", 7)])
def test_batched_estimator_equals_the_per_sample_loop(sampling, samples):
    state = glossy_box_on_plane()
    surface, _ = visible_surface(state, *camera(**VIEW))
    env = sky_with_sun()
    caster = ShadowCaster(state.vertices, state.faces)
    brdf = BrdfModel(fresnel="schlick", retro=(0.4, -0.2))
    fast = estimate_envmap(state.basis, surface.weights(state), surface.normals(state), surface.view, env,
                           build_sampler(env), samples, torch.Generator().manual_seed(7),
                           lambda d, owner: caster.visible(surface.points[owner], face_normals(
                               state.vertices, surface.faces)[owner], d), brdf, sampling)
    slow = reference_estimates(state, surface, env, samples, 7, sampling, caster, brdf)
    assert fast.shape == (len(surface), samples, 3)
    torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-13)
    unshadowed = estimate_envmap(state.basis, surface.weights(state), surface.normals(state), surface.view, env,
                                 build_sampler(env), samples, torch.Generator().manual_seed(7), None, brdf, sampling)
    dark = (unshadowed.sum(-1) > 0) & (fast.sum(-1) == 0)
    assert dark.double().mean() > 0.01 and (fast > 0).double().mean() > 0.3  # the test sees shadows and light


@pytest.mark.parametrize("sampling", ["envmap", "mis"])
def test_lambertian_plane_under_a_constant_map_has_radiance_albedo_times_map(sampling):
    albedo, level = torch.tensor([0.6, 0.5, 0.3], dtype=F64), torch.tensor([1.0, 2.0, 0.5], dtype=F64)
    plane = box_on_plane()
    state = State(plane.vertices[:4], plane.faces[:2], normals=plane.normals[:4], basis=diffuse_basis(albedo),
                  weights=torch.ones(4, 1, dtype=F64))
    env = EnvironmentMap(level.view(3, 1, 1).expand(3, 8, 16).clone(), envmap_frame((0.0, 0.0, 1.0)))
    view = camera((0.3, -0.4, 1.2), resolution=24, fov_deg=60.0, up=(0, 1.0, 0))
    shadowed, covered = render_relit(state, *view, [env], samples=64, shadows=True, seed=3, sampling=sampling)
    unshadowed, _ = render_relit(state, *view, [env], samples=64, shadows=False, seed=3, sampling=sampling)
    assert covered.all()
    assert torch.equal(shadowed, unshadowed)  # nothing above the plane, and its own rays leave it
    ratio = shadowed / (albedo * level).view(3, 1, 1)
    assert abs(float(ratio.mean()) - 1) < 0.01
    assert float((ratio - 1).abs().max()) < 0.25


def plane_pixels(state, view):
    """The surface points seen on the plane (faces 0-1 of :func:`box_on_plane`)."""
    surface, _ = visible_surface(state, *view)
    return surface.select((surface.faces < 4).all(-1).nonzero().squeeze(-1))


def blocked_by_explicit_rays(state, points, targets=None, directions=None):
    """``(N,)`` bool: trimesh's numpy intersector finds the mesh between each point and its
    target ``(N, 3)`` / ``(3,)`` (a point light), or anywhere along ``directions`` ``(N, 3)``."""
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector

    mesh = trimesh.Trimesh(state.vertices.numpy(), state.faces.numpy(), process=False)
    start = points.numpy() + np.array([0.0, 0.0, 1e-6])  # just above the plane (normal +z)
    if targets is not None:
        offset = np.broadcast_to(targets.numpy(), start.shape) - start
        distance = np.linalg.norm(offset, axis=-1)
        rays = offset / distance[:, None]
    else:
        rays, distance = directions.numpy(), np.full(len(start), np.inf)
    _, ray_ids, locations = RayMeshIntersector(mesh).intersects_id(start, rays, multiple_hits=False,
                                                                     return_locations=True)
    blocked = np.zeros(len(start), dtype=bool)
    blocked[ray_ids] = np.linalg.norm(locations - start[ray_ids], axis=-1) < distance[ray_ids]
    return torch.as_tensor(blocked)


@pytest.mark.parametrize("renderer", ["render_view", "render_relit"])
def test_point_light_shadow_of_the_box_matches_explicit_rays(renderer):
    state = box_on_plane()
    view = camera(**VIEW)
    light = PointLight(torch.tensor(LIGHT, dtype=F64), torch.tensor([2.0, 2.0, 2.0], dtype=F64))
    if renderer == "render_view":
        shadowed, _ = render_view(state, *view, light, shadows=ShadowCaster(state.vertices, state.faces))
        unshadowed, _ = render_view(state, *view, light)
    else:
        shadowed, _ = render_relit(state, *view, [light], shadows=True)
        unshadowed, _ = render_relit(state, *view, [light], shadows=False)
    plane = plane_pixels(state, view)
    blocked = blocked_by_explicit_rays(state, plane.points, targets=light.position)
    assert blocked.sum() > 30 and (~blocked).sum() > 300
    assert torch.equal(blocked, segment_hits_box(plane.points, light.position))  # the reference agrees with geometry
    lit, dark = shadowed[0, plane.ys, plane.xs], unshadowed[0, plane.ys, plane.xs]
    assert (dark > 0.01).all()
    agree = torch.where(blocked, lit == 0, lit == dark)
    assert agree.double().mean() > 0.99  # only a pixel on the shadow's edge may differ


def test_envmap_shadow_of_the_box_matches_explicit_rays_toward_the_sun():
    """A map that is dark but for one pixel: where rays to all its corners are blocked the
    plane is black; where none is, it is as bright as without shadows (same samples)."""
    state = box_on_plane()
    view = camera(**VIEW)
    height, sun = 16, (5, 10)
    radiance = torch.zeros(3, height, 2 * height, dtype=F64)
    radiance[:, sun[0], sun[1]] = 50.0
    env = EnvironmentMap(radiance, envmap_frame((0.0, 0.0, 1.0)))
    shadowed, _ = render_relit(state, *view, [env], samples=8, shadows=True, seed=1)
    unshadowed, _ = render_relit(state, *view, [env], samples=8, shadows=False, seed=1)
    plane = plane_pixels(state, view)
    from svflash.render.envmap import uv_to_direction

    corners = torch.tensor([[sun[1] + a, sun[0] + b] for a in (0.0, 1.0) for b in (0.0, 1.0)], dtype=F64)
    corners = corners / torch.tensor([2 * height, height], dtype=F64)
    towards = uv_to_direction(env, corners)  # (4, 3)
    assert (towards[:, 2] > 0.3).all()  # the sun is above the plane
    hits = torch.stack([blocked_by_explicit_rays(state, plane.points, directions=d.expand(len(plane), 3))
                        for d in towards])
    umbra, open_sky = hits.all(0), ~hits.any(0)
    assert umbra.sum() > 20 and open_sky.sum() > 300
    lit, bare = shadowed[:, plane.ys, plane.xs], unshadowed[:, plane.ys, plane.xs]
    assert (bare[:, open_sky | umbra] > 0.05).all()
    assert (lit[:, umbra] == 0).all()
    torch.testing.assert_close(lit[:, open_sky], bare[:, open_sky], rtol=1e-12, atol=0)


def test_shadow_caster_limits_threads_and_rays_from_behind():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)
    caster = ShadowCaster(torch.as_tensor(sphere.vertices), torch.as_tensor(sphere.faces), threads=1)
    origins, up = np.zeros((6, 3)), np.tile([[0.0, 0.0, 1.0]], (6, 1))
    limits = np.array([-1.0, 0.0, 0.5, 0.9, 1.1, np.inf])  # the sphere is ~1 away; a negative limit blocks nothing
    assert caster.blocked(origins, up, limits).tolist() == [False, False, False, False, True, True]
    generator = np.random.default_rng(0)
    many = generator.normal(size=(40_000, 3)) * 0.8
    rays = generator.normal(size=(40_000, 3))
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    reach = generator.uniform(0.0, 2.0, 40_000)
    single = caster.blocked(many, rays, reach)
    caster.threads = 2
    assert np.array_equal(caster.blocked(many, rays, reach), single) and 0.2 < single.mean() < 0.9


def box_result(tmp_path):
    """A result folder (mesh.ply + basis.json) of :func:`box_on_plane` and a COLMAP model of
    one 40 px camera looking down at it, image ``view.png``."""
    from svflash.io.colmap import write_model
    from svflash.io.result import save_result

    save_result(tmp_path / "result", box_on_plane())
    intrinsics, pose, width, height = camera(**VIEW)
    write_model(tmp_path / "model", ["view.png"], intrinsics[None].numpy(), pose[None].numpy(), width, height)
    return tmp_path / "result", tmp_path / "model"


def render_cli(tmp_path, capsys, result, model, name, *extra):
    from svflash.cli import main
    from svflash.io.images import read_image

    out = tmp_path / name
    assert main(["render", f"result={result}", f"cameras={model}", "supersample=1", "dtype=float64", "png=false",
                 f"out={out}", *extra]) == 0, capsys.readouterr().err
    return torch.as_tensor(read_image(out / "view.exr"), dtype=F64)


def test_cli_per_image_point_light_casts_the_shadow_of_the_box(tmp_path, capsys):
    result, model = box_result(tmp_path)
    lights = tmp_path / "lights.json"
    lights.write_text(json.dumps({"view.png": {"position": list(LIGHT), "intensity": [2.0, 2.0, 2.0]}}))
    shadowed = render_cli(tmp_path, capsys, result, model, "on", f"lights={lights}")
    unshadowed = render_cli(tmp_path, capsys, result, model, "off", f"lights={lights}", "shadows=false")
    state = box_on_plane()
    plane = plane_pixels(state, camera(**VIEW))
    blocked = segment_hits_box(plane.points, torch.tensor(LIGHT, dtype=F64))
    lit, bare = shadowed[plane.ys, plane.xs, 0], unshadowed[plane.ys, plane.xs, 0]
    assert blocked.sum() > 30 and (bare[blocked] > 0.01).all()
    assert float(lit[blocked].mean()) < 0.1 * float(bare[blocked].mean())  # behind the box: dark
    torch.testing.assert_close(lit[~blocked].median(), bare[~blocked].median())  # the lit floor: unchanged
    assert (shadowed <= unshadowed + 1e-12).all()


def test_cli_flash_casts_the_shadow_of_the_box(tmp_path, capsys):
    """No lights file: the flash (2.5 units right of the lens, flash.yaml beside the model) casts
    a shadow with shadows=true and none with shadows=false."""
    result, model = box_result(tmp_path)
    (model / "flash.yaml").write_text("position: [2.5, 0.0, 0.0]\nintensity: [20.0, 20.0, 20.0]\n")
    shadowed = render_cli(tmp_path, capsys, result, model, "on")
    unshadowed = render_cli(tmp_path, capsys, result, model, "off", "shadows=false")
    state = box_on_plane()
    intrinsics, pose, _, _ = camera(**VIEW)
    flash = (pose[:3, :3].T @ (torch.tensor([2.5, 0.0, 0.0], dtype=F64) - pose[:3, 3]))
    plane = plane_pixels(state, camera(**VIEW))
    blocked = segment_hits_box(plane.points, flash)
    lit, bare = shadowed[plane.ys, plane.xs, 0], unshadowed[plane.ys, plane.xs, 0]
    assert blocked.sum() > 10 and (bare[blocked] > 0.01).all()
    assert float(lit[blocked].mean()) < 0.1 * float(bare[blocked].mean())
    assert (shadowed <= unshadowed + 1e-12).all()


def test_the_image_depends_on_the_seed_not_on_the_workers_and_torch_threads_come_back():
    state = glossy_box_on_plane()
    view = camera(**VIEW)
    env = sky_with_sun()
    threads = torch.get_num_threads()
    kwargs = dict(samples=8, seed=4, rows_per_chunk=1 << 11)  # many chunks
    one, _ = render_relit(state, *view, [env], workers=1, **kwargs)
    two, _ = render_relit(state, *view, [env], workers=2, **kwargs)
    assert torch.get_num_threads() == threads
    assert torch.equal(one, two)
    other, _ = render_relit(state, *view, [env], workers=2, **{**kwargs, "seed": 5})
    assert not torch.equal(one, other) and torch.allclose(one.mean(), other.mean(), rtol=0.05)


def test_an_error_in_a_chunk_reaches_the_caller_and_torch_threads_come_back():
    from svflash.render.relight import map_on_threads

    def fail_on_three(value):
        if value == 3:
            raise RuntimeError("chunk 3")
        return value

    threads = torch.get_num_threads()
    assert list(map_on_threads(fail_on_three, [0, 1, 2], workers=2)) == [0, 1, 2]
    with pytest.raises(RuntimeError, match="chunk 3"):
        list(map_on_threads(fail_on_three, range(10), workers=2))
    assert torch.get_num_threads() == threads


def test_map_on_threads_runs_the_calls_at_once_with_torch_on_one_thread():
    """Two calls meet at a two-party barrier, which only works if they run at the same time (run
    one after the other, the first would wait out the timeout); each sees torch on one thread,
    the caller's thread count comes back afterwards, and the results keep their order."""
    import threading

    from svflash.render.relight import map_on_threads

    barrier = threading.Barrier(2, timeout=10)
    before = torch.get_num_threads()

    def call(value):
        barrier.wait()
        return value, torch.get_num_threads()

    results = list(map_on_threads(call, [3, 7], workers=2))
    assert [value for value, _ in results] == [3, 7]
    assert all(threads == 1 for _, threads in results)
    assert torch.get_num_threads() == before
