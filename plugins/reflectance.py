"""The reflectance stages: ``brdf=basis``, ``brdf=free_diffuse``, ``weights=qp``, ``normals=lsq``
(METHOD.md steps 1-4)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar, Tuple

import torch
from torch import Tensor

from svflash.brdf import BrdfModel
from svflash.config import choices, switch, value_range
from svflash.geometry.mesh import fill_unobserved
from svflash.reflectance import (
    fit_basis,
    fit_diffuse_shape,
    fit_normals,
    fit_weights,
    kmeans_weights,
    median_brightness_colours,
    reflectance_rows,
    unit_diffuse_bases,
)
from svflash.registry import register
from svflash.stage import Stage
from svflash.types import Capture, State


@dataclass
class RowWeighting:
    """Config keys shared by the reflectance stages: how observation rows are weighted."""
    row_weighting: str = choices("cos_sin", "cos", "uniform", help="row weights v cos(theta_i) sin(theta_h)")
    min_sin_half: float = value_range(0.0, 0.0, 1.0, help="floor of sin(theta_h) in the row weights")


class ReflectanceStage(Stage):
    """A stage that fits to the state's observations (``brdf=basis``, ``brdf=free_diffuse``,
    ``weights=qp``, ``normals=lsq``), their rows weighted as its Config's ``RowWeighting`` keys say.

    ``needs``: the ``State`` fields besides the observations that it reads, and the error that
    ``check_inputs`` raises (a ``UserError``) when one of them is None."""
    needs: ClassVar[Tuple[Tuple[str, ...], str]] = ((), "")

    def check_inputs(self, state: State) -> None:
        """Raise a ``UserError`` unless ``state`` has observations and the fields ``needs`` names."""
        from svflash.errors import UserError

        if state.observations is None or len(state.observations) == 0:
            raise UserError(f"{self.kind}={self.name} needs observations: run an observe stage before it "
                            "(pipeline.stages must list observe first)")
        fields, message = self.needs
        if any(getattr(state, name) is None for name in fields):
            raise UserError(message)

    def rows(self, state: State, model: BrdfModel):
        """The rows of the state's observations under ``model`` (``reflectance_rows``), weighted
        as the config's ``row_weighting`` and ``min_sin_half`` say."""
        return reflectance_rows(state.observations, state.shading_normals(), model, self.cfg.row_weighting,
                                self.cfg.min_sin_half)


@register("brdf", "basis")
class BasisBrdf(ReflectanceStage):
    """Basis BRDFs (tabulated-NDF Cook-Torrance) by a per-channel QP over all observations."""

    @dataclass
    class Config(RowWeighting):
        num_basis: int = value_range(9, 1, 64, help="number of basis BRDFs B (the sweep key)")
        num_bins: int = value_range(90, 8, 512, help="NDF bins M over theta_h (square-root mapping)")
        cutoff_degrees: float = value_range(60.0, 10.0, 89.0, help="D = 0 above this half-angle")
        fresnel: str = choices("constant", "schlick", help="constant F (the paper's) or Schlick with `ior`")
        ior: float = value_range(1.5, 1.0, 5.0, help="index of refraction for fresnel=schlick")
        seed: int = field(default=0, metadata={"help": "random seed of the basis initialisation"})
        tol: float = value_range(1e-9, 1e-14, 1e-2, help="solver tolerance (relative KKT residual)")
        ridge: float = value_range(1e-8, 0.0, 1e-2, help="minimum-norm tie-break for unobserved NDF bins")

    outputs = ("basis", "weights", "brdf_model", "info")

    def model(self) -> BrdfModel:
        return BrdfModel(num_bins=self.cfg.num_bins, cutoff_degrees=self.cfg.cutoff_degrees, fresnel=self.cfg.fresnel,
                         ior=self.cfg.ior)

    def __call__(self, capture: Capture, state: State) -> State:
        self.check_inputs(state)
        observations = state.observations
        rows = self.rows(state, self.model())
        weights = state.weights
        info = {}
        if weights is None or weights.shape[1] != self.cfg.num_basis:
            colours, has = median_brightness_colours(observations.vertex, rows.target, rows.weight,
                                                     state.num_vertices)
            weights = kmeans_weights(colours, has, self.cfg.num_basis, self.cfg.seed)
            info["weights_initialised_by_kmeans"] = True
        initial = state.basis if state.basis is not None and state.basis.shape[0] == self.cfg.num_basis \
            and state.basis.shape[2] == self.cfg.num_bins + 1 else None
        basis, result = fit_basis(rows, observations.vertex, weights, self.model(), initial, tol=self.cfg.tol,
                                  ridge=self.cfg.ridge)
        summary = result.summary()
        info.update(basis_iterations=summary["max_iterations"], basis_residual=summary["max_residual"],
                    basis_converged=summary["converged"] == summary["problems"])
        return state.replace(basis=basis.to(state.dtype), weights=weights.to(state.dtype),
                             brdf_model=self.model().as_dict(), info=info)


