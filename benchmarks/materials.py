"""Per-material reflectance of an svflash result against a Mitsuba benchmark scene's truth
(issue 13, item 2: is a coloured conductor recovered as a coloured specular lobe, with no
diffuse term leaking in?).

    python benchmarks/materials.py --capture DIR --result RUN [--result RUN2 ...] [--json FILE]
        [--threshold 0.9] [--no-mitsuba]

``DIR`` is a capture written by ``benchmarks/scenes.py`` (its ``ground_truth/``: ``scene.json``,
``material_weights.npy``, ``colours.npy``, ``mesh.ply``); ``RUN`` is an output directory of
``svflash run`` on it (``brdf=basis`` or ``brdf=free_diffuse``, from any initial mesh).

What it measures, per true material m:

Vertices
    The result's vertices whose nearest true-mesh vertex (a KD-tree on the vertices of the
    mesh the weights belong to, ``mesh.ply``, about 0.5 mm apart) has weight >= ``--threshold``
    for m. ``dist p90`` is the 90th percentile of that nearest-vertex distance (mm): a result
    mesh far from the true surface (a visual hull) is assigned less reliably.
Fitted diffuse
    Per vertex ``Σ_b w_b ρd_b`` (RGB): for ``brdf=basis`` the weighted diffuse terms of the
    coupled bases, for ``brdf=free_diffuse`` the weights on the unit diffuse bases (the lobes have
    ρd = 0), so one formula serves both. Reported: the mean RGB and the 90th percentile of the
    per-vertex luminance (Rec. 709 weights).
Fitted specular
    Per vertex the directional albedo at normal view of the specular part alone,
    ``a_s(c) = ∫ f_spec,c(i, n) cos θi dωi`` over the light hemisphere, with view = normal: each
    basis's specular columns (ρd zeroed) are evaluated by ``svflash.brdf.design_rows`` /
    ``apply_design`` with the result's own model options (Fresnel, cut-off, retro) on a 1-D
    quadrature in θi (the model is isotropic, so azimuth integrates to 2π), and a vertex's value
    is ``Σ_b w_b a_s,b``. Its chromaticity is RGB / (R + G + B) of the material's mean.
Leak
    ``L(diffuse albedo) / (L(diffuse albedo) + L(specular albedo))`` of the material's means,
    the diffuse albedo being the same quadrature over the diffuse columns (equal to ρd for a
    Lambertian model, ``retro`` = (0, 0)). For a conductor the truth is 0; ``leak p90`` is the
    90th percentile of the per-vertex ratio. For the other materials the same ratio is given as
    the diffuse ``share`` beside the true one.
Truth
    Diffuse: roughplastic's ``diffuse_reflectance``, 0 for a conductor, the mean base colour
    (``colours.npy`` divided by the material's weight) for principled. F0: conductors from the
    complex IOR, ``((η-1)² + k²) / ((η+1)² + k²)`` per RGB channel (``METALS``: Mitsuba's
    spectral data in RGB; other names from Mitsuba itself when importable); plastics
    ``((η-1)/(η+1))²`` = 0.04 for η = 1.5, white; principled ``0.08 · specular`` (0.04), white.
    With Mitsuba importable (default), also the true BSDF's own directional albedos at normal
    view, on the same quadrature (Mitsuba ``scalar_rgb`` ``eval``): specular of a conductor =
    the whole BSDF; of roughplastic = the BSDF with ``diffuse_reflectance`` 0 and diffuse = with
    ``specular_reflectance`` 0; of principled = with base colour 0 (main lobe and clear coat) and
    diffuse = (base colour 1 minus that) times the mean base colour (the Disney diffuse is linear
    in the base colour).

Limits
    * One view direction (the normal) of angle-dependent BRDFs: the directional albedo is a
      summary. A rough GGX lobe's is well below F0 (alpha 0.3: about 0.88 F0, the tail of
      microfacets beyond 45° reflects below the horizon), so compare the fitted specular albedo
      with the Mitsuba albedo column, and F0 only in chromaticity.
    * The principled diffuse is not base_color/π (Disney diffuse: retro-reflection, Fresnel
      darkening); roughplastic's is ``R T_i T_o / (η² (1 - F_dr))`` (nonlinear=False), near R at
      normal view. The Mitsuba diffuse-albedo column accounts for both; the parameter column
      does not.
    * The material assignment uses the nearest true vertex, not the nearest surface point,
      and blends of several textured materials make ``colours.npy`` a weighted sum (divided by
      the material's own weight here, exact with one textured material).
    * Under a flash next to the lens (light = view, to the flash offset) the split between the
      diffuse term and a broad lobe is barely observed: on that line ``ρd/π`` equals a lobe with
      ``D(θh) = 4 ρd cos²θh / π`` (θh < 45°, where the V-groove G is 1), a valid non-increasing NDF.
      Only the NDF's shape constraints, its 60° cut-off and the small flash offset decide the
      split, so a rough conductor's "leak" measures the model and the fit's priors as much as
      the data. The split's two albedos at normal view do not sum to an invariant either.
    * Vertices the fit never observed keep whatever weights the pipeline gave them; they are
      not told apart here.
    * Absolute values assume the result's BRDF is in absolute units (the capture's flash.yaml
      intensity), as ``svflash run`` fits it.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

__all__ = ["METALS", "LUMINANCE", "conductor_f0", "dielectric_f0", "luminance", "chromaticity",
           "normal_view_quadrature", "basis_albedos", "vertex_reflectance", "load_ground_truth",
           "assign_materials", "material_name", "mitsuba_metal_ior", "material_truth", "mitsuba_truth",
           "material_row", "report", "format_table", "main"]

# RGB complex IOR of Mitsuba's spectral metals (eta, k), as Mitsuba's RGB variants use them
METALS: Dict[str, Tuple[Tuple[float, float, float], Tuple[float, float, float]]] = {
    "Cu": ((0.200438, 0.924033, 1.10221), (3.91295, 2.45285, 2.14219)),
    "Au": ((0.143119, 0.374957, 1.44248), (3.98316, 2.38572, 1.60322)),
    "Ag": ((0.155265, 0.116723, 0.138342), (4.82835, 3.12225, 2.14696)),
    "Al": ((1.65746, 0.880369, 0.521229), (9.22387, 6.26952, 4.837)),
}
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])   # Rec. 709
QUADRATURE_POINTS = 4096


# ------------------------------------------------------------------------------ small formulas

def conductor_f0(eta: Sequence[float], k: Sequence[float]) -> np.ndarray:
    """``(C,)`` normal-incidence reflectance of a conductor of complex IOR ``eta + i k`` (``(C,)`` each)."""
    eta, k = np.asarray(eta, np.float64), np.asarray(k, np.float64)
    return ((eta - 1.0) ** 2 + k ** 2) / ((eta + 1.0) ** 2 + k ** 2)


def dielectric_f0(ior: float, external: float = 1.0) -> float:
    """Normal-incidence reflectance ``((η - 1) / (η + 1))²`` of a dielectric of relative IOR ``ior / external``."""
    eta = float(ior) / float(external)
    return ((eta - 1.0) / (eta + 1.0)) ** 2


def luminance(rgb: np.ndarray) -> np.ndarray:
    """``(..., 3)`` linear RGB -> ``(...)`` Rec. 709 luminance."""
    return np.asarray(rgb, np.float64) @ LUMINANCE


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """``(..., 3)`` -> ``(..., 3)`` RGB / (R + G + B) (NaN where the sum is not positive)."""
    rgb = np.asarray(rgb, np.float64)
    total = rgb.sum(-1, keepdims=True)
    return np.divide(rgb, total, out=np.full_like(rgb, np.nan), where=total > 0)


def normal_view_quadrature(count: int = QUADRATURE_POINTS) -> Tuple[np.ndarray, np.ndarray]:
    """Light polar angles ``θ`` ``(N,)`` and solid-angle weights ``(N,)`` such that, for an isotropic
    BRDF seen along the normal, ``∫_H g(θ) dω ≈ Σ weight · g(θ)``.

    Midpoint rule in ``t`` with ``θ = (π/2) t²`` (nodes dense near the mirror direction, as the NDF
    tables are), ``dω = 2π sin θ dθ`` after integrating the azimuth.
    """
    t = (np.arange(count) + 0.5) / count
    theta = 0.5 * math.pi * t ** 2
    return theta, 2.0 * math.pi * np.sin(theta) * (math.pi * t / count)


def basis_albedos(basis: torch.Tensor, options: dict, count: int = QUADRATURE_POINTS
                  ) -> Tuple[np.ndarray, np.ndarray]:
    """Directional albedos at normal view of each basis's diffuse part and specular part.

    Args:
        basis: ``(B, C, M + 1)`` basis BRDFs (svflash layout: column 0 is ρd).
        options: the result's ``brdf_model`` (``fresnel``, ``ior``, ``cutoff_degrees``, ``retro``).
        count: quadrature points in θi.

    Returns:
        ``diffuse`` ``(B, C)`` and ``specular`` ``(B, C)``: ``∫ f_part(i, n) cos θi dωi``.
    """
    from svflash.brdf import BrdfModel, apply_design, design_rows

    basis = torch.as_tensor(basis, dtype=torch.float64)
    theta, weight = normal_view_quadrature(count)
    light = torch.as_tensor(np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], -1))
    up = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand_as(light)
    rows = design_rows(light, up, up, num_bins=basis.shape[-1] - 1, **BrdfModel.from_dict(options).brdf_kwargs())
    factor = torch.as_tensor(weight * np.cos(theta))[:, None, None]          # (N, 1, 1)
    diffuse_only, specular_only = basis.clone(), basis.clone()
    diffuse_only[..., 1:] = 0.0
    specular_only[..., 0] = 0.0
    diffuse = (apply_design(rows, diffuse_only) * factor).sum(0)               # (B, C)
    specular = (apply_design(rows, specular_only) * factor).sum(0)
    return diffuse.numpy(), specular.numpy()


def vertex_reflectance(basis: torch.Tensor, weights: torch.Tensor, options: dict) -> Dict[str, np.ndarray]:
    """Per-vertex summaries of a fitted result.

    Args:
        basis: ``(B, C, M + 1)``; weights: ``(P, B)``; options: the result's ``brdf_model``.

    Returns:
        ``rho_d`` ``(P, C)`` = Σ_b w_b ρd_b, ``diffuse_albedo`` and ``specular_albedo`` ``(P, C)``
        (directional albedos at normal view, :func:`basis_albedos`).
    """
    diffuse, specular = basis_albedos(basis, options)
    w = torch.as_tensor(weights, dtype=torch.float64).numpy()
    rho = torch.as_tensor(basis, dtype=torch.float64)[..., 0].numpy()           # (B, C)
    return {"rho_d": w @ rho, "diffuse_albedo": w @ diffuse, "specular_albedo": w @ specular}


# ------------------------------------------------------------------------------ ground truth

def load_ground_truth(capture: Path) -> dict:
    """The truth of a ``benchmarks/scenes.py`` capture: ``vertices`` ``(P, 3)`` of the mesh the
    material weights belong to, ``weights`` ``(P, M)``, ``colours`` ``(P, 3)``, the spec's
    ``materials`` and ``bsdfs`` (M each), and ``mesh`` (which file the vertices are from)."""
    from svflash.io.result import load_mesh

    truth = Path(capture) / "ground_truth"
    document = json.loads((truth / "scene.json").read_text())
    weights = np.load(truth / "material_weights.npy").astype(np.float64)
    colours = np.load(truth / "colours.npy").astype(np.float64)
    for name in ("mesh.ply", "working_mesh.ply"):
        vertices = load_mesh(truth / name)["vertices"]
        if len(vertices) == len(weights):
            break
    else:
        raise ValueError(f"{truth}: material_weights.npy has {len(weights)} rows, neither mesh.ply nor "
                         "working_mesh.ply has that many vertices")
    materials, bsdfs = document["spec"]["materials"], document["bsdfs"]
    if not len(materials) == len(bsdfs) == weights.shape[1]:
        raise ValueError(f"{truth}: {len(materials)} materials, {len(bsdfs)} BSDFs, {weights.shape[1]} weight columns")
    return {"vertices": vertices, "weights": weights, "colours": colours, "materials": materials,
            "bsdfs": bsdfs, "mesh": name}


def assign_materials(points: np.ndarray, truth_vertices: np.ndarray, truth_weights: np.ndarray,
                     threshold: float = 0.9) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Material of each result vertex from its nearest true vertex.

    Args:
        points: ``(Q, 3)`` result vertices; truth_vertices: ``(P, 3)``; truth_weights: ``(P, M)``.
        threshold: the weight a material needs at the nearest true vertex.

    Returns:
        ``label`` ``(Q,)`` int (the material, -1 where no weight reaches ``threshold``),
        ``nearest`` ``(Q,)`` index into the true vertices and ``distance`` ``(Q,)`` to it.
    """
    from scipy.spatial import cKDTree

    distance, nearest = cKDTree(truth_vertices).query(points)
    weights = truth_weights[nearest]
    label = np.where(weights.max(1) >= threshold, weights.argmax(1), -1)
    return label, nearest, distance


