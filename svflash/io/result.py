"""A reconstruction on disk (the output of ``svflash run``, the ground truth of ``svflash synth``).

    DIR/mesh.ply     binary PLY: x y z, nx ny nz (shading normals), weight_0..weight_{B-1}
    DIR/basis.json   the basis BRDFs (format "svflash-basis", version 1):
        {"format": "svflash-basis", "version": 1, "num_basis": B, "num_bins": M,
         "channels": ["r", "g", "b"], "node_angles_deg": [M angles],
         "ndf_mapping": "theta_h(j) = (j / (M - 1))^2 * 90 deg, linear interpolation in j",
         "cutoff_deg": 60.0, "fresnel": "constant" | "schlick", "ior": 1.5,
         "basis": [{"diffuse": [C], "specular": [[M] per channel]}, ... B entries]}
        BRDF of basis b: diffuse/pi + specular(theta_h) * G * F / (4 cos_i cos_o).
        Optional (brdf=free_diffuse): "diffuse_bases": C: the last C bases are unit diffuse
        reflectors of one channel each, so their weights are the vertex's albedo (>= 0); the
        other weights lie on the simplex (absent: 0, all weights on the simplex); "retro":
        [a, b]: every basis's diffuse term is scaled by 1 + a (F_L + F_V) + b F_L F_V,
        F = (1 - cos)^5 of the light and view angles (absent: [0, 0], Lambertian).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from svflash.errors import UserError
from svflash.types import State

__all__ = ["ResultError", "save_mesh", "load_mesh", "save_basis", "load_basis", "save_result", "load_result",
           "BASIS_FORMAT"]

BASIS_FORMAT = "svflash-basis"
MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb")


class ResultError(UserError, ValueError):
    """A result directory or mesh file cannot be read."""


def _numpy(tensor) -> Optional[np.ndarray]:
    return None if tensor is None else tensor.detach().cpu().numpy()


def save_mesh(path: str | Path, vertices, faces, normals=None, weights=None) -> None:
    """Write a binary PLY with per-vertex shading normals and weights as attributes."""
    import trimesh

    mesh = trimesh.Trimesh(_numpy(vertices).astype(np.float64), _numpy(faces), process=False)
    if normals is not None:
        for axis, values in zip("xyz", _numpy(normals).T):
            mesh.vertex_attributes[f"n{axis}"] = values.astype(np.float32)
    if weights is not None:
        for b, values in enumerate(_numpy(weights).T):
            mesh.vertex_attributes[f"weight_{b}"] = values.astype(np.float32)
    from svflash.io.outputs import atomic_path

    with atomic_path(path) as temporary:
        mesh.export(str(temporary))


def load_mesh(path: str | Path) -> dict:
    """Read a mesh: ``vertices`` (P, 3), ``faces`` (F, 3) and, from PLY attributes,
    ``normals`` (P, 3) and ``weights`` (P, B) when present (numpy arrays)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ResultError(f"{path}: mesh file not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ResultError(f"{path}: unsupported mesh type; use one of {', '.join(MESH_SUFFIXES)}")
    try:
        mesh = trimesh.load(str(path), process=False, force="mesh")
    except Exception as error:
        raise ResultError(f"{path}: cannot be read as a mesh ({error})") from error
    if len(mesh.faces) == 0:
        raise ResultError(f"{path}: has no triangles")
    result = {"vertices": np.asarray(mesh.vertices, np.float64), "faces": np.asarray(mesh.faces, np.int64)}
    raw = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if raw is not None and raw.dtype.names:
        names = raw.dtype.names
        if all(f"n{a}" in names for a in "xyz"):
            result["normals"] = np.stack([raw[f"n{a}"] for a in "xyz"], axis=-1).astype(np.float64)
        count = sum(1 for n in names if n.startswith("weight_"))
        if count:
            result["weights"] = np.stack([raw[f"weight_{b}"] for b in range(count)], axis=-1).astype(np.float64)
    problem = _mesh_problem(result)
    if problem:
        raise ResultError(f"{path}: {problem}; the file is damaged: write it again (or use another mesh)")
    return result


def _mesh_problem(mesh: dict) -> Optional[str]:
    """Why a read mesh cannot be used (non-finite values, faces pointing past the vertices), or None."""
    from svflash.types import MAX_COORDINATE

    for key in ("vertices", "normals", "weights"):
        if key in mesh and not np.isfinite(mesh[key]).all():
            return f"{int((~np.isfinite(mesh[key])).any(-1).sum())} vertices have NaN or infinite {key}"
    if np.abs(mesh["vertices"]).max(initial=0.0) > MAX_COORDINATE:
        return f"vertex coordinates reach {np.abs(mesh['vertices']).max():.3g} (beyond {MAX_COORDINATE:g})"
    faces, count = mesh["faces"], len(mesh["vertices"])
    if faces.size and (faces.min() < 0 or faces.max() >= count):
        return f"faces refer to vertex {int(faces.max())} (or below 0) of {count}"
    return None


# model options beyond the paper's, written only when a model has them (absent: the paper's model)
MODEL_KEYS = {"diffuse_bases": int, "retro": lambda value: [float(v) for v in value]}


def save_basis(path: str | Path, basis: torch.Tensor, fresnel: str = "constant", ior: float = 1.5,
               cutoff_deg: float = 60.0) -> None:
    """Write basis BRDFs ``(B, C, M + 1)`` as documented in this module."""
    write_basis_document(path, basis_document(basis, fresnel, ior, cutoff_deg))


def write_basis_document(path: str | Path, document: dict) -> None:
    """Write a ``basis_document`` (possibly with extra keys) as ``basis.json``."""
    from svflash.io.outputs import write_text_atomic

    write_text_atomic(path, json.dumps(document, indent=1))


def basis_document(basis: torch.Tensor, fresnel: str = "constant", ior: float = 1.5, cutoff_deg: float = 60.0) -> dict:
    """The JSON document of basis BRDFs ``(B, C, M + 1)`` that ``save_basis`` writes."""
    values = _numpy(basis).astype(np.float64)
    count, channels, columns = values.shape
    bins = columns - 1
    angles = [90.0 * (j / (bins - 1)) ** 2 for j in range(bins)]
    document = {
        "format": BASIS_FORMAT, "version": 1, "num_basis": count, "num_bins": bins,
        "channels": ["r", "g", "b"][:channels] if channels <= 3 else [str(c) for c in range(channels)],
        "node_angles_deg": angles,
        "ndf_mapping": "theta_h(j) = (j / (M - 1))^2 * 90 deg, linear interpolation in j",
        "cutoff_deg": cutoff_deg, "fresnel": fresnel, "ior": ior,
        "basis": [{"diffuse": values[b, :, 0].tolist(), "specular": values[b, :, 1:].tolist()}
                  for b in range(count)],
    }
    return document


def load_basis(path: str | Path) -> tuple[np.ndarray, dict]:
    """Read ``basis.json``: the ``(B, C, M + 1)`` array and the model options."""
    path = Path(path)
    if not path.is_file():
        raise ResultError(f"{path}: basis file not found")
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ResultError(f"{path}: not valid JSON ({error}); write it again with `svflash run`") from None
    if not isinstance(document, dict) or document.get("format") != BASIS_FORMAT:
        found = document.get("format") if isinstance(document, dict) else None
        raise ResultError(f"{path}: not an svflash basis file (format {found!r})")
    try:
        basis = np.stack([np.concatenate([np.asarray(b["diffuse"], dtype=np.float64)[:, None],
                                          np.asarray(b["specular"], dtype=np.float64)], axis=1)
                          for b in document["basis"]])
        options = {"fresnel": str(document.get("fresnel", "constant")), "ior": float(document.get("ior", 1.5)),
                   "cutoff_degrees": float(document.get("cutoff_deg", 60.0))}
        for key, kind in MODEL_KEYS.items():
            if key in document:
                options[key] = kind(document[key])
    except (KeyError, TypeError, ValueError, IndexError) as error:
        raise ResultError(f"{path}: malformed basis file ({type(error).__name__}: {error}); write it again with "
                          "`svflash run` (or `svflash export`)") from None
    if basis.ndim != 3 or basis.shape[2] < 3 or not np.isfinite(basis).all():
        raise ResultError(f"{path}: the basis tables must be finite, {basis.shape[1] if basis.ndim == 3 else 'C'} "
                          "channels of a diffuse value and at least 2 NDF bins each")
    return basis, options


def save_result(directory: str | Path, state: State) -> None:
    """Write ``mesh.ply`` and (when the state has a basis) ``basis.json`` with its model options."""
    directory = Path(directory)
    save_mesh(directory / "mesh.ply", state.vertices, state.faces, state.normals, state.weights)
    if state.basis is not None:
        from svflash.brdf import BrdfModel

        model = BrdfModel.of(state)
        document = basis_document(state.basis, model.fresnel, model.ior, model.cutoff_degrees)
        document.update(model.as_dict([key for key in MODEL_KEYS if key in state.brdf_model]))
        write_basis_document(directory / "basis.json", document)


def load_result(directory: str | Path, dtype=torch.float32, device="cpu") -> tuple[State, dict]:
    """Read a result directory into a ``State`` and its BRDF model options."""
    directory = Path(directory)
    if not (directory / "mesh.ply").is_file():
        raise ResultError(f"{directory}: no mesh.ply; pass the output directory of `svflash run` "
                          "(or the ground_truth/ of a synthetic capture)")
    mesh = load_mesh(directory / "mesh.ply")
    basis, options = (None, {})
    if (directory / "basis.json").is_file():
        basis, options = load_basis(directory / "basis.json")
    weights = mesh.get("weights")
    if (basis is None) != (weights is None):
        missing = "basis.json is missing" if basis is None else "mesh.ply has no weight_* attributes"
        raise ResultError(f"{directory}: {missing} (a result has both or neither); use the whole output of "
                          "`svflash run`, or run it again")
    if basis is not None and len(basis) != weights.shape[1]:
        raise ResultError(f"{directory}: basis.json has {len(basis)} bases but mesh.ply has {weights.shape[1]} "
                          "weights per vertex; the two files come from different runs: use one run's output")

    def tensor(array):
        return None if array is None else torch.as_tensor(array, dtype=dtype, device=device)

    state = State(vertices=tensor(mesh["vertices"]), faces=torch.as_tensor(mesh["faces"], device=device),
                  normals=tensor(mesh.get("normals")), basis=tensor(basis), weights=tensor(mesh.get("weights")),
                  brdf_model=options)
    return state, options