PROXIMAL = 0.01   # trust region of the lobe refits (svflash.reflectance.fit_basis)


@register("brdf", "free_diffuse")
class FreeDiffuseBrdf(ReflectanceStage):
    """Colour apart from gloss: a free diffuse albedo per vertex plus a blend of specular
    lobes (tabulated-NDF Cook-Torrance bases without a diffuse term).

    Stored in the paper's form: ``num_basis`` specular bases (ρd = 0), then three fixed unit
    diffuse bases (one per channel, ``unit_diffuse_bases``) whose weights are the vertex's
    albedo (``brdf_model["diffuse_bases"] = 3``). The lobe weights lie on the simplex as in
    the paper, the albedo is only non-negative, so a vertex's colour no longer picks its
    gloss: textured colour under one coat takes one lobe. The first call starts from the
    paper's coupled solution (``brdf=basis``: K-means in CIELAB, one QP per channel) and keeps
    its lobes, its weights, and each vertex's blend of its diffuse colours as the albedo;
    later calls fit the lobes given the weights (the albedo's part of each observation
    subtracted). With ``retro=true`` each call then fits the diffuse term's angular shape (the
    backscatter of rough dielectrics, brighter toward grazing angles with a co-located
    flash, which a Lambertian term cannot follow; ``svflash.reflectance.fit_diffuse_shape``;
    off by default: it lost on the dev scenes). ``weights=qp`` fits the weights
    (``weights.prior_strength`` > 0: lobe weights the observations leave open follow those of
    vertices of similar albedo; 0 by default).
    """

    @dataclass
    class Config(BasisBrdf.Config):
        retro: bool = switch(False, help="fit the diffuse term's angular shape (Disney-like backscatter; false: "
                             "Lambertian; on the torus_coat dev scene from the true mesh it cost 0.2 dB held out, "
                             "0.4 dB lit)")

    outputs = BasisBrdf.outputs

    def model(self, retro=(0.0, 0.0), diffuse_bases: int = 3) -> BrdfModel:
        return dataclasses.replace(BasisBrdf.model(self), diffuse_bases=diffuse_bases, retro=tuple(retro))

    def __call__(self, capture: Capture, state: State) -> State:
        self.check_inputs(state)
        observations = state.observations
        channels = observations.radiance.shape[1]
        size = self.cfg.num_basis + channels
        recorded = BrdfModel.of(state) if state.basis is not None else BrdfModel()
        reuse = state.weights is not None and state.weights.shape[1] == size and state.basis is not None and \
            state.basis.shape[2] == self.cfg.num_bins + 1 and recorded.diffuse_bases == channels
        retro = recorded.retro if reuse else (0.0, 0.0)
        if not reuse:
            coupled = BasisBrdf(BasisBrdf.Config(**{f.name: getattr(self.cfg, f.name)
                                                    for f in dataclasses.fields(BasisBrdf.Config)}))
            coupled = coupled(capture, state.replace(weights=None, basis=None, brdf_model={}))
            lobes = coupled.basis.clone()
            lobes[:, :, 0] = 0.0
            albedo = coupled.weights @ coupled.basis[:, :, 0]                      # (P, C)
            fixed = unit_diffuse_bases(channels, self.cfg.num_bins, lobes.dtype, lobes.device)
            basis, weights = torch.cat([lobes, fixed]), torch.cat([coupled.weights, albedo], -1)
            info = {**coupled.info, "initialised_from_coupled": True}
        else:
            model = self.model(retro)
            rows = self.rows(state, model)
            weights = state.weights
            basis, result = fit_basis(rows, observations.vertex, weights.to(rows.target), model, state.basis,
                                      tol=self.cfg.tol, ridge=self.cfg.ridge, fixed=state.basis[-channels:],
                                      fitted_diffuse=False, proximal=PROXIMAL)
            summary = result.summary()
            info = dict(basis_iterations=summary["max_iterations"], basis_residual=summary["max_residual"],
                        basis_converged=summary["converged"] == summary["problems"])
        if self.cfg.retro:
            retro = fit_diffuse_shape(observations, state.shading_normals(), basis.to(state.dtype),
                                      weights.to(state.dtype), self.model(), self.cfg.row_weighting,
                                      self.cfg.min_sin_half)
            info.update(retro_a=retro[0], retro_b=retro[1])
        return state.replace(basis=basis.to(state.dtype), weights=weights.to(state.dtype),
                             brdf_model=self.model(retro, channels).as_dict(), info=info)