def material_name(material: dict) -> str:
    """A short label of a scene spec's material, e.g. ``conductor Cu a=0.3``."""
    kind = material["kind"]
    if kind == "conductor":
        return f"conductor {material['metal']} a={material['alpha']:g}"
    if kind == "plastic":
        return f"plastic a={material['alpha']:g}"
    coat = f" coat={material['coat']:g}" if material.get("coat", 0) else ""
    return f"textured r={material['roughness']:g}{coat}"


@contextmanager
def scalar_mitsuba():
    """Mitsuba in its ``scalar_rgb`` variant for the block (the earlier variant restored after),
    or None when Mitsuba is not importable."""
    try:
        import mitsuba as mi
    except ImportError:
        yield None
        return
    previous = mi.variant()
    mi.set_variant("scalar_rgb")
    try:
        yield mi
    finally:
        if previous is not None and previous != "scalar_rgb":
            mi.set_variant(previous)


def mitsuba_metal_ior(metal: str) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """``(eta, k)`` ``(3,)`` each of a Mitsuba named metal in its RGB variant, or None (no Mitsuba,
    unknown name)."""
    with scalar_mitsuba() as mi:
        if mi is None:
            return None
        try:
            parameters = mi.traverse(mi.load_dict({"type": "roughconductor", "material": str(metal)}))
            return np.array(parameters["eta.value"], np.float64), np.array(parameters["k.value"], np.float64)
        except Exception:   # an unknown material name: Mitsuba raises its own error type
            return None


