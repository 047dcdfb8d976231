"""What ``svflash export`` writes (``export_result``; the command: ``svflash.commands.export``).

Every file is in the exports' y-up frame: the capture's world turned so that ``up`` (the
object's up, default +z) becomes +y (:mod:`svflash.export.frame`). Writes, under ``out``:

    textures/diffuse_albedo.exr    Σ_b w_b ρd_b (linear RGB float)
    textures/specular_albedo.exr   Σ_b w_b ∫ s_b cos θh dω_h (see svflash.export.pbr)
    textures/roughness.exr         the per-texel GGX roughness sqrt(α) of the glTF material (Y)
    textures/normal_tangent.exr    shading normal in the glTF tangent frame (x, y, z in [-1, 1])
    textures/normal_object.exr     shading normal in the object frame (the exports' y-up frame)
    textures/base_colour.png       the glTF/OBJ material's base colour (sRGB), metallic.png,
                                   roughness.png, normal_tangent.png (linear), for mesh_uv.mtl
    textures/weight_<b>.exr        blending weight of basis b (Y), one per basis
    basis_brdfs.json               basis.json's tables (M, bin mapping, values) + each basis's GGX fit
    mesh_uv.obj, mesh_uv.mtl       the atlas mesh: positions, OBJ texture coordinates (v up), normals;
                                   its material (Kd/Pr/Pm/normal maps: the PNGs above)
    model.glb                      glTF 2.0 metallic-roughness, see svflash.export.gltf
    mesh.ply                       per-vertex: x y z, nx ny nz (shading), weight_*, diffuse_*, specular_*,
                                   roughness, red green blue (sRGB of the diffuse albedo)
    (json=FILE)                    the summary: files, atlas, fits and their errors, seconds

``format=exr`` writes textures/, basis_brdfs.json and mesh_uv.obj/.mtl; ``gltf`` model.glb;
``ply`` mesh.ply; ``all`` everything.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import List, Sequence

import numpy as np

from svflash.brdf.options import BrdfModel
from svflash.io.outputs import atomic_path, write_text_atomic

__all__ = ["export_result"]

DILATION_TEXELS = 4


def _vertex_fields(state, model: BrdfModel, progress: bool) -> dict:
    """Per-vertex reflectance of the result (numpy, float64) and the GGX fits."""
    from svflash.export.pbr import fit_vertices, ggx_fits_of_basis, gltf_parameters, linear_blend_error, specular_albedo

    basis = state.basis.numpy()
    weights = state.weights.numpy()
    cutoff = model.cutoff
    fits = ggx_fits_of_basis(basis, cutoff)
    alpha, colour, error = fit_vertices(basis, weights, cutoff, progress=progress)
    basis_albedo = specular_albedo(basis, cutoff)                     # (B, C)
    fields = {
        "diffuse_albedo": weights @ basis[:, :, 0],
        "specular_albedo": weights @ basis_albedo,
        "alpha": alpha, "colour": colour, "fit_error": error,
        "linear_blend_error": linear_blend_error(basis, weights, fits, cutoff),
        "shading_normals": state.shading_normals().numpy(), "geometric_normals": state.geometric_normals().numpy(),
        "weights": weights,
    }
    fields["gltf"] = gltf_parameters(fields["diffuse_albedo"], colour, alpha, model.fresnel, model.ior)
    fields["material"] = _material(fields["diffuse_albedo"], fields["gltf"])
    return {"fields": fields, "fits": fits, "basis": basis, "cutoff": cutoff, "basis_specular_albedo": basis_albedo}


def _statistics(values: np.ndarray) -> dict:
    return {"mean": float(values.mean()), "p95": float(np.percentile(values, 95)), "max": float(values.max())}


def _write_ply(path: Path, state, fields: dict) -> None:
    import trimesh

    from svflash.io.images import linear_to_srgb

    mesh = trimesh.Trimesh(state.vertices.numpy(), state.faces.numpy(), process=False,
                           vertex_colors=np.round(linear_to_srgb(fields["diffuse_albedo"]) * 255).astype(np.uint8))
    columns = {"nx": fields["shading_normals"][:, 0], "ny": fields["shading_normals"][:, 1],
               "nz": fields["shading_normals"][:, 2]}
    columns.update({f"weight_{b}": w for b, w in enumerate(fields["weights"].T)})
    columns.update({f"diffuse_{c}": v for c, v in zip("rgb", fields["diffuse_albedo"].T)})
    columns.update({f"specular_{c}": v for c, v in zip("rgb", fields["specular_albedo"].T)})
    columns["roughness"] = fields["gltf"]["roughness"]
    for name, values in columns.items():
        mesh.vertex_attributes[name] = np.asarray(values, np.float32)
    with atomic_path(path) as temporary:
        mesh.export(str(temporary))


def _write_obj(path: Path, atlas, normals: np.ndarray, material: str) -> None:
    """Positions, OBJ texture coordinates (v up) and normals, one index per corner, using the
    material ``svflash`` of the MTL file named ``material`` (beside ``path``)."""
    lines = ["# svflash export: atlas mesh (texture coordinates with v up, OBJ convention; y up)",
             f"mtllib {material}"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in atlas.vertices]
    lines += [f"vt {u:.9g} {1.0 - v:.9g}" for u, v in atlas.uvs]
    lines += [f"vn {x:.7g} {y:.7g} {z:.7g}" for x, y, z in normals]
    lines += ["usemtl svflash"]
    lines += ["f " + " ".join(f"{i}/{i}/{i}" for i in face + 1) for face in atlas.faces]
    write_text_atomic(path, "\n".join(lines) + "\n")


def _write_mtl(path: Path, textures: dict) -> None:
    """The OBJ's material: the glTF material's maps (``textures``: role -> PNG path relative to
    ``path``'s folder) with the PBR extension of MTL (Pr/Pm roughness and metallic), which
    Blender's and most PBR importers read; Kd for the others."""
    lines = ["# svflash export: the glTF material as MTL (PBR extension: Pr roughness, Pm metallic)",
             "newmtl svflash", "Ka 0 0 0", "Kd 1 1 1", "Ks 0 0 0", "Pr 1", "Pm 1", "d 1", "illum 2",
             f"map_Kd {textures['base_colour']}", f"map_Pr {textures['roughness']}",
             f"map_Pm {textures['metallic']}", f"norm {textures['normal_tangent']}",
             f"map_Bump -bm 1 {textures['normal_tangent']}"]
    write_text_atomic(path, "\n".join(lines) + "\n")


def _bake(atlas, fields: dict, resolution: int) -> dict:
    """Texture maps ``(R, R, ...)`` of the per-vertex fields on the atlas."""
    from svflash.export.bake import dilate, interpolate, rasterize_uv, tangent_space, vertex_tangents
    from svflash.export.pbr import DIELECTRIC_F0

    source = atlas.source
    geometric = fields["geometric_normals"][source]
    tangents = vertex_tangents(atlas.vertices, atlas.faces, atlas.uvs, geometric)
    bitangents = np.cross(geometric / np.linalg.norm(geometric, axis=-1, keepdims=True), tangents[:, :3]) * \
        tangents[:, 3:]
    parts = {"diffuse_albedo": fields["diffuse_albedo"][source], "specular_albedo": fields["specular_albedo"][source],
             "shading": fields["shading_normals"][source], "normal": geometric, "tangent": tangents[:, :3],
             "bitangent": bitangents, "weights": fields["weights"][source], "colour": fields["colour"][source],
             "alpha": fields["alpha"][source, None]}
    material = fields["material"]
    parts.update({"base_colour": material["base_colour"][source], "metallic": material["metallic"][source, None],
                  "dielectric_f0": (np.full((len(source), 3), DIELECTRIC_F0) if material["dielectric_f0"] is None
                                    else material["dielectric_f0"][source])})
    names = list(parts)
    sizes = [parts[n].shape[1] for n in names]
    face_map, bary_map = rasterize_uv(atlas.uvs, atlas.faces, resolution, resolution)
    covered = face_map >= 0
    stacked = interpolate(np.concatenate([parts[n] for n in names], axis=1), atlas.faces, face_map, bary_map)
    stacked = dilate(stacked, covered, DILATION_TEXELS)
    maps = dict(zip(names, np.split(stacked, np.cumsum(sizes)[:-1], axis=-1)))
    flat = maps["shading"].reshape(-1, 3)
    valid = np.linalg.norm(flat, axis=-1) > 0
    tangent_normals = np.zeros_like(flat)
    tangent_normals[:, 2] = 1.0
    tangent_normals[valid] = tangent_space(flat[valid], maps["normal"].reshape(-1, 3)[valid],
                                           maps["tangent"].reshape(-1, 3)[valid],
                                           maps["bitangent"].reshape(-1, 3)[valid])
    shading = maps["shading"] / np.maximum(np.linalg.norm(maps["shading"], axis=-1, keepdims=True), 1e-20)
    maps["normal_tangent"] = tangent_normals.reshape(maps["shading"].shape)
    maps["normal_object"] = shading
    maps["covered"] = covered
    maps["metallic"] = maps["metallic"][..., 0]
    maps["vertex_tangents"] = tangents
    return maps


def _material(diffuse: np.ndarray, gltf: dict) -> dict:
    """glTF metallic-roughness values of svflash's diffuse ``(..., 3)`` and ``gltf`` (``gltf_parameters``'
    f0 ``(..., 3)`` and roughness ``(...)``): ``metallic_parameters``, with KHR_materials_specular's
    free dielectric F0 only where it lowers the mean error by more than ``SPECULAR_EXTENSION_GAIN``.
    Returns base_colour, metallic, roughness, dielectric_f0 (or None), error and
    error_without_extension (the arrays' shapes ``(..., 3)`` / ``(...)``)."""
    from svflash.export.pbr import SPECULAR_EXTENSION_GAIN, metallic_parameters

    core = metallic_parameters(diffuse, gltf["f0"], free_dielectric=False)
    extended = metallic_parameters(diffuse, gltf["f0"], free_dielectric=True)
    chosen = extended if core["error"].mean() - extended["error"].mean() > SPECULAR_EXTENSION_GAIN else core
    return {"base_colour": chosen["base_colour"], "metallic": chosen["metallic"], "roughness": gltf["roughness"],
            "dielectric_f0": chosen["dielectric_f0"] if chosen is extended else None, "error": chosen["error"],
            "error_without_extension": core["error"]}


def _gltf_textures(maps: dict, extension: bool):
    """The baked material maps as glb textures; the dielectric F0 map only with ``extension``."""
    from svflash.export.gltf import GltfTextures
    from svflash.export.pbr import DIELECTRIC_F0, MAX_DIELECTRIC_F0

    return GltfTextures(base_colour=np.clip(maps["base_colour"], 0.0, 1.0), roughness=maps["roughness"],
                        metallic=np.clip(maps["metallic"], 0.0, 1.0), normal_tangent=maps["normal_tangent"],
                        specular_colour=np.clip(maps["dielectric_f0"] / MAX_DIELECTRIC_F0, 0.0, 1.0) if extension
                        else None,
                        specular_factor=MAX_DIELECTRIC_F0 / DIELECTRIC_F0 if extension else None)


def _basis_materials(fitted: dict, model: BrdfModel) -> list:
    """Per basis, its own BRDF mapped to glTF (``_material``) and the mapping's error."""
    from svflash.export.pbr import gltf_parameters

    basis = fitted["basis"]
    diffuse = basis[:, :, 0]
    colour = np.stack([fit.colour for fit in fitted["fits"]])
    alpha = np.array([fit.alpha for fit in fitted["fits"]])
    gltf = gltf_parameters(diffuse, colour, alpha, model.fresnel, model.ior)
    material = _material(diffuse, gltf)
    return [{"base_colour": material["base_colour"][b].tolist(), "metallic": float(material["metallic"][b]),
             "roughness": float(material["roughness"][b]),
             "dielectric_f0": None if material["dielectric_f0"] is None else material["dielectric_f0"][b].tolist(),
             "relative_error": float(material["error"][b])} for b in range(len(basis))]


def _write_material_pngs(textures: Path, maps: dict) -> List[str]:
    """The material's maps as PNGs for the OBJ/MTL (base colour sRGB, the rest linear)."""
    from svflash.io.images import write_png

    images = {"base_colour": (maps["base_colour"], True), "metallic": (maps["metallic"], False),
              "roughness": (maps["roughness"], False),
              "normal_tangent": (0.5 * maps["normal_tangent"] + 0.5, False)}
    for name, (values, srgb) in images.items():
        write_png(textures / f"{name}.png", values, srgb=srgb)
    return [f"textures/{name}.png" for name in images]


def _write_basis(path: Path, fitted: dict, model: BrdfModel) -> None:
    import torch

    from svflash.io.result import basis_document, write_basis_document

    document = basis_document(torch.as_tensor(fitted["basis"]), model.fresnel, model.ior, model.cutoff_degrees)
    for entry, fit, value in zip(document["basis"], fitted["fits"], fitted["basis_specular_albedo"]):
        entry["specular_albedo"] = value.tolist()
        entry["ggx"] = {"alpha": fit.alpha, "roughness": fit.roughness, "colour": fit.colour.tolist(),
                        "relative_rms_error": fit.error}
    document["ggx_fit"] = ("k * D_GGX(theta_h; alpha) least squares on the co-located rendered lobe "
                           "s * G / (4 cos theta_h), theta_h <= cutoff; glTF roughness = sqrt(alpha)")
    write_basis_document(path, document)


def _in_export_frame(state, rotation: np.ndarray):
    """``state`` with its positions and shading normals turned by ``rotation`` ``(3, 3)``."""
    import torch

    turn = torch.as_tensor(rotation, dtype=state.vertices.dtype)
    return state.replace(vertices=state.vertices @ turn.T,
                         normals=None if state.normals is None else state.normals @ turn.T)


def export_result(result: str | Path, out: str | Path, formats: set, resolution: int = 1024,
                  progress: bool = False, up: Sequence[float] = (0.0, 0.0, 1.0)) -> dict:
    """Export a result directory; returns the summary (see the module docstring)."""
    import torch

    from svflash.export.atlas import build_atlas
    from svflash.export.frame import up_to_y_rotation
    from svflash.export.gltf import write_glb
    from svflash.io.images import write_exr
    from svflash.io.result import ResultError, load_result

    started = time.perf_counter()
    rotation = up_to_y_rotation(up)
    state, _ = load_result(result, dtype=torch.float64)
    if state.basis is None or state.weights is None:
        raise ResultError(f"{result}: needs basis.json and per-vertex weights in mesh.ply (a finished `svflash run`)")
    state = _in_export_frame(state, rotation)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = BrdfModel.of(state)
    fitted = _vertex_fields(state, model, progress)
    fields = fitted["fields"]
    files: List[str] = []
    summary = {"result": str(result), "out": str(out), "resolution": resolution, "vertices": state.num_vertices,
               "faces": int(state.faces.shape[0]), "num_basis": int(fitted["basis"].shape[0]),
               "frame": {"up": [float(v) for v in up], "rotation": rotation.tolist(),
                         "meaning": "export position = rotation @ capture position; up becomes +y"},
               "basis_fits": [{"alpha": f.alpha, "roughness": f.roughness, "colour": f.colour.tolist(),
                               "relative_rms_error": f.error} for f in fitted["fits"]],
               "vertex_fit_error": _statistics(fields["fit_error"]),
               "linear_blend_error": _statistics(fields["linear_blend_error"])}
    if formats & {"exr", "gltf"}:
        atlas = build_atlas(state.vertices.numpy(), state.faces.numpy(), resolution)
        maps = _bake(atlas, fields, resolution)
        maps["roughness"] = np.sqrt(np.clip(maps["alpha"][..., 0], 0.0, 1.0))
        summary["atlas"] = {"vertices": len(atlas.vertices), "coverage": float(maps["covered"].mean()),
                            "dilation_texels": DILATION_TEXELS}
    material = fields["material"]
    summary["material"] = {
        "metallic": _statistics(material["metallic"]), "mapping_error": _statistics(material["error"]),
        "mapping_error_without_specular_extension": _statistics(material["error_without_extension"]),
        "specular_extension": material["dielectric_f0"] is not None,
        "per_basis": _basis_materials(fitted, model)}
    if "exr" in formats:
        textures = out / "textures"
        for name in ("diffuse_albedo", "specular_albedo", "normal_tangent", "normal_object"):
            write_exr(textures / f"{name}.exr", maps[name])
            files.append(f"textures/{name}.exr")
        write_exr(textures / "roughness.exr", maps["roughness"])
        files.append("textures/roughness.exr")
        for b in range(maps["weights"].shape[-1]):
            write_exr(textures / f"weight_{b}.exr", maps["weights"][..., b])
            files.append(f"textures/weight_{b}.exr")
        pngs = _write_material_pngs(textures, maps)
        _write_basis(out / "basis_brdfs.json", fitted, model)
        _write_mtl(out / "mesh_uv.mtl", {Path(png).stem: png for png in pngs})
        _write_obj(out / "mesh_uv.obj", atlas, fields["geometric_normals"][atlas.source], "mesh_uv.mtl")
        files += pngs + ["basis_brdfs.json", "mesh_uv.obj", "mesh_uv.mtl"]
    if "gltf" in formats:
        textures_gltf = _gltf_textures(maps, material["dielectric_f0"] is not None)
        normals = fields["geometric_normals"][atlas.source]
        write_glb(out / "model.glb", atlas.vertices, atlas.faces, normals / np.linalg.norm(normals, axis=-1,
                                                                                          keepdims=True),
                  maps["vertex_tangents"], atlas.uvs, textures_gltf)
        summary["gltf"] = {"specular_color_factor": textures_gltf.specular_factor,
                           "extensions": (["KHR_materials_specular"] if textures_gltf.specular_colour is not None
                                          else [])}
        files.append("model.glb")
    if "ply" in formats:
        _write_ply(out / "mesh.ply", state, fields)
        files.append("mesh.ply")
    summary["files"] = files
    summary["seconds"] = time.perf_counter() - started
    return summary
