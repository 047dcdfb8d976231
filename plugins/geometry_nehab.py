"""``geometry=nehab``: vertex positions refined towards the shading normals (Nehab et al. 2005).

Nehab, Rusinkiewicz, Davis, Ramamoorthi, "Efficiently combining positions and normals for
precise 3D geometry", SIGGRAPH 2005: keep the mesh's connectivity and find new positions X
that stay close to the measured positions P while every tangent vector of the surface is
perpendicular to the target normal. On a general triangle mesh the tangent vectors are the
mesh edges (i, j), each counted once, and the edge's target normal is
n_ij = normalise(N_i + N_j). The objective, with both terms normalised to be
dimensionless means,

    E(X) = lam / P * sum_p |X_p - P_p|^2 / h^2
         + (1 - lam) / E * sum_(i,j) ((X_j - X_i) . n_ij / l_ij)^2

is one sparse linear least-squares problem over the 3P unknowns:

* ``h`` is the mean edge length of the input mesh: displacements are measured in edge
  lengths, so ``lam`` means the same on a coarse and a fine mesh of the same shape and in
  any scene units (``X -> sX`` leaves the minimiser's shape unchanged).
* ``l_ij`` is the edge's current length (of P in the first pass, clamped to at least
  0.1 h), so an edge's residual is the cosine between the unit edge and the target
  normal, i.e. roughly the angle between the surface and the normals in radians.
* Both sums are means (over P vertices and over E edges), so ``lam`` is the share of the
  position term regardless of the mesh's size or valence.

With ``iterations > 1`` the problem is re-linearised: the lengths ``l_ij`` are taken from
the previous solution and the problem is solved again (the anchor stays P). The normal
equations for the displacement d = X - P (3P unknowns; G is the E x 3P matrix whose row
(i, j) holds n_ij at X_j's columns and -n_ij at X_i's, W = diag(1 / l_ij^2), c = G vec(P)),

    (lam / (P h^2) I + (1 - lam) / E G^T W G) d = -(1 - lam) / E G^T W c,

are symmetric positive definite; they are solved with SuperLU (``scipy.sparse.linalg.spsolve``,
COLAMD ordering, ``solver="direct"``: about 1-2 s for 10k vertices) or Jacobi-preconditioned
conjugate gradients (``solver="cg"``: for large meshes; it needs more steps as ``lam``
shrinks). A per-vertex clamp (``max_displacement``, in mean edge lengths) guards against bad
normals.

As the paper notes, positions fix the low spatial frequencies and normals the high ones:
a small ``lam`` lets the normals bend the surface over long distances, ``lam`` near 1
keeps the positions.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass

import numpy as np
import torch

from svflash.config import choices, switch, value_range
from svflash.registry import register
from svflash.stage import Stage
from svflash.types import Capture, State
from svflash_plugins.silhouette_options import SilhouetteCover, cover_rounds_option, cover_step_option

__all__ = [
    "MIN_EDGE_FRACTION",
    "NehabGeometry",
    "edge_normals",
    "mesh_edges",
    "motion_basis",
    "nehab_positions",
    "nehab_solve",
    "vertex_normals",
]

MIN_EDGE_FRACTION = 0.1  # edge lengths l_ij are clamped to at least this x h
# lam: on two Mitsuba captures (benchmarks/geometry.py's sphere with 0.5 mm relief, and a bumpy
# sphere) both the held-out PSNR and the distance to the truth were better at 0.03 than at 0.1
DEFAULT_POSITION_WEIGHT = 0.03


def _numpy(array, dtype=np.float64) -> np.ndarray:
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu().numpy()
    return np.asarray(array, dtype=dtype)


def _unit(vectors: np.ndarray) -> np.ndarray:
    """Unit vectors along ``vectors`` (..., 3); zero vectors stay zero."""
    norms = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return np.divide(vectors, norms, out=np.zeros_like(vectors), where=norms > 1e-12)


def mesh_edges(faces) -> np.ndarray:
    """``(E, 2)`` the undirected edges, each once (``svflash.geometry.mesh.unique_edges``)."""
    from svflash.geometry.mesh import unique_edges

    return unique_edges(torch.as_tensor(_numpy(faces, np.int64).reshape(-1, 3))).numpy()


def edge_normals(edges: np.ndarray, target_normals: np.ndarray) -> np.ndarray:
    """``(E, 3)`` n_ij = normalise(N_i + N_j) of unit target normals (zero where they cancel)."""
    normals = _unit(_numpy(target_normals))
    return _unit(normals[edges[:, 0]] + normals[edges[:, 1]])


def vertex_normals(vertices, faces) -> np.ndarray:
    """``(P, 3)`` area-weighted unit vertex normals, zero for vertices in no face
    (``svflash.geometry.mesh.vertex_normals``)."""
    from svflash.geometry.mesh import vertex_normals as mesh_vertex_normals

    return mesh_vertex_normals(torch.as_tensor(_numpy(vertices)),
                               torch.as_tensor(_numpy(faces, np.int64).reshape(-1, 3))).numpy()


def motion_basis(directions: np.ndarray):
    """``(3P, P)`` sparse U with vec(d) = U t: vertex p moves by t_p along ``directions[p]``."""
    import scipy.sparse as sp

    count = len(directions)
    rows = (3 * np.arange(count)[:, None] + np.arange(3)).ravel()
    return sp.csr_matrix((directions.ravel(), (rows, np.repeat(np.arange(count), 3))), shape=(3 * count, count))


def _normal_equations(anchor: np.ndarray, current: np.ndarray, edges: np.ndarray, normals_e: np.ndarray,
                      position_weight: float, scale: float):
    """The SPD system ``M d = rhs`` for the displacement d = X - P (all rows multiplied by h)."""
    import scipy.sparse as sp

    count, num_edges = len(anchor), len(edges)
    lengths = np.maximum(np.linalg.norm(current[edges[:, 1]] - current[edges[:, 0]], axis=1),
                         MIN_EDGE_FRACTION * scale)
    edge_weight = (1.0 - position_weight) / num_edges * (scale / lengths) ** 2      # (E,), squared row scales
    # G: (E, 3P), row e = n_e at the columns of j, -n_e at those of i
    rows = np.repeat(np.arange(num_edges), 6)
    columns = np.concatenate([3 * edges[:, 1:2] + np.arange(3), 3 * edges[:, 0:1] + np.arange(3)], axis=1).ravel()
    values = np.concatenate([normals_e, -normals_e], axis=1).ravel()
    gradient = sp.csr_matrix((values, (rows, columns)), shape=(num_edges, 3 * count))
    offsets = np.einsum("ij,ij->i", anchor[edges[:, 1]] - anchor[edges[:, 0]], normals_e)   # c = G vec(P)
    weighted = sp.diags(edge_weight) @ gradient
    system = (gradient.T @ weighted + sp.identity(3 * count, format="csr") * (position_weight / count)).tocsc()
    rhs = -(weighted.T @ offsets)
    return system, rhs, edge_weight, gradient, offsets


def _reduce(system, rhs, basis, position_weight: float):
    """The normal equations restricted to vec(d) = U t (``basis`` None: unchanged). A vertex
    without a direction (in no face) keeps t_p = 0 through the position term's diagonal."""
    import scipy.sparse as sp

    if basis is None:
        return system, rhs
    count = basis.shape[1]
    idle = 1.0 - np.asarray(basis.multiply(basis).sum(axis=0)).ravel()
    reduced = basis.T @ system @ basis + sp.diags(np.clip(idle, 0.0, 1.0) * (position_weight / count))
    return reduced.tocsc(), basis.T @ rhs