def material_truth(bsdf: dict, base_colours: Optional[np.ndarray] = None) -> dict:
    """Parameter truths of one Mitsuba BSDF dict (``scenes.material_bsdf``'s forms).

    Args:
        bsdf: ``roughconductor`` / ``roughplastic`` / ``principled`` dict.
        base_colours: ``(K, 3)`` base colours of the material's vertices (principled only).

    Returns:
        ``diffuse`` ``(3,)`` (reflectance parameter, or mean base colour), ``f0`` ``(3,)`` (None for
        a metal missing from ``METALS``), ``conductor`` (bool), ``note`` (str).
    """
    kind = bsdf["type"]
    if kind == "roughconductor":
        metal = bsdf.get("material")
        ior = METALS.get(metal) or mitsuba_metal_ior(metal)
        f0 = None if ior is None else conductor_f0(*ior)
        return {"diffuse": np.zeros(3), "f0": f0, "conductor": True,
                "note": "" if f0 is not None else f"F0 of {metal} unknown here"}
    if kind == "roughplastic":
        f0 = dielectric_f0(bsdf.get("int_ior", 1.5), bsdf.get("ext_ior", 1.0))
        f0 *= float(bsdf.get("specular_reflectance", 1.0))
        return {"diffuse": np.asarray(bsdf["diffuse_reflectance"]["value"], np.float64), "f0": np.full(3, f0),
                "conductor": False, "note": "diffuse truth: R, Mitsuba's is R*Ti*To/(eta^2(1-Fdr))"}
    if kind == "principled":
        colour = np.zeros(3) if base_colours is None or len(base_colours) == 0 else base_colours.mean(0)
        f0 = 0.08 * float(bsdf.get("specular", 0.5)) * (1.0 - float(bsdf.get("metallic", 0.0)))
        coat = " + clear coat" if bsdf.get("clearcoat", 0.0) else ""
        return {"diffuse": colour, "f0": np.full(3, f0), "conductor": False,
                "note": f"diffuse truth: mean base_color (Disney diffuse is not base_color){coat}"}
    raise ValueError(f"BSDF type {kind!r}: expected roughconductor, roughplastic or principled")


