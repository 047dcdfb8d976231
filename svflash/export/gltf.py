"""A binary glTF 2.0 (.glb) of the atlas mesh with metallic-roughness PBR textures (pygltflib).

One mesh, one primitive: ``POSITION``, ``NORMAL`` (the mesh's smooth geometric normals),
``TANGENT`` (see :func:`svflash.export.bake.vertex_tangents`), ``TEXCOORD_0``, uint32
indices, in the exports' y-up frame (:mod:`svflash.export.frame`). One material:
``baseColorTexture`` (sRGB PNG), ``metallicRoughnessTexture`` (linear PNG, G = roughness,
B = metallic), ``normalTexture`` (tangent space, linear PNG) and, only where it helps,
``KHR_materials_specular`` (``specularColorFactor`` 2 × ``specularColorTexture``, sRGB PNG:
glTF's dielectric F0 is 0.04 times their product, so at most 0.08). Images are embedded in the
binary chunk. The mapping from svflash's BRDF is documented in :mod:`svflash.export.pbr`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

__all__ = ["GltfTextures", "write_glb"]

ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
FLOAT, UNSIGNED_INT = 5126, 5125
LINEAR, LINEAR_MIPMAP_LINEAR, CLAMP_TO_EDGE = 9729, 9987, 33071


@dataclass(frozen=True)
class GltfTextures:
    """Linear float textures ``(H, W, ...)`` to encode (values in [0, 1] unless stated).

    Attributes:
        base_colour: ``(H, W, 3)``. roughness, metallic: ``(H, W)``.
        normal_tangent: ``(H, W, 3)`` unit vectors in [-1, 1].
        specular_colour: ``(H, W, 3)`` dielectric F0 / (0.04 · specular_factor), or None: no
            KHR_materials_specular (the dielectric F0 is glTF's 0.04).
        specular_factor: the scalar ``specularColorFactor`` (None without the extension).
    """
    base_colour: np.ndarray
    roughness: np.ndarray
    metallic: np.ndarray
    normal_tangent: np.ndarray
    specular_colour: Optional[np.ndarray] = None
    specular_factor: Optional[float] = None


class _Blob:
    """The binary chunk: 4-byte aligned pieces, each one buffer view."""

    def __init__(self, gltf):
        self.gltf = gltf
        self.data = bytearray()

    def add(self, payload: bytes, target=None) -> int:
        from pygltflib import BufferView

        while len(self.data) % 4:
            self.data.append(0)
        self.gltf.bufferViews.append(BufferView(buffer=0, byteOffset=len(self.data), byteLength=len(payload),
                                                target=target))
        self.data.extend(payload)
        return len(self.gltf.bufferViews) - 1

    def accessor(self, array: np.ndarray, kind: str, target=ARRAY_BUFFER, bounds: bool = False) -> int:
        from pygltflib import Accessor

        component = UNSIGNED_INT if array.dtype == np.uint32 else FLOAT
        view = self.add(np.ascontiguousarray(array).tobytes(), target)
        self.gltf.accessors.append(Accessor(
            bufferView=view, componentType=component, count=len(array), type=kind,
            min=array.min(axis=0).tolist() if bounds else None, max=array.max(axis=0).tolist() if bounds else None))
        return len(self.gltf.accessors) - 1


def _texture(gltf, blob: _Blob, png: bytes) -> int:
    from pygltflib import Image, Texture

    view = blob.add(png)
    gltf.images.append(Image(bufferView=view, mimeType="image/png"))
    gltf.textures.append(Texture(sampler=0, source=len(gltf.images) - 1))
    return len(gltf.textures) - 1


def write_glb(path: str | Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, tangents: np.ndarray,
              uvs: np.ndarray, textures: GltfTextures) -> None:
    """Write the .glb.

    Args:
        vertices: ``(V, 3)``; faces: ``(F, 3)``; normals: ``(V, 3)`` unit; tangents: ``(V, 4)``;
        uvs: ``(V, 2)`` glTF convention; textures: the encoded material.
    """
    from pygltflib import (
        GLTF2,
        Asset,
        Attributes,
        Buffer,
        Material,
        Mesh,
        Node,
        NormalMaterialTexture,
        PbrMetallicRoughness,
        Primitive,
        Sampler,
        Scene,
        TextureInfo,
    )

    from svflash.io.images import encode_png

    gltf = GLTF2(asset=Asset(version="2.0", generator="svflash export"))
    blob = _Blob(gltf)
    indices = blob.accessor(faces.reshape(-1).astype(np.uint32), "SCALAR", ELEMENT_ARRAY_BUFFER, bounds=False)
    attributes = Attributes(
        POSITION=blob.accessor(vertices.astype(np.float32), "VEC3", bounds=True),
        NORMAL=blob.accessor(normals.astype(np.float32), "VEC3"),
        TANGENT=blob.accessor(tangents.astype(np.float32), "VEC4"),
        TEXCOORD_0=blob.accessor(uvs.astype(np.float32), "VEC2"))
    gltf.samplers.append(Sampler(magFilter=LINEAR, minFilter=LINEAR_MIPMAP_LINEAR, wrapS=CLAMP_TO_EDGE,
                                 wrapT=CLAMP_TO_EDGE))
    height, width = textures.roughness.shape
    packed = np.stack([np.ones((height, width)), textures.roughness, textures.metallic], axis=-1)
    base = _texture(gltf, blob, encode_png(textures.base_colour, srgb=True))
    metallic_roughness = _texture(gltf, blob, encode_png(packed, srgb=False))
    normal = _texture(gltf, blob, encode_png(0.5 * textures.normal_tangent + 0.5, srgb=False))
    extensions = {}
    if textures.specular_colour is not None:
        specular = _texture(gltf, blob, encode_png(textures.specular_colour, srgb=True))
        extensions = {"KHR_materials_specular": {
            "specularFactor": 1.0, "specularColorFactor": [float(textures.specular_factor)] * 3,
            "specularColorTexture": {"index": specular}}}
    gltf.materials.append(Material(
        name="svflash",
        pbrMetallicRoughness=PbrMetallicRoughness(baseColorTexture=TextureInfo(index=base), metallicFactor=1.0,
                                                  roughnessFactor=1.0,
                                                  metallicRoughnessTexture=TextureInfo(index=metallic_roughness)),
        normalTexture=NormalMaterialTexture(index=normal, scale=1.0), extensions=extensions))
    gltf.extensionsUsed = list(extensions)
    gltf.meshes.append(Mesh(name="svflash", primitives=[Primitive(attributes=attributes, indices=indices,
                                                                  material=0)]))
    gltf.nodes.append(Node(mesh=0, name="svflash"))
    gltf.scenes.append(Scene(nodes=[0]))
    gltf.scene = 0
    gltf.buffers.append(Buffer(byteLength=len(blob.data)))
    gltf.set_binary_blob(bytes(blob.data))
    from svflash.io.outputs import atomic_path

    with atomic_path(path) as temporary:
        gltf.save_binary(str(temporary))