def _solve(system, rhs, solver: str, start: np.ndarray, tolerance: float) -> tuple[np.ndarray, int]:
    import scipy.sparse.linalg as spla

    if solver == "direct":
        return spla.spsolve(system, rhs, permc_spec="COLAMD"), 1
    if solver != "cg":
        raise ValueError(f"solver={solver!r}; choose direct or cg")
    diagonal = system.diagonal()
    preconditioner = spla.LinearOperator(system.shape, matvec=lambda v: v / diagonal, dtype=np.float64)
    steps = [0]

    def count(_):
        steps[0] += 1

    tol_key = "rtol" if "rtol" in inspect.signature(spla.cg).parameters else "tol"
    solution, status = spla.cg(system.tocsr(), rhs, x0=start, M=preconditioner, maxiter=20 * system.shape[0],
                               callback=count, **{tol_key: tolerance})
    if status != 0:
        raise RuntimeError(f"nehab: conjugate gradients did not converge ({status} iterations)")
    return solution, steps[0]


def _edge_cosine_rms(positions: np.ndarray, edges: np.ndarray, normals_e: np.ndarray) -> float:
    if not len(edges):
        return 0.0
    cosines = np.einsum("ij,ij->i", _unit(positions[edges[:, 1]] - positions[edges[:, 0]]), normals_e)
    return float(np.sqrt(np.mean(cosines ** 2)))


