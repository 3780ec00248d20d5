"""The bake: exit radiance R[v, d] of every baked (vertex, direction) pair, rendered by Cycles.

Two methods, one cache format (:mod:`.bake_cache`):

``ray`` (default on CPU and OptiX)
    A custom OSL camera (``shaders/bake_camera.osl``) whose pixel k traces ray k: origin
    ``p_v + eps * d`` just outside the surface, direction ``-d``. Origins and directions go to
    the camera as float EXR textures; one render traces a whole chunk of rays and nothing else.
``ortho`` (reference; automatic on GPU back-ends without OSL)
    One orthographic render per direction, reading the pixel under each vertex (bilinear);
    a vertex is taken only where it is the front-most surface (numpy z-buffer of the mesh).

Renders happen in a private scene that holds only the volume (the surface mesh is not in it),
with a black world, transparent film, Standard view transform and 32-bit float EXR output.
Materials are shaded with SVM in both methods (the OSL camera does not need OSL shading), as
in the renders the user compares with.
Every chunk has its own Cycles seed derived from ``seed``, so that a resumed bake gives the
same numbers as an uninterrupted one.
"""

from __future__ import annotations

import inspect
import math
import shutil
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np

from . import bake_cache, compat, element_colours
from .bake_cache import BakeCache, BakeCacheError, BakeResult, Part
from .directions import DEFAULT_MARGIN, faced_mask
from .scene import surface_arrays, surface_local_arrays, world_matrix
from ..shaders import volume_material

SHADER_PATH = Path(__file__).resolve().parent.parent / "shaders" / "bake_camera.osl"
BAKE_SCENE = "PVRT Bake"

#: Target work per ray-method render (rays x samples): amortises each render's set-up
#: (scene sync, OSL compile, volume build: about 3-5 s here) while keeping a killed bake's
#: loss small (2 M rays at 4 spp is about 13 s of sampling).
CHUNK_WORK = 8_000_000
MIN_CHUNK_RAYS = 16_384
MAX_CHUNK_RAYS = 2_000_000
#: Directions per ortho chunk (one render each).
ORTHO_CHUNK_DIRECTIONS = 8
#: Origin offset along d, as a fraction of the voxel size.
EPS_VOXELS = 0.1
METHODS = ("ray", "ortho")


class BakeError(RuntimeError):
    """The bake cannot run; ``str()`` is a one-line message for the user."""


class BakeCancelled(BakeError):
    """``cancel()`` returned True: finished chunks are kept, resume to finish."""

    def __init__(self, message, stats):
        super().__init__(message)
        self.stats = stats


# ----------------------------------------------------------------------------- helpers


def bundled_modules():
    """Expose Blender's bundled modules (oslquery for the OSL camera, OpenImageIO)."""
    bpy.utils.expose_bundled_modules()
    import OpenImageIO  # noqa: F401
    import oslquery  # noqa: F401


def choose_method(method: str = "ray", scene=None) -> tuple[str, str, str]:
    """(method, device, message) for the requested method on this machine's Cycles device.

    Cycles runs OSL (the ray method's camera) only on the CPU and on OptiX; other GPU
    back-ends (CUDA, HIP, Metal, oneAPI) bake with the ortho method instead.
    """
    if method not in METHODS:
        raise BakeError(f"unknown bake method {method!r}; choose ray or ortho")
    scene = scene or bpy.context.scene
    device = getattr(scene.cycles, "device", "CPU")
    try:
        backend = bpy.context.preferences.addons["cycles"].preferences.compute_device_type
    except KeyError:
        backend = "NONE"
    if device != "GPU" or backend == "NONE":
        return method, "CPU", ""
    if method == "ray" and backend != "OPTIX":
        return "ortho", "GPU", (f"the ray method needs OSL, which Cycles runs only on the CPU "
                                f"and OptiX; baking on the {backend} GPU with the ortho method")
    return method, "GPU", ""


