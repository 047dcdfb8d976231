"""Photo-consistency along the normals (svflash.geometry.photometric, geometry.photometric):
a textured sphere pushed off its true surface is pulled back by the search."""
import math

import numpy as np
import pytest
import torch

from svflash.geometry import photometric


@pytest.fixture(scope="module")
def textured_sphere():
    """A speckled Lambertian sphere (5 cm radius) photographed by 24 flash photos, and its state."""
    import trimesh
    from support import flash_capture

    from svflash.reflectance import unit_diffuse_bases
    from svflash.types import State

    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.05)
    vertices, faces = torch.as_tensor(mesh.vertices), torch.as_tensor(mesh.faces)
    albedo = torch.as_tensor(np.random.default_rng(1).uniform(0.1, 0.9, size=(len(vertices), 3)))
    truth = State(vertices=vertices, faces=faces, basis=unit_diffuse_bases(3, 90),
                  weights=albedo, brdf_model={"diffuse_bases": 3})
    capture = flash_capture(truth, seed=4)
    return capture, truth


def test_rank_within_groups_matches_a_loop():
    generator = torch.Generator().manual_seed(0)
    group = torch.randint(0, 7, (60,), generator=generator)
    key = torch.rand(60, generator=generator)
    rank = photometric.rank_within_groups(group, key, 8)
    for g in range(8):
        rows = (group == g).nonzero().squeeze(-1).tolist()
        expected = sorted(rows, key=lambda r: float(key[r]))
        assert [int(rank[r]) for r in expected] == list(range(len(rows)))


def test_best_offset_is_the_parabola_minimum():
    offsets = torch.linspace(-2, 2, 5, dtype=torch.float64)
    costs = ((offsets - 0.3) ** 2 + 1.0).unsqueeze(0)                       # an exact parabola
    best, gain = photometric.best_offsets(costs, offsets)
    assert math.isclose(float(best[0]), 0.3, abs_tol=1e-12)
    assert math.isclose(float(gain[0]), (1.09 - 1.0) / 1.09, rel_tol=1e-9)
    flat = torch.ones(1, 5, dtype=torch.float64)                             # no information: stay
    best, gain = photometric.best_offsets(flat, offsets, min_gain=0.01)
    assert float(best[0]) == 0.0 and float(gain[0]) == 0.0


def displaced(textured_sphere, shift: float = 0.0015):
    """The sphere's vertices pushed ``shift`` outward, observed: (capture, truth, normals, moved
    state, row weights, 13 candidate offsets over +-3 mm, patch spacing)."""
    from svflash.brdf import BrdfModel
    from svflash.reflectance import reflectance_rows
    from svflash.registry import get_stage

    capture, truth = textured_sphere
    normals = truth.geometric_normals()
    moved = truth.replace(vertices=truth.vertices + shift * normals)
    moved = get_stage("observe", "pyrender")({"flash_shadows": False})(capture, moved)
    rows = reflectance_rows(moved.observations, normals, BrdfModel(diffuse_bases=3))
    offsets = torch.linspace(-0.003, 0.003, 13, dtype=torch.float64)
    spacing = 0.3 / float(capture.cameras.intrinsics[0, 0, 0])
    return capture, truth, normals, moved, rows.weight, offsets, spacing


@pytest.mark.parametrize("compare", ["model", "patch"])
def test_search_pulls_a_displaced_surface_back(textured_sphere, compare):
    """Vertices pushed 1.5 mm outward (about one mean edge) are found 1.5 mm inside, and the
    true surface costs less than the displaced one."""
    shift = 0.0015
    capture, truth, normals, moved, row_weight, offsets, spacing = displaced(textured_sphere, shift)
    costs = photometric.photometric_costs(capture, moved.observations, moved.vertices, normals, normals,
                                          truth.basis, truth.weights, row_weight, offsets, 3, spacing,
                                          compare=compare)
    best, gain = photometric.best_offsets(costs, offsets, min_gain=0.05)
    seen = (moved.observations.counts_per_vertex() >= 6) & (gain > 0)
    assert int(seen.sum()) > 0.5 * truth.num_vertices
    assert abs(float(best[seen].median()) + shift) < 0.25 * shift, float(best[seen].median())
    back = int(torch.argmin((offsets + shift).abs()))
    assert float(costs[seen, back].mean()) < 0.5 * float(costs[seen, int(torch.argmin(offsets.abs()))].mean())