def _mitsuba_albedo(mi, bsdf: dict, count: int = QUADRATURE_POINTS) -> np.ndarray:
    """``(3,)`` Mitsuba's directional albedo at normal view of one BSDF dict (scalar variant)."""
    instance = mi.load_dict(bsdf)
    interaction = mi.SurfaceInteraction3f()
    interaction.wi = mi.Vector3f(0.0, 0.0, 1.0)
    interaction.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
    context = mi.BSDFContext()
    theta, weight = normal_view_quadrature(count)
    total = np.zeros(3)
    for angle, w in zip(theta, weight):   # eval includes the cosine of the sampled direction
        value = instance.eval(context, interaction, mi.Vector3f(math.sin(angle), 0.0, math.cos(angle)))
        total += w * np.array([value[0], value[1], value[2]], np.float64)
    return total


def mitsuba_truth(bsdf: dict) -> Optional[dict]:
    """The true BSDF's directional albedos at normal view, from Mitsuba: ``diffuse`` ``(3,)`` and
    ``specular`` ``(3,)`` (see the module docstring; for principled ``diffuse`` is that of a white
    base colour and ``per_base_colour`` is True), or None when Mitsuba is not importable."""
    with scalar_mitsuba() as mi:
        if mi is None:
            return None
        kind = bsdf["type"]
        if kind == "roughconductor":
            return {"diffuse": np.zeros(3), "specular": _mitsuba_albedo(mi, bsdf), "per_base_colour": False}
        if kind == "roughplastic":
            specular = _mitsuba_albedo(mi, {**bsdf, "diffuse_reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}})
            diffuse = _mitsuba_albedo(mi, {**bsdf, "specular_reflectance": 0.0})
            return {"diffuse": diffuse, "specular": specular, "per_base_colour": False}
        if kind == "principled":
            black = _mitsuba_albedo(mi, {**bsdf, "base_color": {"type": "rgb", "value": [0.0, 0.0, 0.0]}})
            white = _mitsuba_albedo(mi, {**bsdf, "base_color": {"type": "rgb", "value": [1.0, 1.0, 1.0]}})
            return {"diffuse": white - black, "specular": black, "per_base_colour": True}
        raise ValueError(f"BSDF type {kind!r}")


# ------------------------------------------------------------------------------ the report

def _share(diffuse: np.ndarray, specular: np.ndarray) -> np.ndarray:
    """``(...)`` L(diffuse) / (L(diffuse) + L(specular)) of ``(..., 3)`` albedos (NaN where both are 0)."""
    d, s = luminance(diffuse), luminance(specular)
    total = d + s
    return np.divide(d, total, out=np.full_like(np.asarray(total, np.float64), np.nan), where=total > 0)


def _list(values) -> Optional[List[float]]:
    return None if values is None else [float(v) for v in np.asarray(values).ravel()]


def material_row(fitted: Dict[str, np.ndarray], selected: np.ndarray, distance: np.ndarray, truth: dict,
                 simulated: Optional[dict]) -> dict:
    """One material's line of the report.

    Args:
        fitted: :func:`vertex_reflectance`'s ``(Q, 3)`` arrays over all result vertices.
        selected: ``(Q,)`` bool, the material's vertices; distance: ``(Q,)`` metres to the true mesh.
        truth: :func:`material_truth`; simulated: :func:`mitsuba_truth` (or None).
    """
    count = int(selected.sum())
    row = {"count": count, "conductor": truth["conductor"], "note": truth["note"],
           "truth": {"diffuse_rgb": _list(truth["diffuse"]), "f0_rgb": _list(truth["f0"]),
                     "f0_chromaticity": _list(None if truth["f0"] is None else chromaticity(truth["f0"]))}}
    if simulated is not None:
        row["truth"].update(diffuse_albedo_rgb=_list(simulated["diffuse"]),
                            specular_albedo_rgb=_list(simulated["specular"]),
                            specular_chromaticity=_list(chromaticity(simulated["specular"])),
                            diffuse_share=float(_share(simulated["diffuse"], simulated["specular"])))
    if count == 0:
        row["fit"] = None
        return row
    rho = fitted["rho_d"][selected]
    diffuse, specular = fitted["diffuse_albedo"][selected], fitted["specular_albedo"][selected]
    per_vertex = _share(diffuse, specular)
    mean_diffuse, mean_specular = diffuse.mean(0), specular.mean(0)
    row["distance_p90_mm"] = float(np.percentile(distance[selected], 90) * 1000.0)
    row["fit"] = {"diffuse_rgb": _list(rho.mean(0)), "diffuse_luminance_mean": float(luminance(rho).mean()),
                  "diffuse_luminance_p90": float(np.percentile(luminance(rho), 90)),
                  "diffuse_albedo_rgb": _list(mean_diffuse), "specular_albedo_rgb": _list(mean_specular),
                  "specular_luminance_p10": float(np.percentile(luminance(specular), 10)),
                  "specular_luminance_p90": float(np.percentile(luminance(specular), 90)),
                  "specular_chromaticity": _list(chromaticity(mean_specular)),
                  "diffuse_share": float(_share(mean_diffuse, mean_specular)),
                  "diffuse_share_p90": float(np.nanpercentile(per_vertex, 90)) if np.isfinite(per_vertex).any()
                  else None}
    if truth["conductor"]:
        row["leak"], row["leak_p90"] = row["fit"]["diffuse_share"], row["fit"]["diffuse_share_p90"]
    return row


def report(capture, result, threshold: float = 0.9, truth: Optional[dict] = None,
           simulated: Optional[List[Optional[dict]]] = None) -> dict:
    """The per-material report of one result directory against a capture's ground truth.

    Args:
        capture: the capture directory (read when ``truth`` is None); result: an `svflash run` output.
        threshold: the material weight a vertex needs (:func:`assign_materials`).
        truth: :func:`load_ground_truth` of the capture (to share it between results).
        simulated: one :func:`mitsuba_truth` per material, or None (no Mitsuba albedo columns).
    """
    from svflash.brdf import BrdfModel
    from svflash.io.result import load_result

    truth = load_ground_truth(Path(capture)) if truth is None else truth
    state, options = load_result(result, dtype=torch.float64)
    if state.basis is None:
        raise ValueError(f"{result}: the result has no basis.json")
    fitted = vertex_reflectance(state.basis, state.weights, options)
    label, nearest, distance = assign_materials(state.vertices.numpy(), truth["vertices"], truth["weights"], threshold)
    rows = []
    for m, (material, bsdf) in enumerate(zip(truth["materials"], truth["bsdfs"])):
        selected = label == m
        colours = None
        if bsdf["type"] == "principled":
            true_rows = nearest[selected]
            colours = truth["colours"][true_rows] / truth["weights"][true_rows, m:m + 1]
        parameters = material_truth(bsdf, colours)
        mitsuba = None if simulated is None else simulated[m]
        if mitsuba is not None and mitsuba["per_base_colour"]:
            mitsuba = dict(mitsuba, diffuse=mitsuba["diffuse"] * parameters["diffuse"])
        rows.append({"material": m, "name": material_name(material), **material_row(
            fitted, selected, distance, parameters, mitsuba)})
    return {"capture": str(capture), "result": str(result), "truth_mesh": truth["mesh"],
            "model": "free_diffuse" if BrdfModel.of(state).diffuse_bases else "basis",
            "num_basis": int(state.basis.shape[0]), "vertices": int(state.num_vertices), "threshold": threshold,
            "unassigned": int((label < 0).sum()), "materials": rows}


def _rgb(values: Optional[Sequence[float]], digits: int = 3) -> str:
    return "-" if values is None else "/".join(f"{v:.{digits}f}" for v in values)


def _number(value: Optional[float], digits: int = 3) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def format_table(document: dict) -> str:
    """A text table of one :func:`report`."""
    header = ("material", "n", "dist90", "diffuse fit", "diffuse truth", "dif.alb truth", "Ldif p90",
              "spec alb fit", "spec alb truth", "F0 truth", "chroma fit", "chroma F0", "leak/share", "truth", "note")
    lines = [f"{document['result']}  ({document['model']}, {document['num_basis']} bases, {document['vertices']} "
             f"vertices, {document['unassigned']} below weight {document['threshold']:g}; truth on "
             f"{document['truth_mesh']})"]
    table = [header]
    for row in document["materials"]:
        fit, truth = row["fit"] or {}, row["truth"]
        share = row.get("leak", fit.get("diffuse_share"))
        label = ("leak " if row["conductor"] else "share ") + _number(share)
        if row.get("leak_p90") is not None:
            label += f" (p90 {row['leak_p90']:.3f})"
        table.append((row["name"], str(row["count"]), _number(row.get("distance_p90_mm"), 2),
                      _rgb(fit.get("diffuse_rgb")), _rgb(truth["diffuse_rgb"]), _rgb(truth.get("diffuse_albedo_rgb")),
                      _number(fit.get("diffuse_luminance_p90")), _rgb(fit.get("specular_albedo_rgb")),
                      _rgb(truth.get("specular_albedo_rgb")), _rgb(truth["f0_rgb"]),
                      _rgb(fit.get("specular_chromaticity"), 2), _rgb(truth["f0_chromaticity"], 2), label,
                      "0" if row["conductor"] else _number(truth.get("diffuse_share")), row["note"]))
    widths = [max(len(r[c]) for r in table) for c in range(len(header))]
    for r in table:
        lines.append("  ".join(value.ljust(width) for value, width in zip(r, widths)).rstrip())
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> List[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capture", required=True, help="a capture of benchmarks/scenes.py (with ground_truth/)")
    parser.add_argument("--result", required=True, action="append", help="an `svflash run` output (repeatable)")
    parser.add_argument("--threshold", type=float, default=0.9, help="material weight a vertex needs (default 0.9)")
    parser.add_argument("--no-mitsuba", action="store_true", help="skip the true BSDFs' albedos from Mitsuba")
    parser.add_argument("--json", default="", help="write the reports to this JSON file")
    args = parser.parse_args(argv)
    truth = load_ground_truth(Path(args.capture))
    simulated = None
    if not args.no_mitsuba:
        simulated = [mitsuba_truth(bsdf) for bsdf in truth["bsdfs"]]
        if any(value is None for value in simulated):
            simulated = None
            print("mitsuba is not importable: no true albedos", file=sys.stderr)
    documents = []
    for result in args.result:
        document = report(args.capture, result, args.threshold, truth=truth, simulated=simulated)
        documents.append(document)
        print(format_table(document))
        print()
    if args.json:
        Path(args.json).write_text(json.dumps(documents, indent=1))
    return documents


if __name__ == "__main__":
    main()