def default_chunk_rays(samples: int) -> int:
    return int(np.clip(CHUNK_WORK // max(int(samples), 1), MIN_CHUNK_RAYS, MAX_CHUNK_RAYS))


def ray_layout(n: int) -> tuple[int, int]:
    """Render size (W, H) for ``n`` rays: nearly square, at least 4 pixels each way (Cycles
    renders nothing smaller)."""
    w = max(4, math.ceil(math.sqrt(max(n, 1))))
    h = max(4, math.ceil(max(n, 1) / w))
    return w, h


def grid_matrix(volume_obj, placed: bool = True) -> np.ndarray:
    """(4, 4) float64 map of the volume's voxel indices into the world; without ``placed``,
    as if the volume object sat at the origin (its location left out exactly, not
    subtracted, so that the rest stays bit for bit wherever it is moved)."""
    grids = volume_obj.data.grids
    grids.load()
    m = world_matrix(volume_obj)
    if not placed:
        m[:3, 3] = 0.0
    return m @ np.array(grids[0].matrix_object)


def voxel_size(volume_obj) -> float:
    """World size of the volume's smallest voxel edge."""
    m = grid_matrix(volume_obj)
    return float(np.linalg.norm(m[:3, :3], axis=0).min())


def _node_signature(tree, colours: bool = True) -> list:
    """What the renders depend on in a node tree; ``colours=False`` leaves out the colours of
    the Transfer Function ramp (an editable-colours bake does not depend on them)."""
    out = []
    for node in sorted(tree.nodes, key=lambda n: n.name):
        item = [node.bl_idname, node.name]
        for sock in node.inputs:
            if not sock.is_linked and hasattr(sock, "default_value"):
                v = sock.default_value
                item.append(tuple(v) if hasattr(v, "__len__") and not isinstance(v, str) else v)
        for attr in ("attribute_name", "clamp", "operation", "interpolation_type",
                     "data_type", "blend_type"):
            if hasattr(node, attr):
                item.append((attr, str(getattr(node, attr))))
        if node.bl_idname == "ShaderNodeValToRGB":
            ramp = node.color_ramp
            item.append(ramp.interpolation)
            if colours or node.name != volume_material.RAMP_NODE:
                item.extend((round(e.position, 7), tuple(e.color)) for e in ramp.elements)
            else:
                item.append(ramp.color_mode)
                item.extend((round(e.position, 7), e.color[3]) for e in ramp.elements)
        out.append(item)
    out.extend(sorted((l.from_node.name, l.from_socket.identifier, l.to_node.name,
                       l.to_socket.identifier) for l in tree.links))
    return out


def volume_data_hash(path: str) -> str:
    """Hash of a .vdb's grids (values, active box, background), not of the file's bytes:
    OpenVDB writes a new file UUID each time, so rewriting the same volume keeps the hash."""
    from .scene import openvdb

    vdb = openvdb()
    parts = []
    for grid in vdb.readAllGridMetadata(path):
        g = vdb.read(path, grid.name)
        lo, hi = g.evalActiveVoxelBoundingBox()
        shape = tuple(max(int(b) - int(a) + 1, 0) for a, b in zip(lo, hi))
        arr = np.zeros(shape, np.float32)
        if all(shape):
            g.copyToArray(arr, ijk=lo)
        parts += [g.name, repr((lo, hi)), float(g.background), arr]
    return bake_cache.array_hash(*parts)


#: How far the surface's offset from the volume (:func:`surface_offset`) may move, in the
#: volume's voxels, before a bake cache is stale: moving both by one float32 location rounds it.
PLACEMENT_TOLERANCE_VOXELS = 1e-3


def surface_offset(surface_obj, volume_obj) -> np.ndarray:
    """(3,) float64: the surface's world origin minus the volume's."""
    return world_matrix(surface_obj)[:3, 3] - world_matrix(volume_obj)[:3, 3]


def volume_file_hash(volume_obj) -> str:
    """Hash of the volume's grid (its float values), or of its file's bytes."""
    path = bpy.path.abspath(volume_obj.data.filepath)
    try:
        return volume_data_hash(path)
    except Exception:  # noqa: BLE001 - not a float grid openvdb can read: hash the bytes
        try:
            return bake_cache.file_hash(path)
        except OSError as exc:
            raise BakeError(f"cannot read the volume file {path}: {exc.strerror}") from None


def input_hashes(surface_obj, volume_obj, method: str, settings: dict,
                 vdb: str | None = None) -> dict:
    """Hashes of everything the bake's numbers depend on (the cache index's ``inputs``);
    ``vdb``: :func:`volume_file_hash`, if already taken."""
    vdb = volume_file_hash(volume_obj) if vdb is None else vdb
    # Where the pair sits in the world is not an input, only how it is turned and scaled and
    # where the surface sits against the volume (surface_offset, compared within a tolerance):
    # moving both together keeps the cache.
    transform = grid_matrix(volume_obj, placed=False)
    mats = [m for m in volume_obj.data.materials if m is not None]
    colours = not settings.get("editable_colours")
    tf = bake_cache.array_hash(repr([_node_signature(m.node_tree, colours) for m in mats
                                     if m.node_tree is not None]))
    co, nrm = surface_local_arrays(surface_obj)
    return {"volume": bake_cache.array_hash(vdb, transform.astype(np.float64)),
            "tf": tf, "mesh": bake_cache.array_hash(co, nrm, world_matrix(surface_obj)[:3, :3]),
            "method": method,
            "renderer": bake_cache.array_hash(repr(sorted(settings.items()))),
            "blender": bpy.app.version_string}


def inputs_before_placement(inputs: dict, volume_obj, pos: np.ndarray, nrm: np.ndarray,
                            vdb: str) -> dict:
    """``inputs`` as caches made before the placement (``bake_cache.FORMAT`` 1 without an
    index ``placement``) keyed them: the volume's world matrix and the mesh's world
    positions and normals (``pos``, ``nrm``: :func:`scene.surface_arrays`). A cache of these
    opens as the same bake (``BakeCache``'s ``earlier_inputs``), so that a bake from then is
    not started over."""
    transform = grid_matrix(volume_obj)
    return {**inputs, "volume": bake_cache.array_hash(vdb, transform.astype(np.float64)),
            "mesh": bake_cache.array_hash(pos, nrm)}


# ----------------------------------------------------------------------------- renderer


class _Renderer:
    """A private scene with only the volume, a camera and a black world."""

    def __init__(self, volume_obj, method: str, device: str, *, biased: bool,
                 step_rate: float, persistent: bool = False):
        if not (biased or compat.CYCLES_NULL_SCATTERING):
            raise BakeError("null-scattering volumes (biased=False) need Blender 5.0 or later; "
                            f"Blender {bpy.app.version_string} ray-marches only")
        bundled_modules()
        import OpenImageIO as oiio

        self.oiio = oiio
        self.count = 0
        self.method = method
        self.volume_obj = volume_obj
        self.scene = self.world = self.camera = self.camera_data = self.text = None
        self.tmp = Path(tempfile.mkdtemp(prefix="pvrt-bake-"))
        try:
            self._build(volume_obj, method, device, biased, step_rate, persistent)
        except BaseException:
            self.close()             # nothing half-built stays in the file
            raise

    def _build(self, volume_obj, method, device, biased, step_rate, persistent):
        old = bpy.data.scenes.get(BAKE_SCENE)
        if old is not None:
            bpy.data.scenes.remove(old)
        sc = self.scene = bpy.data.scenes.new(BAKE_SCENE)
        sc.collection.objects.link(volume_obj)
        world = self.world = bpy.data.worlds.new(BAKE_SCENE)
        world.color = (0.0, 0.0, 0.0)
        sc.world = world
        sc.render.engine = "CYCLES"
        cy = sc.cycles
        cy.device = device
        # SVM even for the OSL ray camera, which Cycles compiles and runs apart from the
        # materials: OSL shading samples the volume's grid differently (measured on Neghip:
        # the same rays 33 dB apart, red 5% brighter), and the renders users compare with
        # (and every GPU) shade with SVM.
        cy.shading_system = False
        cy.use_adaptive_sampling = False
        cy.use_denoising = False
        cy.use_light_tree = False
        cy.max_bounces = 0
        cy.volume_bounces = 0
        cy.transparent_max_bounces = 0
        if compat.CYCLES_NULL_SCATTERING:
            cy.volume_biased = biased
        cy.volume_step_rate = step_rate
        cy.use_animated_seed = False
        cy.pixel_filter_type = "BOX"
        # ray: every sample of pixel k must stay inside pixel k (it picks texel k);
        # ortho: the pixel is the average over its own square.
        cy.filter_width = 0.01 if method == "ray" else 1.0
        sc.render.film_transparent = True
        # Persistent data saves the per-render scene sync (about 3-5 s here), but then a
        # render's noise depends on what the session rendered before: a resumed bake would
        # not repeat an uninterrupted one. Off by default; each render is then a pure
        # function of its rays, samples and seed. From 5.2 the ray camera reads its rays from
        # fixed texture names through Cycles' image manager, which a persistent session would
        # keep: always off there.
        sc.render.use_persistent_data = bool(persistent) and not (
            method == "ray" and compat.OSL_CAMERA_CYCLES_IMAGES)
        sc.render.resolution_percentage = 100
        sc.render.use_border = False
        sc.render.use_compositing = False
        sc.render.use_sequencer = False
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        sc.view_settings.exposure = 0.0
        sc.view_settings.gamma = 1.0
        fmt = sc.render.image_settings
        fmt.file_format = "OPEN_EXR"
        fmt.color_depth = "32"
        fmt.color_mode = "RGBA"
        fmt.exr_codec = "ZIP"
        cam = self.camera_data = bpy.data.cameras.new(BAKE_SCENE)
        cam.clip_start = 1e-6
        cam.clip_end = 1e5
        if method == "ray":
            self.text = bpy.data.texts.new(BAKE_SCENE + " camera.osl")
            cam.type = "CUSTOM"
            cam.custom_mode = "INTERNAL"
            cam.custom_shader = self.text
            if compat.OSL_CAMERA_CYCLES_IMAGES:
                self._compile_camera(*self._texture_paths("fixed"))
            else:
                self._compile_camera()
        else:
            cam.type = "ORTHO"
        self.camera = bpy.data.objects.new(BAKE_SCENE, cam)
        # The ray camera sits inside the volume's box (unrotated, so camera space is world
        # space minus its location with z negated): Cycles then gives every camera ray a
        # volume stack found from the ray's own origin.
        m = world_matrix(volume_obj)
        box = np.array(volume_obj.bound_box) @ m[:3, :3].T + m[:3, 3]
        self.origin = 0.5 * (box.min(axis=0) + box.max(axis=0))
        if method == "ray":
            self.camera.location = self.origin.tolist()
        sc.collection.objects.link(self.camera)
        sc.camera = self.camera

    def _compile_camera(self, origins: Path | None = None, directions: Path | None = None):
        """Compile the OSL bake camera, with the texture names as constants if given."""
        source = SHADER_PATH.read_text()
        if origins is not None:
            source = ("#define CYCLES_IMAGES\n"
                      f"#define ORIGINS_FILE {_osl_string(origins)}\n"
                      f"#define DIRECTIONS_FILE {_osl_string(directions)}\n" + source)
        self.text.from_string(source)
        # the update callback runs for the context scene's engine only: compile here
        from cycles import osl as cycles_osl

        cam = self.camera_data
        if not cycles_osl.update_custom_camera_shader(cam, _report) or \
                "origins" not in cam.cycles_custom:
            raise BakeError("the OSL bake camera did not compile (oslquery missing?)")

    def set_element_colours(self, colours: np.ndarray) -> None:
        """Render with these (E, 3) Transfer Function element colours from now on."""
        node = volume_material.volume_ramp_node(self.volume_obj)
        if node is None:
            raise BakeError("an editable-colours bake needs the volume's PVRT material (its "
                            "Transfer Function colour ramp)")
        now = np.array(volume_material.element_colours(node), np.float32)
        if now.shape != np.shape(colours) or not np.array_equal(now, np.float32(colours)):
            volume_material.set_element_colours(node, colours)

    def _texture_paths(self, tag: str) -> tuple[Path, Path]:
        return self.tmp / f"origins-{tag}.exr", self.tmp / f"directions-{tag}.exr"

    def alive(self) -> bool:
        try:
            return self.scene.name == BAKE_SCENE and self.tmp.is_dir()
        except ReferenceError:
            return False

    def close(self):
        for block, coll in ((self.scene, bpy.data.scenes), (self.camera, bpy.data.objects),
                            (self.camera_data, bpy.data.cameras), (self.world, bpy.data.worlds),
                            (self.text, bpy.data.texts)):
            try:
                if block is not None:
                    coll.remove(block)
            except (ReferenceError, RuntimeError):
                pass
        shutil.rmtree(self.tmp, ignore_errors=True)

    def _write_exr(self, path: Path, rgba: np.ndarray):
        oiio = self.oiio
        h, w = rgba.shape[:2]
        spec = oiio.ImageSpec(w, h, 4, "float")
        spec.tile_width = spec.tile_height = 64
        out = oiio.ImageOutput.create(str(path))
        if out is None or not out.open(str(path), spec):
            raise BakeError(f"cannot write {path}: {oiio.geterror()}")
        out.write_image(np.ascontiguousarray(rgba, np.float32))
        out.close()

    def render(self, w: int, h: int, samples: int, seed: int) -> np.ndarray:
        """Render the scene; (h, w, 4) float32, first row = top."""
        sc = self.scene
        sc.render.resolution_x, sc.render.resolution_y = int(w), int(h)
        sc.cycles.samples = int(samples)
        sc.cycles.seed = int(seed)
        self.count += 1
        path = self.tmp / f"render-{self.count:06d}.exr"
        sc.render.filepath = str(path)
        result = bpy.ops.render.render(write_still=True, scene=sc.name)
        inp = self.oiio.ImageInput.open(str(path))
        if "FINISHED" not in result or inp is None:
            raise BakeError(f"Cycles render failed ({result}): {self.oiio.geterror()}")
        img = inp.read_image("float")
        inp.close()
        path.unlink(missing_ok=True)
        img = np.asarray(img, np.float32).reshape(h, w, -1)
        if img.shape[2] != 4:
            raise BakeError(f"the render has {img.shape[2]} channels, expected RGBA")
        return img

    def trace(self, origins: np.ndarray, directions: np.ndarray, samples: int,
              seed: int) -> np.ndarray:
        """Premultiplied RGBA (n, 4) of rays ``origins + t * directions``, world space."""
        n = len(origins)
        w, h = ray_layout(n)
        org = np.zeros((h * w, 4), np.float32)
        dirs = np.zeros((h * w, 4), np.float32)
        org[:n, :3] = np.asarray(origins, np.float64) - self.origin
        org[:n, 3] = 1.0
        dirs[:n, :3] = directions
        dirs[:, 3] = 1.0
        po, pd = self._texture_paths("fixed" if compat.OSL_CAMERA_CYCLES_IMAGES
                                     else f"{self.count + 1:06d}")
        self._write_exr(po, org.reshape(h, w, 4))
        self._write_exr(pd, dirs.reshape(h, w, 4))
        cc = self.camera_data.cycles_custom
        cc["origins"], cc["directions"] = str(po), str(pd)
        cc["width"], cc["height"] = w, h
        self.camera_data.update_tag()
        try:
            img = self.render(w, h, samples, seed)
        finally:
            po.unlink(missing_ok=True)
            pd.unlink(missing_ok=True)
        return img.reshape(-1, 4)[:n].copy()

    def ortho(self, centre, d, scale: float, res: int, samples: int, seed: int,
              distance: float) -> tuple[np.ndarray, np.ndarray]:
        """Orthographic render looking along -d; returns the image and the camera basis."""
        e1, e2 = ortho_basis(d)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2] = e1, e2, d
        m[:3, 3] = np.asarray(centre) + distance * np.asarray(d)
        self.camera.matrix_world = _matrix(m)
        self.camera_data.ortho_scale = scale
        return self.render(res, res, samples, seed), np.stack([e1, e2, d])


_session = None     # (key, _Renderer) kept between bakes with keep_renderer=True


def renderer_key(volume_obj, inputs: dict, method: str, persistent: bool) -> tuple:
    """What a kept renderer (:func:`_renderer_for`) must have been built for: the volume, its
    inputs and where it sits (the ray camera is placed inside its box)."""
    return (volume_obj.as_pointer(), tuple(world_matrix(volume_obj)[:3, 3]), inputs["volume"],
            inputs["tf"], inputs["renderer"], method, bool(persistent))


def _renderer_for(key, volume_obj, method, device, biased, step_rate, persistent):
    """The kept renderer if it was built for the same inputs, else a new one."""
    global _session
    if _session is not None and _session[0] == key and _session[1].alive():
        return _session[1]
    release_renderer()
    renderer = _Renderer(volume_obj, method, device, biased=biased, step_rate=step_rate,
                         persistent=persistent)
    _session = (key, renderer)
    return renderer


def release_renderer():
    """Free the render scene (and Cycles' persistent data) kept by ``keep_renderer=True``."""
    global _session
    if _session is not None:
        _session[1].close()
        _session = None


def _osl_string(path: Path) -> str:
    """``path`` as an OSL string literal (forward slashes, which OpenImageIO and Cycles take
    on Windows too; non-ASCII characters stay as they are)."""
    return '"' + path.as_posix().replace("\\", "\\\\").replace('"', '\\"') + '"'


def _report(kind, message):
    if "ERROR" in kind:
        raise BakeError(f"OSL bake camera: {message}")


def _matrix(m):
    from mathutils import Matrix

    return Matrix(m.tolist())


def ortho_basis(d) -> tuple[np.ndarray, np.ndarray]:
    """Right and up vectors of a camera looking along -d."""
    d = np.asarray(d, np.float64)
    up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, d)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(d, e1)