def test_nehab_with_photometric_positions_gets_closer_to_the_truth(textured_sphere):
    from svflash.registry import get_stage

    capture, truth = textured_sphere
    normals = truth.geometric_normals()
    moved = truth.replace(vertices=truth.vertices + 0.0015 * normals, normals=normals)
    moved = get_stage("observe", "pyrender")()(capture, moved)
    plain = get_stage("geometry", "nehab")({"photometric": False})(capture, moved)
    photo = get_stage("geometry", "nehab")({"photometric": True})(capture, moved)

    def error(state):
        return float((state.vertices.norm(dim=-1) - 0.05).abs().mean())

    assert photo.info["photometric_moved"] > 0.5 * truth.num_vertices
    assert error(photo) < 0.4 * error(plain), (error(photo), error(plain))


def test_outside_masks_agrees_with_a_loop_over_cameras_and_pixels(textured_sphere):
    """Points 1 mm inside the sphere are inside every silhouette; points 3 mm outside it near
    the equator (where the orbit's silhouettes pass) are outside some mask; both as a plain
    loop over cameras with the nearest pixel says (without the margin, which only matters
    within a pixel of a mask's edge)."""
    capture, truth = textured_sphere
    directions = truth.vertices / truth.vertices.norm(dim=-1, keepdim=True)
    pick = torch.arange(0, truth.num_vertices, 37)
    inner, outer = directions[pick] * 0.049, directions[pick] * 0.053
    flags_in, flags_out = (photometric.outside_masks(capture, inner, margin=0),
                           photometric.outside_masks(capture, outer, margin=0))

    def loop(points):
        flags = []
        for point in points.tolist():
            outside = False
            for k in range(len(capture.photos)):
                pose, intrinsics = capture.cameras.world_to_camera[k], capture.cameras.intrinsics[k]
                camera = pose[:3, :3] @ torch.tensor(point, dtype=pose.dtype) + pose[:3, 3]
                x, y = (intrinsics @ camera)[:2] / camera[2]
                column, row = int(math.floor(x)), int(math.floor(y))
                if camera[2] > 0 and 0 <= column < capture.masks.shape[2] and 0 <= row < capture.masks.shape[1]:
                    outside |= not bool(capture.masks[k, row, column])
            flags.append(outside)
        return torch.tensor(flags)

    assert not flags_in.any()
    assert torch.equal(flags_in, loop(inner))
    assert torch.equal(flags_out, loop(outer))
    equator = directions[pick, 2].abs() < 0.2
    assert float(flags_out[equator].float().mean()) > 0.9
    on_surface = photometric.outside_masks(capture, directions[pick] * 0.05)
    assert float(on_surface.float().mean()) < 0.02                           # the margin keeps the silhouettes in


def test_candidates_outside_the_hull_cost_infinity_and_the_search_still_finds_the_surface(textured_sphere):
    shift = 0.0015
    capture, truth, normals, moved, row_weight, offsets, spacing = displaced(textured_sphere, shift)
    costs = photometric.photometric_costs(capture, moved.observations, moved.vertices, normals, normals,
                                          truth.basis, truth.weights, row_weight, offsets, 3, spacing,
                                          within_hull=True)
    zero = int(torch.argmin(offsets.abs()))
    assert torch.isfinite(costs[:, zero]).all()                               # staying is always allowed
    outward = photometric.outside_masks(capture, moved.vertices + offsets[-1] * normals)
    assert torch.isinf(costs[outward, -1]).all() and torch.isfinite(costs[~outward, -1]).all()
    best, gain = photometric.best_offsets(costs, offsets, min_gain=0.05)
    seen = (moved.observations.counts_per_vertex() >= 6) & (gain > 0)
    assert int(seen.sum()) > 0.5 * truth.num_vertices
    assert torch.isfinite(best).all() and float(gain.max()) <= 1.0
    assert abs(float(best[seen].median()) + shift) < 0.25 * shift, float(best[seen].median())


