"""UV rasterisation, interpolation, dilation and tangent frames, against per-texel loops and
closed forms."""
import numpy as np
import pytest
from scipy.ndimage import distance_transform_cdt

from svflash.export.bake import dilate, interpolate, rasterize_uv, tangent_space, vertex_tangents


def grid_mesh(cells: int, jitter: float = 0.0, seed: int = 0):
    """A triangulated square of ``cells``² cells in [0.05, 0.95]², vertices slightly jittered."""
    line = np.linspace(0.05, 0.95, cells + 1)
    u, v = np.meshgrid(line, line)
    uvs = np.stack([u.ravel(), v.ravel()], axis=-1)
    inner = (u.ravel() > 0.06) & (u.ravel() < 0.94) & (v.ravel() > 0.06) & (v.ravel() < 0.94)
    uvs[inner] += np.random.default_rng(seed).uniform(-jitter, jitter, size=(inner.sum(), 2))
    index = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)])
    return uvs, faces


def test_rasterize_matches_a_per_texel_loop():
    uvs, faces = grid_mesh(5, jitter=0.03)
    width, height = 37, 29
    face_map, bary_map = rasterize_uv(uvs, faces, width, height)
    for row in range(height):
        for column in range(width):
            centre = np.array([(column + 0.5) / width, (row + 0.5) / height])
            hits = []
            for f, face in enumerate(faces):
                a, b, c = uvs[face]
                matrix = np.array([b - a, c - a]).T
                beta, gamma = np.linalg.solve(matrix, centre - a)
                bary = np.array([1 - beta - gamma, beta, gamma])
                if (bary >= -1e-9).all():
                    hits.append((f, bary))
            if not hits:
                assert face_map[row, column] == -1
                continue
            assert face_map[row, column] in [f for f, _ in hits]
            expected = dict((f, b) for f, b in hits)[face_map[row, column]]
            np.testing.assert_allclose(bary_map[row, column], np.clip(expected, 0, 1), atol=1e-9)


def test_interpolation_reproduces_a_linear_field():
    uvs, faces = grid_mesh(6, jitter=0.02, seed=1)
    values = np.stack([2 * uvs[:, 0] - uvs[:, 1] + 0.5, uvs[:, 1] ** 1], axis=-1)  # linear in (u, v)
    face_map, bary_map = rasterize_uv(uvs, faces, 40, 40)
    image = interpolate(values, faces, face_map, bary_map)
    rows, columns = np.nonzero(face_map >= 0)
    u, v = (columns + 0.5) / 40, (rows + 0.5) / 40
    np.testing.assert_allclose(image[rows, columns, 0], 2 * u - v + 0.5, atol=1e-12)
    np.testing.assert_allclose(image[rows, columns, 1], v, atol=1e-12)
    assert np.all(image[face_map < 0] == 0)


def test_dilation_fills_rings_with_neighbour_means():
    covered = np.zeros((20, 20), bool)
    covered[8:12, 5:9] = True
    image = np.where(covered[..., None], 3.0, 0.0)
    filled = dilate(image, covered, 3)
    rings = distance_transform_cdt(~covered, metric="chessboard")
    np.testing.assert_allclose(filled[rings <= 3], 3.0)  # the mean of equal neighbours
    assert np.all(filled[rings > 3] == 0)
    # one ring of a ramp: a texel takes the mean of its covered 8-neighbours
    ramp = np.where(covered[..., None], np.arange(20.0)[None, :, None], 0.0)
    one = dilate(ramp, covered, 1)
    assert one[7, 5, 0] == pytest.approx(np.mean([5.0, 6.0]))  # above the top-left corner: (8,5), (8,6)
    assert one[7, 4, 0] == pytest.approx(5.0)                    # diagonal: only (8,5)


@pytest.mark.parametrize("mirror", [False, True])
def test_tangents_of_a_plane_follow_the_uv_directions(mirror):
    """A plane z = 0 seen from +z with u = x, v = -y (image up = +y): t = +x, bitangent
    cross(n, t)·w = +y = image up; mirroring u flips t and w."""
    uvs, faces = grid_mesh(3)
    vertices = np.stack([uvs[:, 0], -uvs[:, 1], np.zeros(len(uvs))], axis=-1)
    if mirror:
        uvs = np.stack([1 - uvs[:, 0], uvs[:, 1]], axis=-1)
    normals = np.tile([0.0, 0.0, 1.0], (len(uvs), 1))
    tangents = vertex_tangents(vertices, faces, uvs, normals)
    np.testing.assert_allclose(tangents[:, :3], np.tile([-1.0 if mirror else 1.0, 0, 0], (len(uvs), 1)), atol=1e-12)
    bitangent = np.cross(normals, tangents[:, :3]) * tangents[:, 3:]
    np.testing.assert_allclose(bitangent, np.tile([0.0, 1.0, 0.0], (len(uvs), 1)), atol=1e-12)


def test_tangent_space_inverts_the_renderers_frame():
    generator = np.random.default_rng(2)
    normal = generator.normal(size=(50, 3))
    tangent = np.cross(normal, generator.normal(size=(50, 3))) + 0.1 * generator.normal(size=(50, 3))
    bitangent = np.cross(normal, tangent) + 0.1 * generator.normal(size=(50, 3))
    unit = [v / np.linalg.norm(v, axis=-1, keepdims=True) for v in (tangent, bitangent, normal)]
    shading = unit[2] + 0.3 * generator.normal(size=(50, 3))
    shading /= np.linalg.norm(shading, axis=-1, keepdims=True)
    local = tangent_space(shading, normal, tangent, bitangent)
    rebuilt = local[:, :1] * unit[0] + local[:, 1:2] * unit[1] + local[:, 2:] * unit[2]
    rebuilt /= np.linalg.norm(rebuilt, axis=-1, keepdims=True)
    facing = local[:, 2] > 1e-3
    np.testing.assert_allclose(rebuilt[facing], shading[facing], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(local, axis=-1), 1.0)


def test_atlas_does_not_depend_on_the_mesh_scale():
    """xatlas's charts depend on absolute sizes: a 5 mm sphere in metres used to get no atlas at
    all (and a 9 cm object of 40k vertices 3,800 charts covering 2.5% of the texture). The atlas
    of a mesh does not depend on its units now."""
    import trimesh

    from svflash.export.atlas import build_atlas
    from svflash.export.bake import rasterize_uv

    sphere = trimesh.creation.icosphere(subdivisions=4)
    coverage = {}
    for radius in (1.0, 0.005):
        atlas = build_atlas(np.asarray(sphere.vertices) * radius + 0.3, np.asarray(sphere.faces), 256)
        assert np.isfinite(atlas.uvs).all() and atlas.uvs.min() >= 0 and atlas.uvs.max() <= 1
        np.testing.assert_allclose(atlas.vertices, np.asarray(sphere.vertices)[atlas.source] * radius + 0.3)
        face_map, _ = rasterize_uv(atlas.uvs, atlas.faces, 256, 256)
        coverage[radius] = (face_map >= 0).mean()
    assert coverage[0.005] == pytest.approx(coverage[1.0], abs=0.02)
    assert coverage[0.005] > 0.4