# ----------------------------------------------------------------------------- ortho helpers


def _zbuffer(xy: np.ndarray, z: np.ndarray, faces: np.ndarray, res: int) -> np.ndarray:
    """Front-most depth (largest z) of the mesh at each pixel centre, -inf where empty.

    ``xy`` are continuous pixel coordinates (pixel j's centre at j; y down from the top row).
    """
    zb = np.full(res * res, -np.inf)
    tri = xy[faces]                              # (T, 3, 2)
    tz = z[faces]                                # (T, 3)
    lo = np.ceil(tri.min(axis=1) - 1e-9).astype(np.int64)
    hi = np.floor(tri.max(axis=1) + 1e-9).astype(np.int64)
    lo = np.clip(lo, 0, res - 1)
    hi = np.clip(hi, 0, res - 1)
    ext = (hi - lo).max(axis=1)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ok = np.abs(area) > 1e-12
    for size in np.unique(ext[ok]):
        sel = np.flatnonzero(ok & (ext == size))
        for ox in range(size + 1):
            for oy in range(size + 1):
                px = lo[sel, 0] + ox
                py = lo[sel, 1] + oy
                inside = (px <= hi[sel, 0]) & (py <= hi[sel, 1])
                s = sel[inside]
                px, py = px[inside].astype(np.float64), py[inside].astype(np.float64)
                aa, bb, cc, ar = a[s], b[s], c[s], area[s]
                w0 = ((bb[:, 0] - px) * (cc[:, 1] - py) - (bb[:, 1] - py) * (cc[:, 0] - px)) / ar
                w1 = ((cc[:, 0] - px) * (aa[:, 1] - py) - (cc[:, 1] - py) * (aa[:, 0] - px)) / ar
                w2 = 1.0 - w0 - w1
                hit = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
                if not hit.any():
                    continue
                depth = (w0 * tz[s, 0] + w1 * tz[s, 1] + w2 * tz[s, 2])[hit]
                idx = (py[hit].astype(np.int64) * res + px[hit].astype(np.int64))
                np.maximum.at(zb, idx, depth)
    return zb.reshape(res, res)