def test_smooth_offsets_matches_a_loop_over_each_vertex_and_its_ring():
    from svflash.geometry.mesh import unique_edges
    from svflash.synth import procedural_mesh

    vertices, faces = procedural_mesh("sphere", subdivisions=2)
    faces = torch.as_tensor(faces)
    generator = torch.Generator().manual_seed(4)
    count = len(vertices)
    offset = torch.randn(count, generator=generator, dtype=torch.float64)
    weight = torch.rand(count, generator=generator, dtype=torch.float64) + 0.01
    edges = unique_edges(faces)
    ours = photometric.smooth_offsets(offset, weight, edges, rounds=2)
    ring = [set() for _ in range(count)]
    for i, j in edges.tolist():
        ring[i].add(j)
        ring[j].add(i)
    reference = offset.clone()
    for _ in range(2):
        previous = reference.clone()
        for v in range(count):
            members = [v, *ring[v]]
            reference[v] = sum(weight[m] * previous[m] for m in members) / sum(weight[m] for m in members)
    assert torch.allclose(ours, reference, atol=1e-12)
    # a well-supported offset stays, a weak outlier is pulled to its neighbours
    flat = torch.zeros(count, dtype=torch.float64)
    strong, weak = flat.clone(), flat.clone()
    strong[0], weak[0] = 1.0, 1.0
    support = torch.full((count,), 0.05, dtype=torch.float64)
    support[0] = 5.0
    assert photometric.smooth_offsets(strong, support, edges, 1)[0] > 0.9
    assert photometric.smooth_offsets(weak, torch.full((count,), 0.05, dtype=torch.float64), edges, 1)[0] < 0.3


def test_aggregate_costs_matches_a_loop_and_keeps_forbidden_candidates_forbidden():
    from svflash.geometry.mesh import unique_edges
    from svflash.synth import procedural_mesh

    vertices, faces = procedural_mesh("sphere", subdivisions=2)
    edges = unique_edges(torch.as_tensor(faces))
    count, steps = len(vertices), 7
    generator = torch.Generator().manual_seed(5)
    costs = torch.rand(count, steps, generator=generator, dtype=torch.float64)
    forbidden = torch.rand(count, steps, generator=generator) < 0.2
    costs[forbidden] = math.inf
    ours = photometric.aggregate_costs(costs, edges, rounds=2)
    ring = [set() for _ in range(count)]
    for i, j in edges.tolist():
        ring[i].add(j)
        ring[j].add(i)
    # reference: each round, every vertex's total and support become the plain mean over itself
    # and its 1-ring; the aggregated cost is total / support
    total = torch.where(forbidden, torch.zeros_like(costs), costs)
    support = (~forbidden).double()
    for _ in range(2):
        new_total, new_support = total.clone(), support.clone()
        for v in range(count):
            members = sorted(ring[v])
            degree = len(members)
            new_total[v] = (total[v] + sum(total[m] for m in members)) / (1 + degree)
            new_support[v] = (support[v] + sum(support[m] for m in members)) / (1 + degree)
        total, support = new_total, new_support
    reference = torch.where(forbidden, torch.full_like(costs, math.inf), total / support.clamp_min(1e-30))
    assert torch.equal(torch.isinf(ours), forbidden)
    assert torch.allclose(ours[~forbidden], reference[~forbidden], atol=1e-12)
    # a noisy minimum is outvoted by the neighbours' common one
    common = torch.linspace(-1, 1, steps, dtype=torch.float64).square().repeat(count, 1)
    noisy = common.clone()
    noisy[0] = 1.0
    noisy[0, 0] = 0.0
    assert int(photometric.aggregate_costs(noisy, edges, 1)[0].argmin()) == steps // 2
    assert photometric.aggregate_costs(noisy, edges, 0).equal(noisy)


def test_inward_only_never_moves_a_vertex_out_of_the_mesh(textured_sphere):
    """A sphere shrunk 1.5 mm inside the truth: the search moves it outward; with
    photometric_inward_only it may not, and every move goes into the mesh."""
    from svflash.registry import get_stage

    capture, truth = textured_sphere
    normals = truth.geometric_normals()
    shrunk = truth.replace(vertices=truth.vertices - 0.0015 * normals, normals=normals)
    shrunk = get_stage("observe", "pyrender")()(capture, shrunk)
    free_anchor, free = get_stage("geometry", "nehab")({"photometric": True}).photometric_anchor(capture, shrunk)
    inward_anchor, inward = get_stage("geometry", "nehab")(
        {"photometric": True, "photometric_inward_only": True}).photometric_anchor(capture, shrunk)
    radial = lambda anchor: ((anchor - shrunk.vertices) * normals).sum(-1)  # noqa: E731
    assert free["photometric_moved"] > 0.5 * truth.num_vertices and float(radial(free_anchor).mean()) > 5e-4
    assert float(radial(inward_anchor).max()) <= 1e-9