def nehab_solve(vertices, faces, target_normals, position_weight: float = DEFAULT_POSITION_WEIGHT, iterations: int = 2,
                max_displacement: float | None = None, solver: str = "direct",
                motion: str = "free", tolerance: float = 1e-10) -> tuple[np.ndarray, dict]:
    """New positions ``(P, 3)`` (float64 numpy) and facts about the solve.

    Args:
        vertices: ``(P, 3)`` the measured positions P (also the anchor of every pass).
        faces: ``(F, 3)`` triangles; the connectivity is kept.
        target_normals: ``(P, 3)`` the normals the surface should follow (normalised here).
        position_weight: lam in (0, 1]: share of the position term (see the module docstring).
        iterations: linear solves; each after the first re-linearises the edge lengths.
        max_displacement: clamp of each vertex's displacement from P, in mean edge lengths
            (None: no clamp).
        solver: ``"direct"`` (SuperLU) or ``"cg"`` (Jacobi-preconditioned CG to ``tolerance``).
        motion: ``"free"``: 3P unknowns, each vertex moves in 3D; ``"normal"``: P unknowns,
            each vertex moves only along the input mesh's area-weighted vertex normal (the
            mesh analogue of Nehab's depth-only unknowns along the camera rays; no
            tangential drift, so per-vertex fields stay where they were on the surface).
    Returns:
        ``(positions, info)``; info holds ``mean_edge_length``, ``mean_displacement``,
        ``max_displacement`` (scene units), ``solver_iterations`` (CG steps, or one per direct
        solve), ``linear_solves``, ``clamped`` (vertices), ``objective`` (E(X) of the last
        linearisation), ``edge_cosine_rms_before`` / ``_after`` (RMS cosine between the unit
        edges and n_ij) and ``edges``.
    """
    anchor = _numpy(vertices)
    if anchor.ndim != 2 or anchor.shape[1] != 3:
        raise ValueError(f"vertices must have shape (P, 3), got {anchor.shape}")
    normals = _numpy(target_normals)
    if normals.shape != anchor.shape:
        raise ValueError(f"target_normals must have shape {anchor.shape}, got {normals.shape}")
    if not 0.0 < position_weight <= 1.0:
        raise ValueError(f"position_weight must be in (0, 1], got {position_weight}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if motion not in ("free", "normal"):
        raise ValueError(f"motion={motion!r}; choose free or normal")
    if solver not in ("direct", "cg"):
        raise ValueError(f"solver={solver!r}; choose direct or cg")
    edges = mesh_edges(faces)
    if len(edges) and (int(edges.min()) < 0 or int(edges.max()) >= len(anchor)):
        raise ValueError("faces index vertices outside the vertex array")
    normals_e = edge_normals(edges, normals)
    scale = float(np.linalg.norm(anchor[edges[:, 1]] - anchor[edges[:, 0]], axis=1).mean()) if len(edges) else 0.0
    info = {"unknowns": 3 * len(anchor) if motion == "free" else len(anchor), "edges": len(edges),
            "mean_edge_length": scale, "linear_solves": 0, "solver_iterations": 0, "clamped": 0, "objective": 0.0,
            "edge_cosine_rms_before": _edge_cosine_rms(anchor, edges, normals_e)}
    positions = anchor.copy()
    if not len(edges) or scale <= 0.0:
        info.update(mean_displacement=0.0, max_displacement=0.0, edge_cosine_rms_after=info["edge_cosine_rms_before"])
        return positions, info
    basis = motion_basis(vertex_normals(anchor, faces)) if motion == "normal" else None
    unknowns = np.zeros(3 * len(anchor) if basis is None else len(anchor))
    displacement = np.zeros_like(anchor)
    for _ in range(iterations):
        system, rhs, edge_weight, gradient, offsets = _normal_equations(
            anchor, positions, edges, normals_e, position_weight, scale)
        system, rhs = _reduce(system, rhs, basis, position_weight)
        unknowns, steps = _solve(system, rhs, solver, unknowns, tolerance)
        info["linear_solves"] += 1
        info["solver_iterations"] += int(steps)
        full = unknowns if basis is None else basis @ unknowns
        displacement = np.asarray(full, dtype=np.float64).reshape(-1, 3)
        residual = gradient @ displacement.ravel() + offsets
        info["objective"] = float(position_weight / len(anchor) * np.sum(displacement ** 2) / scale ** 2
                                  + np.sum(edge_weight * residual ** 2) / scale ** 2)
        if max_displacement is not None:
            limit = max_displacement * scale
            length = np.linalg.norm(displacement, axis=1)
            over = length > limit
            if over.any():
                displacement[over] *= (limit / length[over])[:, None]
            info["clamped"] = int(over.sum())
        positions = anchor + displacement
    moved = np.linalg.norm(displacement, axis=1)
    info.update(mean_displacement=float(moved.mean()), max_displacement=float(moved.max()),
                edge_cosine_rms_after=_edge_cosine_rms(positions, edges, normals_e))
    return positions, info


def nehab_positions(vertices, faces, target_normals, position_weight: float = DEFAULT_POSITION_WEIGHT,
                    iterations: int = 2,
                    max_displacement: float | None = None, solver: str = "direct",
                    motion: str = "free") -> np.ndarray:
    """``(P, 3)`` positions combining ``vertices`` and ``target_normals`` (see ``nehab_solve``)."""
    return nehab_solve(vertices, faces, target_normals, position_weight, iterations, max_displacement, solver,
                       motion)[0]


def _ring_rounds(default: int, help: str):
    """An option counting rounds (0 to 20) of a 1-ring mean over the mesh's edges (the photometric
    search's ``aggregate_costs`` and ``smooth_offsets``); 0 turns the mean off."""
    return value_range(default, 0, 20, help=help)


@register("geometry", "nehab")
class NehabGeometry(SilhouetteCover, Stage):
    """Vertices moved to follow the shading normals (Nehab et al. 2005): one sparse least squares, same faces."""

    @dataclass
    class Config:
        position_weight: float = value_range(DEFAULT_POSITION_WEIGHT, 1e-6, 1.0,
                                             help="lam: share of the position term (displacements in mean edge "
                                                  "lengths vs edge-normal cosines, both as means)")
        iterations: int = value_range(2, 1, 10, help="linear solves; each after the first re-linearises edge lengths")
        max_displacement: float = value_range(3.0, 0.0, 1000.0,
                                              help="clamp of each vertex's move, in mean edge lengths")
        solver: str = choices("direct", "cg", help="SuperLU on the normal equations, or preconditioned CG")
        motion: str = choices("free", "normal", help="free: 3 unknowns per vertex; normal: move only along "
                                                     "the vertex normal (no tangential drift)")
        silhouettes: bool = switch(False, help="then a uniform offset along the normals matching the masks' "
                                   "areas (with the sub-pixel hull it no longer helps with exact poses, and hurts "
                                   "with SfM poses: benchmarks/geometry.py --silhouettes true)")
        cover_rounds: int = cover_rounds_option(8)
        cover_step: float = cover_step_option()
        photometric: bool = switch(True, help="first move the positions along the normals to where the photos "
                                   "agree (svflash.geometry.photometric), then combine them with the normals")
        photometric_range: float = value_range(3.0, 0.0, 100.0, help="coarsest search, +- this many mean edge "
                                               "lengths along the normal")
        photometric_levels: int = value_range(3, 1, 8, help="coarse-to-fine levels, each a third of the last")
        photometric_steps: int = value_range(5, 3, 64, help="candidate positions per level (odd)")
        photometric_photos: int = value_range(12, 0, 1000, help="photos compared per vertex, those of largest row "
                                              "weight (0: all)")
        photometric_min_gain: float = value_range(0.05, 0.0, 1.0, help="a vertex moves only where its photo "
                                                  "inconsistency falls by more than this fraction")
        photometric_patch: int = value_range(3, 1, 9, help="points per side of the patch compared across photos")
        photometric_min_offset: float = value_range(1.5, 0.0, 100.0, help="moves shorter than this many pixel "
                                                    "footprints are not made (the search is biased at the scale of a "
                                                    "pixel; the normals refine below it)")
        photometric_max_specular: float = value_range(0.5, 0.0, 1.0, help="photos whose predicted radiance at "
                                                      "the vertex is more than this share specular are not compared "
                                                      "(a highlight moves with the normal, not the point)")
        photometric_compare: str = choices("model", "patch", help="model: each photo's samples over the model's "
                                           "prediction (svflash.geometry.photometric); patch: over the patch's own "
                                           "mean (shading errors cancel; texture must line up; it lost on both "
                                           "geometry "
                                           "benchmarks: distance ratio 1.65 against 0.33 on the bunny, 34.9 against "
                                           "1.86 on the relief sphere)")
        photometric_within_hull: bool = switch(True, help="no candidate outside the masks' visual hull (the object "
                                               "lies inside every silhouette cone; off where the masks are not "
                                               "trusted)")
        photometric_hull_margin: float = value_range(0.0, 0.0, 8.0, help="pixels the masks are grown by for "
                                                     "photometric_within_hull (0: the masks' own edge, half way "
                                                     "between their last pixel's centre and the next one's; 0.5: "
                                                     "the next one's centre, the most the true outline can lie "
                                                     "out: better on concave objects, worse on a convex one "
                                                     "whose hull is already right, README)")
        photometric_keep_silhouettes: bool = switch(True, help="vertices whose move uncovered mask pixels go back "
                                                    "(a move into a concavity keeps the silhouettes; one that pulls "
                                                    "in a contour does not: "
                                                    "svflash.geometry.silhouette.restore_lost_coverage)")
        photometric_inward_only: bool = switch(False, help="only moves into the current mesh (the hull is an outer "
                                               "bound)")
        photometric_aggregate: int = _ring_rounds(6, "rounds of a 1-ring mean of the cost curves before each "
                                                    "vertex's best offset is chosen (0 = each vertex alone)")
        photometric_smooth: int = _ring_rounds(3, "rounds of a gain-weighted 1-ring mean of the offsets after each "
                                                 "search level (0: each vertex on its own)")

    # the connectivity is fixed, so faces, normals and weights carry over unchanged; the
    # observations belong to the old positions and are dropped (the next observe remakes them)
    outputs = ("vertices", "observations", "info")

    def patch_scale(self, level: int) -> float:
        """Patch spacing at a search level in pixel footprints: with ``compare=patch`` a coarser
        level compares a wider patch (3x per level, like the candidates' steps), so that its
        candidates, a few pixels apart, fall within the textures' reach; 1 with ``model``."""
        if self.cfg.photometric_compare != "patch":
            return 1.0
        return float(3 ** (self.cfg.photometric_levels - 1 - level))

    def photometric_anchor(self, capture: Capture, state: State) -> tuple[torch.Tensor, dict]:
        """``(P, 3)`` positions moved along the geometric normals to where the photos agree with the
        model (coarse to fine), and facts for the log; the state's own vertices where that fails."""
        from svflash.brdf import BrdfModel
        from svflash.geometry.mesh import mean_edge_length, unique_edges
        from svflash.geometry.photometric import (
            aggregate_costs,
            best_offsets,
            candidate_costs,
            compared_rows,
            smooth_offsets,
        )
        from svflash.geometry.silhouette import informative_masks, restore_lost_coverage
        from svflash.reflectance import reflectance_rows

        cfg = self.cfg
        if state.observations is None or state.basis is None or state.weights is None or cfg.photometric_range <= 0:
            return state.vertices, {"photometric_moved": 0}
        normals = state.geometric_normals()
        options = BrdfModel.of(state)
        rows = reflectance_rows(state.observations, state.shading_normals(), options)
        focal = float(capture.cameras.intrinsics[:, 0, 0].mean())
        depth = float((capture.cameras.centres.mean(0) - state.vertices.mean(0)).norm())
        spacing = depth / focal
        edge = mean_edge_length(state.vertices, state.faces)
        offset = torch.zeros(state.num_vertices, dtype=state.dtype, device=state.device)
        gain = torch.zeros_like(offset)
        masks_informative = informative_masks(capture.masks)
        within_hull = cfg.photometric_within_hull and masks_informative
        edges = unique_edges(state.faces) if cfg.photometric_smooth or cfg.photometric_aggregate else None
        compared = compared_rows(state.observations, state.num_vertices, state.shading_normals(), state.basis,
                                 state.weights, rows.weight, options.brdf_kwargs(), cfg.photometric_photos,
                                 cfg.photometric_max_specular)                     # the same for every level
        for level in range(cfg.photometric_levels):
            reach = cfg.photometric_range * edge / 3 ** level
            candidates = torch.linspace(-reach, reach, cfg.photometric_steps | 1, dtype=state.dtype,
                                        device=state.device)
            costs = candidate_costs(capture, compared, state.vertices + offset.unsqueeze(-1) * normals, normals,
                                    candidates, cfg.photometric_patch, spacing * self.patch_scale(level),
                                    within_hull, cfg.photometric_compare, cfg.photometric_hull_margin)
            if cfg.photometric_inward_only:
                outward = (offset.unsqueeze(-1) + candidates.unsqueeze(0)) > 1e-12 * edge
                costs = costs.masked_fill(outward, float("inf"))
            if cfg.photometric_aggregate:
                costs = aggregate_costs(costs, edges, cfg.photometric_aggregate)
            step, level_gain = best_offsets(costs, candidates, cfg.photometric_min_gain if level == 0 else 0.0)
            moving = (gain > 0) | (level_gain > 0) if level else level_gain > 0
            offset = torch.where(moving, offset + step, offset)
            gain = torch.where(moving, torch.maximum(gain, level_gain), gain)
            if cfg.photometric_smooth:
                support = torch.where(gain > 0, gain, torch.full_like(gain, max(cfg.photometric_min_gain, 1e-3)))
                offset = smooth_offsets(offset, support, edges, cfg.photometric_smooth)
        offset = torch.where(offset.abs() < cfg.photometric_min_offset * spacing, torch.zeros_like(offset), offset)
        moved = (gain > 0) & (offset != 0)
        positions = state.vertices + offset.unsqueeze(-1) * normals
        coverage = {}
        if cfg.photometric_keep_silhouettes and masks_informative and bool((offset != 0).any()):
            positions, coverage = restore_lost_coverage(state.vertices, positions, state.faces, capture.masks,
                                                        capture.cameras.intrinsics, capture.cameras.world_to_camera)
            offset = torch.where((positions != state.vertices).any(-1), offset, torch.zeros_like(offset))
            moved &= offset != 0
            coverage = {f"photometric_{key}": value for key, value in coverage.items()}
        facts = {"photometric_moved": int(moved.sum()), "photometric_pixel": spacing,
                 "photometric_mean_offset": float(offset[moved].abs().mean()) if moved.any() else 0.0,
                 "photometric_mean_gain": float(gain[moved].mean()) if moved.any() else 0.0, **coverage}
        return positions, facts

    def __call__(self, capture: Capture, state: State) -> State:
        anchor, photometric = self.photometric_anchor(capture, state) if self.cfg.photometric else \
            (state.vertices, {})
        positions, facts = nehab_solve(anchor, state.faces, state.shading_normals(),
                                       self.cfg.position_weight, self.cfg.iterations, self.cfg.max_displacement,
                                       self.cfg.solver, self.cfg.motion)
        from svflash.geometry.silhouette import silhouette_step

        vertices = torch.as_tensor(positions, dtype=state.dtype, device=state.device)
        vertices, silhouette = silhouette_step(vertices, state.faces, capture, self.cfg.silhouettes)
        info = {**{f"nehab_{key}": value for key, value in facts.items()}, **silhouette, **photometric}
        return state.replace(vertices=vertices, observations=None, info=info)
