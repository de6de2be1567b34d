"""Vertex colours and the materials that show them, shared by the scan's points and the results.

Scans and the core's PLY files hold 8-bit sRGB colours. They go into a `BYTE_COLOR` attribute
through its `color_srgb` values, which Blender stores as sRGB and hands to shaders as linear, so
renders match the photos; written as plain floats into a linear attribute they would come out
washed out.

A completed mesh also says per vertex what the scan saw (`observed` 1) and what the completion
made up (0), with a `confidence`. The results' material can tint the made-up part: its colour is
mixed towards TINT_COLOR by (1 - observed) times the value of one node, which
`set_completed_tint` switches, so showing or hiding the tint is one value change, no rebuild.
"""

from __future__ import annotations

import bpy
import numpy as np

COLOR_ATTR = "Col"
OBSERVED_ATTR = "observed"
CONFIDENCE_ATTR = "confidence"
TINT_NODE = "O2R completed tint"  # a Value node: TINT_STRENGTH while the tint shows, else 0
TINT_COLOR = (1.0, 0.05, 0.55, 1.0)  # magenta, as the sketches: no scan colour is this saturated
TINT_STRENGTH = 0.7  # of the tint over the vertex colour, so the made-up part's own colours still show


def add_color_attribute(mesh: bpy.types.Mesh, srgb: np.ndarray) -> bpy.types.Attribute:
    """A per-vertex colour attribute from (N, 3) or (N, 4) sRGB values in [0, 1]."""
    rgba = np.ones((len(srgb), 4), np.float32)
    rgba[:, :srgb.shape[1]] = srgb
    attribute = mesh.color_attributes.new(COLOR_ATTR, "BYTE_COLOR", "POINT")
    attribute.data.foreach_set("color_srgb", rgba.ravel())
    return attribute


def add_vertex_values(mesh: bpy.types.Mesh, values: dict[str, np.ndarray]) -> None:
    """Float attributes on the points, one per name (the PLY's `observed`, `confidence`)."""
    for name, array in values.items():
        mesh.attributes.new(name, "FLOAT", "POINT").data.foreach_set("value", np.asarray(array, np.float32))


def color_attribute_material(name: str, emission: bool = False, tint: bool = False) -> bpy.types.Material:
    """A material showing the mesh's colour attribute: lit (results) or as captured (scan points,
    whose colours already hold the room's light); with `tint`, the made-up part can be tinted
    (`set_completed_tint`)."""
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
        color = _tinted(tree, attr.outputs["Color"]) if tint else attr.outputs["Color"]
        tree.links.new(color, bsdf.inputs["Base Color"])
        bsdf.inputs["Roughness"].default_value = 0.8
    return mat


def _tinted(tree: bpy.types.NodeTree, color: bpy.types.NodeSocket) -> bpy.types.NodeSocket:
    """`color` mixed towards TINT_COLOR by (1 - observed) * the TINT_NODE's value (0: off)."""
    observed = tree.nodes.new("ShaderNodeAttribute")
    observed.attribute_name = OBSERVED_ATTR
    made_up = tree.nodes.new("ShaderNodeMath")
    made_up.operation = "SUBTRACT"
    made_up.inputs[0].default_value = 1.0
    tree.links.new(observed.outputs["Fac"], made_up.inputs[1])
    switch = tree.nodes.new("ShaderNodeValue")
    switch.name = switch.label = TINT_NODE
    switch.outputs[0].default_value = 0.0
    factor = tree.nodes.new("ShaderNodeMath")
    factor.operation = "MULTIPLY"
    tree.links.new(made_up.outputs[0], factor.inputs[0])
    tree.links.new(switch.outputs[0], factor.inputs[1])
    mix = tree.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    tree.links.new(factor.outputs[0], mix.inputs["Factor"])
    tree.links.new(color, mix.inputs[6])  # the colour sockets A and B (float and vector ones come first)
    mix.inputs[7].default_value = TINT_COLOR
    return mix.outputs[2]


def set_completed_tint(shown: bool) -> int:
    """Show or hide the made-up part's tint in every tinting material; returns how many."""
    switches = [m.node_tree.nodes[TINT_NODE] for m in bpy.data.materials
                if m.node_tree is not None and TINT_NODE in m.node_tree.nodes]
    for node in switches:
        node.outputs[0].default_value = TINT_STRENGTH if shown else 0.0
    return len(switches)
