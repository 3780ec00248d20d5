"""Node trees of the recoloured surface: display material, GPU per-pixel SH material, and the
Geometry Nodes group of the native scene-camera path. Built-in nodes only (no OSL, no Python
at render time), so Cycles and EEVEE render them on any machine, with or without the add-on.

All three share one output stage, premultiplied RGBA ``(rgb, a)`` composited over whatever is
behind: ``Emission(rgb) + Transparent(1 - a)``. The colour already contains the whole volume
behind the surface (the ray does not change after it leaves it), so rays that passed through
the surface once must not pick it up again: in Cycles a Light Path "Transparent Depth > 0"
switch makes the surface fully transparent for them; in EEVEE the material is blended with
"transparency overlap" off, so only the front-most layer of the mesh is drawn.

SH basis in nodes: the same Cartesian recurrences as ``addon/sh.py`` (real orthonormal SH,
``k = l*l + l + m``, no Condon-Shortley phase), unrolled into Math nodes with every constant
folded, from the x, y, z of a unit direction.
"""

from __future__ import annotations

import math

import bpy

from ..addon import recolour

COLOR_ATTRIBUTE = "pvrt_color"
DISPLAY_MATERIAL = "PVRT Display"
NATIVE_GROUP = "PVRT Native SH{K}"
GPU_MATERIAL = "PVRT GPU SH{K}"
NATIVE_VERSION = 5
#: Inputs of the native group (and object properties read by the GPU material) holding the
#: model frame's columns: see ``live.set_model_frame``.
NATIVE_FRAME_INPUTS = ("Frame X", "Frame Y", "Frame Z")
FRAME_PROPERTIES = ("pvrt_frame_x", "pvrt_frame_y", "pvrt_frame_z")


