"""Reflectance model: Cook-Torrance basis BRDFs with a tabulated, cut-off NDF.

Pure functions over batched torch tensors. A basis set is a tensor ``(B, C, M+1)``:
``[..., 0]`` = ρd (diffuse part ρd/π), ``[..., 1:]`` = ρs·F·D at the M NDF nodes
(Matusik square-root spacing, ``θ_j = (j/(M-1))² π/2``). See METHOD.md, "Reflectance model".
"""

from .cook_torrance import (
    DesignRows,
    HalfVectorAngles,
    apply_design,
    dense_design,
    design_rows,
    diffuse_factor,
    evaluate_brdf,
    half_vector_angles,
    retro_terms,
    schlick_fresnel,
    shade,
    vgroove_shadowing,
)
from .ndf import (
    DEFAULT_CUTOFF,
    DEFAULT_NUM_BINS,
    beckmann_ndf,
    cutoff_index,
    evaluate_ndf,
    ggx_ndf,
    interpolation_indices,
    make_basis,
    node_angles,
    tabulate_ndf,
)
from .options import BrdfModel, BrdfModelError

__all__ = [
    "BrdfModel",
    "BrdfModelError",
    "DEFAULT_CUTOFF",
    "DEFAULT_NUM_BINS",
    "DesignRows",
    "HalfVectorAngles",
    "apply_design",
    "beckmann_ndf",
    "cutoff_index",
    "dense_design",
    "design_rows",
    "diffuse_factor",
    "retro_terms",
    "evaluate_brdf",
    "evaluate_ndf",
    "ggx_ndf",
    "half_vector_angles",
    "interpolation_indices",
    "make_basis",
    "node_angles",
    "schlick_fresnel",
    "shade",
    "tabulate_ndf",
    "vgroove_shadowing",
]