class _OrthoView:
    """Projection of the surface for one direction: pixel positions and visibility."""

    def __init__(self, pos, faces, centre, d, scale, res, tol):
        e1, e2 = ortho_basis(d)
        rel = pos - centre
        u, v, z = rel @ e1, rel @ e2, rel @ d
        x = (u / scale + 0.5) * res - 0.5
        y = (0.5 - v / scale) * res - 0.5
        self.xy = np.stack([x, y], axis=1)
        zb = _zbuffer(self.xy, z, faces, res)
        ix = np.clip(np.rint(x).astype(np.int64), 0, res - 1)
        iy = np.clip(np.rint(y).astype(np.int64), 0, res - 1)
        front = zb[iy, ix]
        self.visible = (z >= front - tol) | ~np.isfinite(front)

    def sample(self, img: np.ndarray, vids: np.ndarray) -> np.ndarray:
        """Bilinear RGBA of ``img`` at the given vertices' projections."""
        res = img.shape[0]
        x = np.clip(self.xy[vids, 0], 0, res - 1)
        y = np.clip(self.xy[vids, 1], 0, res - 1)
        x0 = np.clip(np.floor(x).astype(np.int64), 0, res - 2)
        y0 = np.clip(np.floor(y).astype(np.int64), 0, res - 2)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
                + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1]
                ).astype(np.float32)


