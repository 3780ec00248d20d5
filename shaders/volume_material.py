"""The volume material: a transfer function as an editable colour ramp, built-in nodes only.

Attribute "density" (the voxel value in the volume's units) -> Map Range to the TF domain ->
Color Ramp. Emission = ramp colour x alpha x emission scale; absorption density = alpha x
density scale. No OSL, so Cycles and EEVEE render it on every device.
"""

import bpy

from ..addon.element_colours import Ramp
from ..addon.transfer import TransferFunction

GRID_NAME = "density"


def _set_ramp(ramp, tf: TransferFunction):
    elements = ramp.color_ramp.elements
    while len(elements) > 1:
        elements.remove(elements[-1])
    first_pos, first_col = tf.points[0]
    elements[0].position = first_pos
    elements[0].color = first_col
    for pos, col in tf.points[1:]:
        element = elements.new(pos)
        element.color = col
    ramp.color_ramp.interpolation = "LINEAR"


def build_volume_material(tf: TransferFunction, name: str = "PVRT Volume") -> bpy.types.Material:
    """A new material whose volume output renders ``tf`` over grid ``density``."""
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):  # 5.0 gives every material a node tree
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    n = nt.nodes.new
    attr = n("ShaderNodeAttribute")
    attr.attribute_name = GRID_NAME
    attr.attribute_type = "GEOMETRY"
    remap = n("ShaderNodeMapRange")
    remap.name = "TF Domain"
    remap.inputs["From Min"].default_value = tf.domain[0]
    remap.inputs["From Max"].default_value = tf.domain[1]
    remap.clamp = True
    ramp = n("ShaderNodeValToRGB")
    ramp.name = RAMP_NODE
    _set_ramp(ramp, tf)
    emit_strength = n("ShaderNodeMath")
    emit_strength.operation = "MULTIPLY"
    emit_strength.inputs[1].default_value = tf.emission_scale
    emit_strength.name = "Emission Scale"
    absorb_density = n("ShaderNodeMath")
    absorb_density.operation = "MULTIPLY"
    absorb_density.inputs[1].default_value = tf.density_scale
    absorb_density.name = "Density Scale"
    emission = n("ShaderNodeEmission")
    absorption = n("ShaderNodeVolumeAbsorption")
    absorption.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    add = n("ShaderNodeAddShader")
    out = n("ShaderNodeOutputMaterial")
    links = nt.links
    links.new(attr.outputs["Fac"], remap.inputs["Value"])
    links.new(remap.outputs["Result"], ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], emission.inputs["Color"])
    links.new(ramp.outputs["Alpha"], emit_strength.inputs[0])
    links.new(emit_strength.outputs["Value"], emission.inputs["Strength"])
    links.new(ramp.outputs["Alpha"], absorb_density.inputs[0])
    links.new(absorb_density.outputs["Value"], absorption.inputs["Density"])
    links.new(emission.outputs["Emission"], add.inputs[0])
    links.new(absorption.outputs["Volume"], add.inputs[1])
    links.new(add.outputs["Shader"], out.inputs["Volume"])
    for i, node in enumerate((attr, remap, ramp, emit_strength, emission, add, out)):
        node.location = (220 * i - 700, 0)
    absorb_density.location = (180, -220)
    absorption.location = (400, -220)
    mat["pvrt_tf"] = tf.name
    return mat


# ----------------------------------------------------------------------------- the ramp
RAMP_NODE = "Transfer Function"


def transfer_ramp(mat):
    """The material's "Transfer Function" Color Ramp node, or None."""
    tree = getattr(mat, "node_tree", None)
    node = tree.nodes.get(RAMP_NODE) if tree is not None else None
    return node if node is not None and node.bl_idname == "ShaderNodeValToRGB" else None


def volume_ramp_node(volume_obj):
    """The Transfer Function ramp of the volume object's first material, or None."""
    mats = [m for m in volume_obj.data.materials if m is not None] if volume_obj else []
    return transfer_ramp(mats[0]) if mats else None


def _scale(tree, name: str) -> float:
    node = tree.nodes.get(name)
    return float(node.inputs[1].default_value) if node is not None else 1.0


def read_ramp(node) -> Ramp:
    """The ramp of a Transfer Function node: positions, alphas, colours, mode and scales."""
    ramp = node.color_ramp
    tree = node.id_data
    elements = list(ramp.elements)
    return Ramp(tuple(e.position for e in elements), tuple(e.color[3] for e in elements),
                tuple(tuple(e.color[:3]) for e in elements), ramp.interpolation,
                ramp.color_mode, _scale(tree, "Emission Scale"), _scale(tree, "Density Scale"))


def element_colours(node) -> tuple:
    """The ramp's element colours as a tuple of (r, g, b) (cheap: for change checks)."""
    return tuple(tuple(e.color[:3]) for e in node.color_ramp.elements)


def set_element_colours(node, colours) -> None:
    """Set the ramp's element colours (E, 3); the alphas stay."""
    elements = node.color_ramp.elements
    if len(colours) != len(elements):
        raise ValueError(f"{len(colours)} colours for a ramp of {len(elements)} elements")
    for element, c in zip(elements, colours):
        element.color = (float(c[0]), float(c[1]), float(c[2]), element.color[3])