class NodeMath:
    """Emit Math nodes into ``tree`` for expressions over sockets and constants.

    Values are Python floats (folded at build time) or output sockets.
    """

    def __init__(self, tree, x0: float = 0.0, y0: float = 0.0):
        self.tree = tree
        self.count = 0
        self.x0, self.y0 = x0, y0

    def node(self, idname: str, **props):
        node = self.tree.nodes.new(idname)
        for key, value in props.items():
            setattr(node, key, value)
        node.location = (self.x0 + 160 * (self.count // 40), self.y0 - 60 * (self.count % 40))
        node.hide = True
        self.count += 1
        return node

    def _set(self, socket, value):
        if isinstance(value, (int, float)):
            socket.default_value = float(value)
        else:
            self.tree.links.new(value, socket)

    def op(self, operation: str, *args):
        node = self.node("ShaderNodeMath", operation=operation)
        for i, a in enumerate(args):
            self._set(node.inputs[i], a)
        return node.outputs[0]

    def socket(self, v):
        """An output socket for ``v`` (a Value node for a constant)."""
        if not self.const(v):
            return v
        node = self.node("ShaderNodeValue")
        node.outputs[0].default_value = float(v)
        return node.outputs[0]

    @staticmethod
    def const(v):
        return isinstance(v, (int, float))

    def mul(self, a, b):
        if self.const(a) and self.const(b):
            return float(a) * float(b)
        if self.const(b):
            a, b = b, a
        if self.const(a):
            if a == 0.0:
                return 0.0
            if a == 1.0:
                return b
        return self.op("MULTIPLY", a, b)

    def add(self, a, b):
        if self.const(a) and self.const(b):
            return float(a) + float(b)
        if self.const(a) and a == 0.0:
            return b
        if self.const(b) and b == 0.0:
            return a
        return self.op("ADD", a, b)

    def madd(self, a, b, c):
        """``a * b + c``."""
        if self.const(a) and self.const(b):
            return self.add(float(a) * float(b), c)
        if (self.const(a) and a == 0.0) or (self.const(b) and b == 0.0):
            return c
        if self.const(c) and c == 0.0:
            return self.mul(a, b)
        return self.op("MULTIPLY_ADD", a, b, c)

    def sub(self, a, b):
        if self.const(b):
            return self.add(a, -float(b))
        return self.op("SUBTRACT", a, b)


def sh_basis_nodes(nm: NodeMath, x, y, z, L: int) -> list:
    """The ``(L+1)**2`` real SH of unit direction ``(x, y, z)`` as sockets/constants."""
    re, im = [1.0], [0.0]
    for m in range(1, L + 1):
        re.append(nm.sub(nm.mul(x, re[m - 1]), nm.mul(y, im[m - 1])))
        im.append(nm.madd(x, im[m - 1], nm.mul(y, re[m - 1])))
    out = [0.0] * ((L + 1) ** 2)
    prev2 = [0.0] * (L + 1)
    prev1 = [0.0] * (L + 1)
    sectoral = 0.5 / math.sqrt(math.pi)
    s2 = math.sqrt(2.0)
    for l in range(L + 1):
        cur = [0.0] * (l + 1)
        for m in range(l - 1):
            a = math.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
            b = math.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
            # a * (z * prev1 - b * prev2)
            cur[m] = nm.madd(nm.mul(z, prev1[m]), a, nm.mul(prev2[m], -a * b))
        if l >= 1:
            cur[l - 1] = nm.mul(z, math.sqrt(2.0 * l + 1.0) * prev1[l - 1])
            sectoral *= math.sqrt((2.0 * l + 1.0) / (2.0 * l))
        cur[l] = sectoral
        centre = l * l + l
        out[centre] = cur[0]
        for m in range(1, l + 1):
            q = nm.mul(cur[m], s2)
            out[centre + m] = nm.mul(q, re[m])
            out[centre - m] = nm.mul(q, im[m])
        prev2, prev1 = prev1, cur + [0.0] * (L - l)
    return out


# ---------------------------------------------------------------------- output stage
def _output_stage(nt, rgb_socket, alpha_socket, x: float = 0.0):
    """Premultiplied ``rgb``/``alpha`` over the background; returns the output node."""
    n, links = nt.nodes.new, nt.links
    clamp_a = n("ShaderNodeClamp")
    clamp_a.location = (x, -200)
    links.new(alpha_socket, clamp_a.inputs["Value"])
    one_minus = n("ShaderNodeMath")
    one_minus.operation = "SUBTRACT"
    one_minus.inputs[0].default_value = 1.0
    one_minus.location = (x + 180, -200)
    links.new(clamp_a.outputs[0], one_minus.inputs[1])
    rgb_clamp = n("ShaderNodeVectorMath")
    rgb_clamp.operation = "MAXIMUM"
    rgb_clamp.inputs[1].default_value = (0.0, 0.0, 0.0)
    rgb_clamp.location = (x, 0)
    links.new(rgb_socket, rgb_clamp.inputs[0])
    emission = n("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    emission.location = (x + 360, 0)
    links.new(rgb_clamp.outputs["Vector"], emission.inputs["Color"])
    transparent = n("ShaderNodeBsdfTransparent")
    transparent.location = (x + 360, -200)
    links.new(one_minus.outputs[0], transparent.inputs["Color"])
    add = n("ShaderNodeAddShader")
    add.location = (x + 540, -60)
    links.new(emission.outputs[0], add.inputs[0])
    links.new(transparent.outputs[0], add.inputs[1])
    # Rays that already went through the surface see only what is behind it (Cycles).
    light_path = n("ShaderNodeLightPath")
    light_path.location = (x + 360, -420)
    passed = n("ShaderNodeMath")
    passed.operation = "GREATER_THAN"
    passed.inputs[1].default_value = 0.5
    passed.location = (x + 540, -420)
    links.new(light_path.outputs["Transparent Depth"], passed.inputs[0])
    through = n("ShaderNodeBsdfTransparent")
    through.location = (x + 540, -260)
    mix = n("ShaderNodeMixShader")
    mix.location = (x + 720, -60)
    links.new(passed.outputs[0], mix.inputs[0])
    links.new(add.outputs[0], mix.inputs[1])
    links.new(through.outputs[0], mix.inputs[2])
    out = n("ShaderNodeOutputMaterial")
    out.location = (x + 900, -60)
    links.new(mix.outputs[0], out.inputs["Surface"])
    return out


def _new_material(name: str) -> bpy.types.Material:
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    mat.node_tree.nodes.clear()
    # EEVEE: blended, front-most layer only (the colour already holds what is behind).
    for attr, value in (("surface_render_method", "BLENDED"), ("blend_method", "BLEND"),
                        ("use_transparency_overlap", False), ("show_transparent_back", False),
                        ("use_backface_culling", True)):
        if hasattr(mat, attr):
            try:
                setattr(mat, attr, value)
            except (TypeError, AttributeError):
                pass
    return mat


def build_display_material(name: str = DISPLAY_MATERIAL) -> bpy.types.Material:
    """Material showing colour attribute ``pvrt_color`` (premultiplied RGBA) as emission + alpha."""
    mat = bpy.data.materials.get(name)
    if mat is not None and mat.get("pvrt_role") == "display":
        return mat
    mat = _new_material(name)
    nt = mat.node_tree
    attr = nt.nodes.new("ShaderNodeAttribute")
    attr.attribute_type = "GEOMETRY"
    attr.attribute_name = COLOR_ATTRIBUTE
    attr.location = (-250, 0)
    _output_stage(nt, attr.outputs["Vector"], attr.outputs["Alpha"])
    mat["pvrt_role"] = "display"
    return mat


def _weighted_sum(nm: NodeMath, basis: list, components: list):
    """``sum_k components[k] * basis[k]`` over sockets/constants."""
    total = 0.0
    for b, c in zip(basis, components):
        total = nm.madd(c, b, total)
    return total


def build_gpu_material(K: int, channels: int = 4, prefix: str | None = None):
    """Per-pixel SH material for ``K`` (9 or 16) coefficients in packed colour attributes.

    The basis is evaluated from the Geometry node's Incoming vector (surface to viewer,
    world space: exactly this module's direction convention), per pixel, exact perspective,
    taken into object space and then into the model frame (the object's properties
    :data:`FRAME_PROPERTIES`, as the native group's inputs).
    Returns ``(material, plan)``; when ``plan['ok']`` is False (too many attributes) no
    material is made and ``material`` is None.
    """
    plan = recolour.gpu_plan(K, channels)
    if not plan["ok"]:
        return None, plan
    existing = bpy.data.materials.get(GPU_MATERIAL.format(K=K))
    if existing is not None and existing.get("pvrt_role") == "gpu" and \
            existing.get("pvrt_prefix", "") == (prefix or "") and \
            existing.get("pvrt_attributes") == plan["attributes"] and \
            existing.get("pvrt_version") == NATIVE_VERSION:
        return existing, plan
    _retire(existing)
    L = int(round(math.sqrt(K))) - 1
    names = recolour.packed_attribute_names(K, channels, prefix)
    mat = _new_material(GPU_MATERIAL.format(K=K))
    mat["pvrt_prefix"] = prefix or ""
    mat["pvrt_version"] = NATIVE_VERSION
    nt = mat.node_tree
    geo = nt.nodes.new("ShaderNodeNewGeometry")
    geo.location = (-2300, 0)
    to_local = nt.nodes.new("ShaderNodeVectorTransform")
    to_local.vector_type, to_local.convert_from, to_local.convert_to = "VECTOR", "WORLD", "OBJECT"
    to_local.location = (-2140, 0)
    nt.links.new(geo.outputs["Incoming"], to_local.inputs[0])
    columns = []
    for axis, name in enumerate(FRAME_PROPERTIES):
        attr = nt.nodes.new("ShaderNodeAttribute")
        attr.attribute_type, attr.attribute_name = "OBJECT", name
        attr.location = (-2140, -200 - 160 * axis)
        columns.append(attr.outputs["Vector"])
    framed = _frame_nodes(nt, to_local.outputs[0], columns, x=-1960, y=0)
    norm = nt.nodes.new("ShaderNodeVectorMath")
    norm.operation = "NORMALIZE"
    norm.location = (-1420, 0)
    nt.links.new(framed, norm.inputs[0])
    sep = nt.nodes.new("ShaderNodeSeparateXYZ")
    sep.location = (-1260, 0)
    nt.links.new(norm.outputs["Vector"], sep.inputs[0])
    nm = NodeMath(nt, -1100, 400)
    basis = sh_basis_nodes(nm, sep.outputs["X"], sep.outputs["Y"], sep.outputs["Z"], L)
    sums = []
    for c in range(min(channels, 4)):
        chunks = plan["alpha_chunks"] if c == 3 else plan["rgb_chunks"]
        kmax = plan["alpha_coefficients"] if c == 3 else K
        comps = []
        for j in range(chunks):
            a = nm.node("ShaderNodeAttribute", attribute_type="GEOMETRY",
                        attribute_name=names[c][j])
            sx = nm.node("ShaderNodeSeparateXYZ")
            nt.links.new(a.outputs["Vector"], sx.inputs[0])
            comps += [sx.outputs["X"], sx.outputs["Y"], sx.outputs["Z"], a.outputs["Alpha"]]
        sums.append(_weighted_sum(nm, basis[:kmax], comps[:kmax]))
    while len(sums) < 4:
        sums.append(1.0)
    rgb = nm.node("ShaderNodeCombineXYZ")
    for i in range(3):
        nm._set(rgb.inputs[i], sums[i])
    alpha = nm.socket(sums[3])
    _output_stage(nt, rgb.outputs[0], alpha, x=nm.x0 + 160 * (nm.count // 40 + 2))
    mat["pvrt_role"] = "gpu"
    mat["pvrt_K"] = K
    mat["pvrt_attributes"] = plan["attributes"]
    return mat, plan


# ------------------------------------------------------------------ native GN group
def build_native_group(K: int, channels: int = 4, prefix: str | None = None):
    """Geometry Nodes group: SH colour of every vertex for the scene camera into ``pvrt_color``.

    Direction per vertex: ``normalize(camera_location - world_position)`` (perspective) or the
    camera's backward axis (orthographic, from the Camera Info node), taken into object space
    and then into the model frame: inputs "Frame X/Y/Z", the columns of the object's world
    matrix when baked (``live.set_model_frame``). Camera from the Active Camera node,
    transforms from Object Info, so nothing in it needs Python or a driver. Without a scene
    camera it stores nothing (the last colours stay). Coefficients come from the packed colour
    attributes of :func:`recolour.packed_attribute_names`.
    """
    name = NATIVE_GROUP.format(K=K)
    ng = bpy.data.node_groups.get(name)
    if ng is not None and ng.get("pvrt_prefix", "") == (prefix or "") and \
            ng.get("pvrt_version") == NATIVE_VERSION:
        return ng
    _retire(ng)
    ng = bpy.data.node_groups.new(name, "GeometryNodeTree")
    ng["pvrt_prefix"] = prefix or ""
    ng["pvrt_version"] = NATIVE_VERSION
    ng["pvrt_K"] = K
    iface = ng.interface
    iface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    for axis, name in enumerate(NATIVE_FRAME_INPUTS):
        column = iface.new_socket(name, in_out="INPUT", socket_type="NodeSocketVector")
        column.default_value = tuple(float(axis == r) for r in range(3))
    iface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    n, links = ng.nodes.new, ng.links
    gin = n("NodeGroupInput")
    gin.location = (-1800, 0)
    gout = n("NodeGroupOutput")
    self_obj = n("GeometryNodeSelfObject")
    self_obj.location = (-2160, -300)
    self_info = n("GeometryNodeObjectInfo")
    self_info.transform_space = "ORIGINAL"
    self_info.location = (-1980, -300)
    links.new(self_obj.outputs[0], self_info.inputs["Object"])
    to_local = n("FunctionNodeInvertMatrix")
    to_local.location = (-1800, -300)
    links.new(self_info.outputs["Transform"], to_local.inputs[0])
    cam = n("GeometryNodeInputActiveCamera")
    cam.location = (-2160, -500)
    cam_info = n("GeometryNodeObjectInfo")
    cam_info.transform_space = "ORIGINAL"
    cam_info.location = (-1980, -500)
    links.new(cam.outputs[0], cam_info.inputs["Object"])
    # the camera's type from the node tree: a driver on it went invalid for good when it was
    # first evaluated without a scene camera, and its path differs between Blender lines
    cam_type = n("GeometryNodeCameraInfo")
    cam_type.location = (-1980, -700)
    links.new(cam.outputs[0], cam_type.inputs["Camera"])
    # the view direction in object space, then into the model frame (the object's matrix
    # when baked): the colours turn with the object
    eye = n("FunctionNodeTransformPoint")
    eye.location = (-1620, -300)
    links.new(cam_info.outputs["Location"], eye.inputs["Vector"])
    links.new(to_local.outputs[0], eye.inputs["Transform"])
    pos = n("GeometryNodeInputPosition")
    pos.location = (-1620, -150)
    to_cam = n("ShaderNodeVectorMath")
    to_cam.operation = "SUBTRACT"
    to_cam.location = (-1440, -300)
    links.new(eye.outputs[0], to_cam.inputs[0])
    links.new(pos.outputs[0], to_cam.inputs[1])
    back_world = n("FunctionNodeTransformDirection")
    back_world.location = (-1620, -600)
    back_world.inputs["Direction"].default_value = (0.0, 0.0, 1.0)
    links.new(cam_info.outputs["Transform"], back_world.inputs["Transform"])
    back = n("FunctionNodeTransformDirection")
    back.location = (-1440, -600)
    links.new(back_world.outputs[0], back.inputs["Direction"])
    links.new(to_local.outputs[0], back.inputs["Transform"])
    mix = n("ShaderNodeMix")
    mix.data_type = "VECTOR"
    mix.location = (-1260, -300)
    links.new(cam_type.outputs["Is Orthographic"], mix.inputs["Factor"])
    links.new(to_cam.outputs[0], mix.inputs[4])
    links.new(back.outputs[0], mix.inputs[5])
    framed = _frame_nodes(ng, mix.outputs[1], [gin.outputs[f] for f in NATIVE_FRAME_INPUTS],
                          x=-1080, y=-300)
    norm = n("ShaderNodeVectorMath")
    norm.operation = "NORMALIZE"
    norm.location = (-900, -300)
    links.new(framed, norm.inputs[0])
    # the basis and the per-channel sums are node groups of their own: building one big tree
    # is quadratic in its node count (every RNA edit re-runs the tree update)
    L = int(round(math.sqrt(K))) - 1
    basis_node = n("GeometryNodeGroup")
    basis_node.node_tree = _basis_group(L)
    basis_node.location = (-740, -300)
    links.new(norm.outputs[0], basis_node.inputs[0])
    sum_tree = _sum_group(K)
    names = recolour.packed_attribute_names(K, channels, prefix)
    nm = NodeMath(ng, -400, 400)
    sums = []
    for c in range(channels):
        node = n("GeometryNodeGroup")
        node.node_tree = sum_tree
        node.location = (-400, 300 - 300 * c)
        for k in range(K):
            links.new(basis_node.outputs[k], node.inputs[k])
        for j, attr_name in enumerate(names[c]):
            node.inputs[K + j].default_value = attr_name
        sums.append(node.outputs[0])
    nm.count = 80
    combine = nm.node("FunctionNodeCombineColor")
    for i in range(4):
        nm._set(combine.inputs[i], sums[i])
    store = n("GeometryNodeStoreNamedAttribute")
    store.data_type = "FLOAT_COLOR"
    store.domain = "POINT"
    store.inputs["Name"].default_value = COLOR_ATTRIBUTE
    x_end = nm.x0 + 160 * (nm.count // 40 + 2)
    store.location = (x_end, 0)
    gout.location = (x_end + 200, 0)
    # no scene camera (Object Info of nothing has scale 0): store nothing, keep the last colours
    has_cam = n("ShaderNodeVectorMath")
    has_cam.operation = "LENGTH"
    has_cam.location = (-1440, -800)
    links.new(cam_info.outputs["Scale"], has_cam.inputs[0])
    has_cam_gt = n("ShaderNodeMath")
    has_cam_gt.operation = "GREATER_THAN"
    has_cam_gt.inputs[1].default_value = 0.0
    has_cam_gt.location = (-1260, -800)
    links.new(has_cam.outputs["Value"], has_cam_gt.inputs[0])
    links.new(has_cam_gt.outputs[0], store.inputs["Selection"])
    links.new(gin.outputs["Geometry"], store.inputs["Geometry"])
    links.new(combine.outputs[0], store.inputs["Value"])
    links.new(store.outputs[0], gout.inputs[0])
    ng["pvrt_nodes"] = len(ng.nodes) + len(basis_node.node_tree.nodes) + len(sum_tree.nodes)
    return ng


def _frame_nodes(tree, vector, columns, x: float, y: float):
    """Nodes of ``columns[0] * vector.x + columns[1] * vector.y + columns[2] * vector.z``
    (a 3 x 3 matrix by its columns, sockets) in ``tree``; returns the output socket."""
    sep = tree.nodes.new("ShaderNodeSeparateXYZ")
    sep.location = (x, y)
    tree.links.new(vector, sep.inputs[0])
    total = None
    for axis, column in enumerate(columns):
        term = tree.nodes.new("ShaderNodeVectorMath")
        term.operation = "SCALE"
        term.location = (x + 160, y - 160 * axis)
        tree.links.new(column, term.inputs[0])
        tree.links.new(sep.outputs[axis], term.inputs["Scale"])
        if total is None:
            total = term.outputs[0]
            continue
        add = tree.nodes.new("ShaderNodeVectorMath")
        add.operation = "ADD"
        add.location = (x + 320, y - 160 * axis)
        tree.links.new(total, add.inputs[0])
        tree.links.new(term.outputs[0], add.inputs[1])
        total = add.outputs[0]
    return total


def _retire(datablock) -> None:
    """Rename a node group or material of another version or prefix out of the way (the
    objects that use it keep it until their model is set again): the next look-up by its
    name finds the one built in its place, instead of building another each time."""
    if datablock is not None and datablock.library is None:
        datablock.name = f"{datablock.name} (old)"


def _reuse(name: str):
    ng = bpy.data.node_groups.get(name)
    if ng is not None and ng.get("pvrt_version") == NATIVE_VERSION:
        return ng
    _retire(ng)
    ng = bpy.data.node_groups.new(name, "GeometryNodeTree")
    ng["pvrt_version"] = NATIVE_VERSION
    ng["pvrt_new"] = True
    return ng


def _basis_group(L: int):
    """GN group: unit vector "Direction" -> outputs ``Y<k>``, the ``(L+1)**2`` real SH."""
    ng = _reuse(f"PVRT SH Basis L{L}")
    if not ng.pop("pvrt_new", False):
        return ng
    K = (L + 1) ** 2
    ng.interface.new_socket("Direction", in_out="INPUT", socket_type="NodeSocketVector")
    for k in range(K):
        ng.interface.new_socket(f"Y{k}", in_out="OUTPUT", socket_type="NodeSocketFloat")
    gin = ng.nodes.new("NodeGroupInput")
    gin.location = (-400, 0)
    sep = ng.nodes.new("ShaderNodeSeparateXYZ")
    sep.location = (-200, 0)
    ng.links.new(gin.outputs[0], sep.inputs[0])
    nm = NodeMath(ng, 0, 400)
    basis = sh_basis_nodes(nm, sep.outputs["X"], sep.outputs["Y"], sep.outputs["Z"], L)
    sockets = [nm.socket(b) for b in basis]
    gout = ng.nodes.new("NodeGroupOutput")
    gout.location = (160 * (nm.count // 40 + 2), 0)
    for k, sock in enumerate(sockets):
        ng.links.new(sock, gout.inputs[k])
    return ng


def _sum_group(K: int):
    """GN group: ``sum_k Y<k> * c_k`` with ``c`` read from colour attributes named by the
    string inputs ``N<j>`` (four coefficients each); output "Value"."""
    ng = _reuse(f"PVRT SH Sum K{K}")
    if not ng.pop("pvrt_new", False):
        return ng
    chunks = -(-K // 4)
    for k in range(K):
        ng.interface.new_socket(f"Y{k}", in_out="INPUT", socket_type="NodeSocketFloat")
    for j in range(chunks):
        ng.interface.new_socket(f"N{j}", in_out="INPUT", socket_type="NodeSocketString")
    ng.interface.new_socket("Value", in_out="OUTPUT", socket_type="NodeSocketFloat")
    gin = ng.nodes.new("NodeGroupInput")
    gin.location = (-400, 0)
    nm = NodeMath(ng, -200, 400)
    comps = []
    for j in range(chunks):
        a = nm.node("GeometryNodeInputNamedAttribute", data_type="FLOAT_COLOR")
        ng.links.new(gin.outputs[K + j], a.inputs["Name"])
        sc = nm.node("FunctionNodeSeparateColor")
        ng.links.new(a.outputs["Attribute"], sc.inputs[0])
        comps += [sc.outputs[i] for i in range(4)]
    total = _weighted_sum(nm, [gin.outputs[k] for k in range(K)], comps[:K])
    gout = ng.nodes.new("NodeGroupOutput")
    gout.location = (160 * (nm.count // 40 + 2), 0)
    ng.links.new(nm.socket(total), gout.inputs[0])
    return ng