def _surface_faces(surface_obj) -> np.ndarray:
    mesh = surface_obj.data
    mesh.calc_loop_triangles()
    tris = np.empty(3 * len(mesh.loop_triangles), np.int32)
    mesh.loop_triangles.foreach_get("vertices", tris)
    return tris.reshape(-1, 3)


class _OrthoSetup:
    def __init__(self, surface_obj, pos, voxel, pixel_voxels):
        self.faces = _surface_faces(surface_obj)
        self.centre = 0.5 * (pos.min(axis=0) + pos.max(axis=0))
        radius = float(np.linalg.norm(pos - self.centre, axis=1).max())
        self.scale = 2.0 * radius + 4.0 * voxel
        self.res = max(4, int(math.ceil(self.scale / (pixel_voxels * voxel))))
        self.distance = radius + 10.0 * voxel
        self.tol = 1.0 * voxel
        self.pos = pos

    def view(self, d):
        return _OrthoView(self.pos, self.faces, self.centre, d, self.scale, self.res, self.tol)

    def visible_mask(self, directions) -> np.ndarray:
        return np.stack([self.view(d).visible for d in directions], axis=1)


# ----------------------------------------------------------------------------- the bake


def _call_progress(progress, done, total, info):
    if progress is None:
        return
    try:
        params = inspect.signature(progress).parameters.values()
        three = sum(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params) >= 3 \
            or any(p.kind == p.VAR_POSITIONAL for p in params)
    except (TypeError, ValueError):
        three = False
    if three:
        progress(done, total, info)
    else:
        progress(done, total)


