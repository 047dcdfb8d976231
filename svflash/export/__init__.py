"""svflash.export: a result as textures, glTF 2.0 and per-vertex PLY (``svflash export``).

- :mod:`~svflash.export.atlas`: the UV atlas (xatlas).
- :mod:`~svflash.export.bake`: per-vertex fields baked into textures (UV-space triangle fill,
  dilation past chart edges, glTF tangent frames and tangent-space normals).
- :mod:`~svflash.export.pbr`: GGX fits of the tabulated basis NDFs, per-vertex blends and the
  mapping to glTF's metallic-roughness + KHR_materials_specular (and their errors).
- :mod:`~svflash.export.gltf`: the .glb writer (pygltflib).
- :mod:`~svflash.export.writer`: :func:`export_result`, what ``svflash export`` (``svflash.commands.export``) writes.
"""