def fill_weights(result, state: State) -> Tensor:
    """The solver's weights with the vertices it had no data for (``result.no_data``) filled
    from their observed neighbours on the mesh (``fill_unobserved``)."""
    solution = result.solution.to(state.dtype)
    if result.no_data is None or not bool(result.no_data.any()):
        return solution
    return fill_unobserved(solution, ~result.no_data.to(solution.device), state.faces)


@register("weights", "qp")
class QpWeights(ReflectanceStage):
    """Per-vertex blending weights on the simplex by a batched QP (one weight per basis)."""
    needs = ("basis",), "weights=qp needs basis BRDFs: put brdf (e.g. brdf=basis) before weights in pipeline.stages"

    @dataclass
    class Config(RowWeighting):
        solver: str = choices("active_set", "fista",
                              help="active_set: exact batched active-set method (FISTA finishes any problem it "
                                   "leaves); fista: accelerated projected gradient with active-set polishing")
        tol: float = value_range(1e-10, 1e-14, 1e-2, help="FISTA's tolerance (relative fixed-point residual)")
        max_iter: int = value_range(3000, 10, 100000, help="FISTA iterations at most")
        prior_strength: float = value_range(0.0, 0.0, 1000.0, help="brdf=free_diffuse only: pull of a vertex's "
                                            "lobe weights toward those of vertices of similar albedo, relative to "
                                            "the median vertex's data (0, the default: none; 1 and 4 lost 0.6-1 dB "
                                            "on the sphere_metals dev scene and gained nothing on torus_coat)")
        prior_groups: int = value_range(16, 1, 1024, help="brdf=free_diffuse only: albedo clusters (K-means in "
                                        "CIELAB) that share a prior")
        prior_rounds: int = value_range(2, 1, 50, help="solves, each with the last one's group means")

    outputs = ("weights", "info")

    def albedo_groups(self, state: State, options: BrdfModel):
        """The prior's groups for a model with diffuse bases (clusters of the current albedo), else None."""
        if not options.diffuse_bases or state.weights is None or self.cfg.prior_strength <= 0:
            return None
        return albedo_clusters(state.weights[:, -options.diffuse_bases:], self.cfg.prior_groups)

    def __call__(self, capture: Capture, state: State) -> State:
        self.check_inputs(state)
        options = BrdfModel.of(state)
        rows = self.rows(state, options)
        weights, result = fit_weights(rows, state.observations.vertex, state.basis, state.num_vertices,
                                      state.weights, method=self.cfg.solver, tol=self.cfg.tol,
                                      max_iter=self.cfg.max_iter, diffuse_bases=options.diffuse_bases,
                                      groups=self.albedo_groups(state, options),
                                      prior_strength=self.cfg.prior_strength, rounds=self.cfg.prior_rounds)
        if options.diffuse_bases:
            weights = fill_weights(result, state)
        summary = result.summary()
        info = dict(weights_solver=self.cfg.solver if not options.diffuse_bases else "partial_simplex_active_set",
                    weights_iterations=summary["max_iterations"],
                    weights_residual=summary["max_residual"],
                    weights_converged_fraction=summary["converged"] / max(1, summary["problems"]),
                    weights_without_data=int(result.no_data.sum()) if result.no_data is not None else 0)
        return state.replace(weights=weights.to(state.dtype), info=info)


def albedo_clusters(albedo: Tensor, count: int, seed: int = 0) -> Tensor:
    """``(P,)`` long: K-means clusters (CIELAB, as ``kmeans_weights``) of per-vertex albedo ``(P, C)``."""
    known = albedo.sum(-1) > 0
    return kmeans_weights(albedo, known, count, seed).argmax(-1)


@register("normals", "lsq")
class LsqNormals(ReflectanceStage):
    """Per-vertex shading normals by weighted least squares from the geometric normal."""
    needs = ("basis", "weights"), "normals=lsq needs basis BRDFs and weights: put brdf and weights before normals"

    @dataclass
    class Config(RowWeighting):
        min_observations: int = value_range(5, 2, 10000, help="fewer usable rows keep the geometric normal")
        max_angle_degrees: float = value_range(75.0, 1.0, 89.0, help="largest tilt from the geometric normal")
        iterations: int = value_range(15, 1, 500, help="Levenberg-Marquardt iterations at most")

    outputs = ("normals", "info")

    def __call__(self, capture: Capture, state: State) -> State:
        self.check_inputs(state)
        normals, facts = fit_normals(state.observations, state.geometric_normals(), state.basis, state.weights,
                                     BrdfModel.of(state), self.cfg.row_weighting, self.cfg.min_sin_half,
                                     self.cfg.min_observations, self.cfg.max_angle_degrees, self.cfg.iterations)
        return state.replace(normals=normals.to(state.dtype), info=facts)