def render_chunk(renderer, cache: BakeCache, part: Part, i: int, pos: np.ndarray, eps: float,
                 ortho=None) -> int:
    """Render chunk ``i`` of ``part`` and store it in ``cache`` (atomic write); its ray count.

    The one place a chunk is made: the local bake loop and the cluster's tasks
    (:mod:`.distributed`) both call it. The chunk's Cycles seed comes from ``part`` (the bake
    seed, the part and the chunk index), so the numbers do not depend on who renders it.
    ``pos`` are the surface's vertex positions, ``eps`` the ray origins' offset along d,
    ``ortho`` the ``_OrthoSetup`` of the ortho method (None for the ray method).
    """
    v, d = part.chunk_pairs(i)
    seed_i = part.chunk_seed(i)
    if part.colours is not None:
        renderer.set_element_colours(part.colours)
    if renderer.method == "ray":
        dirs = part.directions[d]
        values = renderer.trace(pos[v] + eps * dirs, -dirs, part.samples, seed_i)
    else:
        values = np.empty((len(v), 4), np.float32)
        lo, hi = int(part.bounds[i]), int(part.bounds[i + 1])
        for k in range(lo, hi):
            sel = d == k
            if not sel.any():
                continue
            dk = part.directions[k]
            img, _ = renderer.ortho(ortho.centre, dk, ortho.scale, ortho.res, part.samples,
                                    (seed_i + k) & 0x7FFFFFFF, ortho.distance)
            values[sel] = ortho.view(dk).sample(img, v[sel])
    cache.write_chunk(part.name, i, values)
    return len(v)


