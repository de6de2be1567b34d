"""Vertex colours and the materials that show them, shared by the scan's points and the results.

Scans and the core's PLY files hold 8-bit sRGB colours. They go into a `BYTE_COLOR` attribute
through its `color_srgb` values, which Blender stores as sRGB and hands to shaders as linear, so
renders match the photos; written as plain floats into a linear attribute they would come out
washed out.
"""

from __future__ import annotations

import bpy
import numpy as np

COLOR_ATTR = "Col"


def add_color_attribute(mesh: bpy.types.Mesh, srgb: np.ndarray) -> bpy.types.Attribute:
    """A per-vertex colour attribute from (N, 3) or (N, 4) sRGB values in [0, 1]."""
    rgba = np.ones((len(srgb), 4), np.float32)
    rgba[:, :srgb.shape[1]] = srgb
    attribute = mesh.color_attributes.new(COLOR_ATTR, "BYTE_COLOR", "POINT")
    attribute.data.foreach_set("color_srgb", rgba.ravel())
    return attribute


def color_attribute_material(name: str, emission: bool = False) -> bpy.types.Material:
    """A material showing the mesh's colour attribute: lit (results) or as captured (scan points,
    whose colours already hold the room's light)."""
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender < 5 creates materials without nodes
        mat.use_nodes = True
    tree = mat.node_tree
    attr = tree.nodes.new("ShaderNodeVertexColor")
    attr.layer_name = COLOR_ATTR
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    if emission:
        shader = tree.nodes.new("ShaderNodeEmission")
        tree.links.new(attr.outputs["Color"], shader.inputs["Color"])
        output = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
        tree.links.new(shader.outputs["Emission"], output.inputs["Surface"])
        tree.nodes.remove(bsdf)
    else:
        tree.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
        bsdf.inputs["Roughness"].default_value = 0.8
    return mat