def bake(surface_obj, volume_obj, directions, samples: int, *, method: str = "ray",
         cache_dir=None, resume: bool = False, seed: int = 0, chunk_rays: int | None = None,
         margin: float = DEFAULT_MARGIN, progress=None, cancel=None, heldout=None,
         heldout_samples: int | None = None, biased: bool = True, step_rate: float = 1.0,
         ortho_pixel_voxels: float = 0.5, vertices=None, keep_renderer: bool = False,
         persistent: bool = False, log=None, render_chunks=None,
         editable_colours: bool = False) -> BakeResult:
    """Bake R[v, d] for the surface's vertices and ``directions``; returns a BakeResult.

    Parameters
    ----------
    surface_obj, volume_obj : the ``PVRT Surface`` mesh and ``PVRT Volume`` objects
    directions : (D, 3) unit directions towards the viewer (e.g. ``fibonacci_sphere(N)``)
    samples : Cycles samples per ray (or per pixel for ortho)
    method : "ray" or "ortho"; "ray" falls back to "ortho" on GPU back-ends without OSL
    cache_dir : the cache folder; default ``<blend stem>_pvrt/bake`` next to the saved .blend
    resume : reuse the finished chunks of a cache whose inputs all match
    seed : the bake's seed; each chunk's Cycles seed is derived from it
    chunk_rays : rays per render (ray method); default from ``samples`` (about 8 M ray-samples)
    margin : pairs with ``n . d > margin`` are baked
    progress : ``progress(done, total)`` or ``progress(done, total, info)`` after every chunk;
        info is a dict with part, chunk, chunks, rays_per_s, eta_s, elapsed_s, reused.
        An exception raised here stops the bake (finished chunks stay in the cache).
    cancel : ``cancel() -> bool`` checked before each chunk; True raises BakeCancelled
    heldout : (H, 3) held-out directions, baked at ``heldout_samples`` (default 4 x samples,
        at least 16) with an independent seed, for the fit's error measurement
    vertices : optional indices of the vertices to bake (the others get no rays; the whole
        mesh still occludes in the ortho method), for benchmarks and previews
    biased : Cycles' ray-marched volumes ("Biased" in the Volumes panel) instead of the
        default null scattering. Measured on Neghip: 10x less noise at equal samples (RGBA
        RMSE 0.018 at 1 spp against 0.18), no bias visible against a 1024-spp null-scattering
        reference, and none of null scattering's ~4 s set-up per render. Default True.
    persistent : Cycles persistent data between renders: saves the scene sync of every
        render after the first (matters for ortho, one render per direction), but the noise
        then depends on the session's history, so a resumed bake is not bit-identical
    keep_renderer : keep the render scene and Cycles' persistent data for the next bake of
        the same volume, TF and settings (saves the first render's set-up); free it with
        ``release_renderer()``
    log : callable(str) for one-line messages (stale cache, method fallback); default print
    render_chunks : renders the pending chunks elsewhere instead of in this process:
        ``render_chunks(pending, cache, *, inputs, settings, ortho_pixel_voxels, check_cancel,
        log, stats)`` yields ``(part, i, rays, seconds, worker)`` as chunks finish and puts
        its figures into ``stats``. ``distributed.on_cluster(cluster)`` makes one for a Dask
        cluster (:mod:`.distributed`, which sits above this module). Same numbers as without,
        chunk for chunk.
    editable_colours : bake one channel per element of the volume material's Transfer Function
        ramp instead of RGB (:mod:`.element_colours`): ``ceil((E - 1) / 3)`` renders per ray,
        the same rays and seeds in each; the result's values then are (V, D, E + 1) and its
        ``ramp`` the ramp baked. The ramp's colours are restored afterwards; changing them
        later does not make this cache stale (changing its positions or alphas does).

    Raises BakeError (bad inputs, render failure), BakeCacheError (cache not writable),
    BakeCancelled.
    """
    log = log or print
    if int(samples) < 1:
        raise BakeError("samples must be at least 1")
    if surface_obj is None or volume_obj is None:
        raise BakeError("the scene needs a PVRT Surface and a PVRT Volume (import a volume first)")
    directions = np.asarray(directions, np.float64).reshape(-1, 3)
    if not len(directions):
        raise BakeError("no directions to bake")
    method, device, note = choose_method(method, bpy.context.scene)
    if note:
        log(note)
    if cache_dir is None:
        if not bpy.data.filepath:
            raise BakeError("save the .blend first (the bake cache lives next to it) or give "
                            "cache_dir")
        cache_dir = bake_cache.default_cache_dir(bpy.data.filepath)
    cache_dir = Path(cache_dir)

    pos, nrm = surface_arrays(surface_obj)
    voxel = voxel_size(volume_obj)
    eps = EPS_VOXELS * voxel
    ortho = _OrthoSetup(surface_obj, pos, voxel, ortho_pixel_voxels) if method == "ortho" else None

    ramp = editable_ramp(volume_obj) if editable_colours else None
    passes = [None] if ramp is None else [
        element_colours.pass_colours(ramp.n_elements, p)
        for p in range(element_colours.n_passes(ramp.n_elements))]

    specs = [("main", directions, int(samples), int(seed))]
    if heldout is not None and len(heldout):
        hs = int(heldout_samples or max(16, 4 * int(samples)))
        specs.append(("heldout", np.asarray(heldout, np.float64).reshape(-1, 3), hs, int(seed)))
    parts = []
    keep = None
    if vertices is not None:
        keep = np.zeros(len(pos), bool)
        keep[np.asarray(vertices, np.int64)] = True
    for name, dirs, spp, sd in specs:
        mask = faced_mask(nrm, dirs, margin)
        if keep is not None:
            mask &= keep[:, None]
        if method == "ray":
            kind = "rays"
            bounds = bake_cache.ray_bounds(int(mask.sum()), chunk_rays or default_chunk_rays(spp))
        else:
            kind = "directions"
            mask &= ortho.visible_mask(dirs)
            bounds = bake_cache.direction_bounds(len(dirs), ORTHO_CHUNK_DIRECTIONS)
        for p, colours in enumerate(passes):
            parts.append(Part(name if p == 0 else f"{name}.p{p}", dirs, mask, spp, sd, kind,
                              bounds, colours))
    parts.sort(key=lambda part: part.colour_pass)    # pass by pass: main, heldout, main.p1 ...
    settings = {"eps_voxels": EPS_VOXELS, "margin": float(margin), "biased": bool(biased),
                "shading": "svm",
                "step_rate": float(step_rate), "device": device, "persistent": bool(persistent)}
    if ramp is not None:
        settings["editable_colours"] = ramp.n_elements
    if method == "ortho":
        settings.update(ortho_res=ortho.res, ortho_scale=round(ortho.scale, 9))
    vdb = volume_file_hash(volume_obj)
    inputs = input_hashes(surface_obj, volume_obj, method, settings, vdb)
    cache = BakeCache(cache_dir, inputs, parts, ramp=ramp,
                       surface_matrix=world_matrix(surface_obj),
                       placement=surface_offset(surface_obj, volume_obj),
                       placement_tolerance=PLACEMENT_TOLERANCE_VOXELS * voxel,
                       earlier_inputs=inputs_before_placement(inputs, volume_obj, pos, nrm, vdb))
    status = cache.open(resume=resume)
    if status in ("stale", "resumed") or resume:
        log(cache.message)

    total = sum(p.n_rays for p in parts)
    todo = [(p, i) for p in parts for i in range(p.n_chunks)]
    done_sets = {p.name: set(cache.done_chunks(p.name)) for p in parts}
    reused = sum(len(s) for s in done_sets.values())
    done = sum(p.chunk_size(i) for p, i in todo if i in done_sets[p.name])
    work_left = sum(p.chunk_size(i) * p.samples for p, i in todo if i not in done_sets[p.name])
    t0 = time.perf_counter()
    rendered = work_done = 0
    chunk_seconds = []
    pending = [(p, i) for p, i in todo if i not in done_sets[p.name]]

    def check_cancel():
        if cancel is not None and cancel():
            raise BakeCancelled(f"bake cancelled after {done} of {total} rays; finished "
                                "chunks are kept, resume to finish",
                                {"rays_done": done, "rays": total})

    def render_locally():
        renderer = None
        for part, i in pending:
            check_cancel()
            if renderer is None:
                key = renderer_key(volume_obj, inputs, method, persistent)
                renderer = _renderer_for(key, volume_obj, method, device, biased, step_rate,
                                         persistent)
            tc = time.perf_counter()
            n = render_chunk(renderer, cache, part, i, pos, eps, ortho)
            yield part, i, n, time.perf_counter() - tc, None

    cluster_stats = {}
    if render_chunks is None:
        chunks = render_locally()
    else:
        chunks = render_chunks(pending, cache, inputs=inputs, settings=settings,
                               ortho_pixel_voxels=ortho_pixel_voxels, check_cancel=check_cancel,
                               log=log, stats=cluster_stats)
    try:
        for part, i, n, chunk_s, _worker in chunks:
            chunk_seconds.append(chunk_s)
            done += n
            rendered += n
            work_done += n * part.samples
            elapsed = time.perf_counter() - t0
            rate = rendered / elapsed if elapsed > 0 else 0.0
            work_rate = work_done / elapsed if elapsed > 0 else 0.0
            eta = (work_left - work_done) / work_rate if work_rate > 0 else float("nan")
            _call_progress(progress, done, total, {
                "part": part.name, "chunk": i + 1, "chunks": part.n_chunks, "rays_done": done,
                "rays": total, "rays_per_s": rate, "eta_s": eta, "elapsed_s": elapsed,
                "reused": reused, "samples": part.samples})
    finally:
        chunks.close()
        if ramp is not None:     # the user's colours back, whatever the passes left
            volume_material.set_element_colours(volume_material.volume_ramp_node(volume_obj),
                                                ramp.colours)
        if not keep_renderer:
            release_renderer()
    seconds = time.perf_counter() - t0
    result = bake_cache.load_result(cache_dir)
    result.stats.update({
        "rays": total, "rays_rendered": rendered, "samples": int(samples),
        "seconds": seconds, "rays_per_s": rendered / seconds if rendered and seconds else 0.0,
        "chunks": sum(p.n_chunks for p in parts), "chunks_reused": reused,
        "chunk_seconds": chunk_seconds, "method": method, "device": device,
        "status": status, "message": cache.message, "cache": str(cache_dir),
        "heldout_rays": sum(p.n_rays for p in parts if p.base == "heldout"),
        "heldout_samples": next((p.samples for p in parts if p.base == "heldout"), 0),
        "vertices": len(pos), "directions": len(directions), "eps": eps,
        "colour_passes": len(passes) if ramp is not None else 0,
        "colour_elements": ramp.n_elements if ramp is not None else 0})
    result.stats.update(cluster_stats)
    if note:
        result.stats["note"] = note
    return result


def editable_ramp(volume_obj) -> element_colours.Ramp:
    """The volume material's ramp, checked for an editable-colours bake (else BakeError)."""
    node = volume_material.volume_ramp_node(volume_obj)
    if node is None:
        raise BakeError("an editable-colours bake needs the volume's PVRT material with its "
                        f"{volume_material.RAMP_NODE!r} colour ramp")
    ramp = volume_material.read_ramp(node)
    try:
        element_colours.check_editable(ramp)
    except ValueError as exc:
        raise BakeError(str(exc)) from None
    return ramp


def bake_scene(scene=None, **kwargs) -> BakeResult:
    """``bake`` on the scene's PVRT Surface and PVRT Volume (for the CLI and the sidebar)."""
    from .scene import find_object

    scene = scene or bpy.context.scene
    return bake(find_object("surface", scene), find_object("volume", scene), **kwargs)


def trace_rays(volume_obj, origins, directions, samples: int, seed: int = 0, *,
               biased: bool = True, step_rate: float = 1.0) -> np.ndarray:
    """Premultiplied RGBA (n, 4) of arbitrary world-space rays through ``volume_obj``.

    One render with the OSL bake camera, no cache: for tests and benchmarks.
    """
    renderer = _Renderer(volume_obj, "ray", "CPU", biased=biased, step_rate=step_rate)
    try:
        d = np.asarray(directions, np.float64)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        return renderer.trace(np.asarray(origins, np.float64), d, samples, seed)
    finally:
        renderer.close()
