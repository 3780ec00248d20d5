"""Render one view both ways: the Cycles volume render and the recoloured mesh, and compare.

The volume is rendered with the bake's own renderer settings (orthographic, box filter), the
mesh in a private scene with only the surface, through the same camera, so the two images
differ only by what the PVRT model gets wrong. Image PSNR follows ``metrics.psnr`` over the
pixels either image covers (silhouette included, empty background left out).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import bpy
import numpy as np

from . import bake, compat, live, metrics
from .scene import world_matrix

COMPARE_SCENE = "PVRT Compare"


def _view(volume_obj) -> tuple[np.ndarray, float]:
    """Centre of the volume's box and an orthographic scale that frames it from any side."""
    m = world_matrix(volume_obj)
    box = np.array(volume_obj.bound_box) @ m[:3, :3].T + m[:3, 3]
    return 0.5 * (box.min(axis=0) + box.max(axis=0)), float(np.linalg.norm(np.ptp(box, axis=0)))


def _camera_matrix(centre, d, distance) -> np.ndarray:
    e1, e2 = bake.ortho_basis(d)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = e1, e2, d
    m[:3, 3] = np.asarray(centre) + distance * np.asarray(d)
    return m


def render_volume(volume_obj, d, *, samples: int, resolution: int, seed: int = 0):
    """Cycles render of the volume alone looking along ``-d``: (R, R, 4) float32, seconds."""
    centre, scale = _view(volume_obj)
    renderer = bake._Renderer(volume_obj, "ortho", "CPU", biased=True, step_rate=1.0)
    try:
        started = time.perf_counter()
        image, _ = renderer.ortho(centre, d, scale, resolution, samples, seed, 2.0 * scale)
        return image, time.perf_counter() - started
    finally:
        renderer.close()


@contextmanager
def _compare_scene(obj, volume_obj, d, resolution: int, engine: str = "CYCLES"):
    """A private scene holding only ``obj``, the same orthographic camera as
    :func:`render_volume`, a black world, linear RGBA EXR output; removed on exit."""
    centre, scale = _view(volume_obj)
    sc = bpy.data.scenes.new(COMPARE_SCENE)
    cam_data = bpy.data.cameras.new(COMPARE_SCENE)
    cam = bpy.data.objects.new(COMPARE_SCENE, cam_data)
    world = bpy.data.worlds.new(COMPARE_SCENE)
    try:
        world.color = (0.0, 0.0, 0.0)
        sc.world = world
        sc.collection.objects.link(obj)
        sc.collection.objects.link(cam)
        sc.camera = cam
        cam_data.type = "ORTHO"
        cam_data.ortho_scale = scale
        cam_data.clip_start, cam_data.clip_end = 1e-4, 1e4
        cam.matrix_world = bake._matrix(_camera_matrix(centre, d, 2.0 * scale))
        sc.render.engine = engine
        sc.render.film_transparent = True
        sc.render.resolution_x = sc.render.resolution_y = resolution
        sc.render.resolution_percentage = 100
        sc.view_settings.view_transform = "Standard"
        sc.render.use_compositing = False
        fmt = sc.render.image_settings
        fmt.file_format, fmt.color_depth, fmt.color_mode = "OPEN_EXR", "32", "RGBA"
        yield sc
    finally:
        bpy.data.scenes.remove(sc)
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)
        bpy.data.worlds.remove(world)


def _render(sc, resolution: int) -> tuple[np.ndarray, float]:
    path = Path(tempfile.mkdtemp(prefix="pvrt-compare-")) / "render.exr"
    sc.render.filepath = str(path)
    started = time.perf_counter()
    bpy.ops.render.render(write_still=True, scene=sc.name)
    seconds = time.perf_counter() - started
    return _read_exr(path, resolution), seconds


def render_mesh(surface_obj, volume_obj, d, *, samples: int, resolution: int):
    """Cycles render of the recoloured surface alone, same camera: (R, R, 4), seconds."""
    # The colours written for ``d`` are the model's; the native modifier would recompute them
    # from its own camera logic, so it stays out of this render.
    shown = {m.name: m.show_render for m in surface_obj.modifiers}
    for m in surface_obj.modifiers:
        m.show_render = False
    try:
        with _compare_scene(surface_obj, volume_obj, d, resolution) as sc:
            cy = sc.cycles
            cy.device = "CPU"
            cy.samples = samples
            cy.use_adaptive_sampling = False
            cy.use_denoising = False
            cy.pixel_filter_type = "BOX"
            cy.filter_width = 1.0
            return _render(sc, resolution)
    finally:
        for m in surface_obj.modifiers:
            m.show_render = shown.get(m.name, m.show_render)


#: EEVEE volume settings tuned for a close match (the issue-15 measurement): the finest
#: froxel tiles, 128 volume slices, the clip range tight around the volume's box.
EEVEE_TUNED = {"volumetric_tile_size": "2", "volumetric_samples": 128}


def render_volume_eevee(volume_obj, d, *, resolution: int, tuned: bool = False):
    """EEVEE render of the volume alone, same camera as :func:`render_volume`: what a user
    sees of the Volume object without baking. ``tuned``: :data:`EEVEE_TUNED` and a volume
    clip range of the box's extent; else the scene's defaults. Returns (R, R, 4), seconds."""
    _, scale = _view(volume_obj)
    with _compare_scene(volume_obj, volume_obj, d, resolution, compat.EEVEE_ENGINE) as sc:
        if tuned:
            for key, value in EEVEE_TUNED.items():
                setattr(sc.eevee, key, value)
            # the camera is 2 x scale from the centre, the box within scale / 2 of it
            sc.eevee.use_volume_custom_range = True
            sc.eevee.volumetric_start, sc.eevee.volumetric_end = 1.5 * scale, 2.5 * scale
        return _render(sc, resolution)


def _read_exr(path: Path, resolution: int) -> np.ndarray:
    """A written render as (R, R, 4) float32 (first row at the top); removes the file.

    Written with ``write_still`` (linear EXR): saving the Render Result instead would apply
    the view transform and hand back sRGB-encoded values.
    """
    bake.bundled_modules()
    import OpenImageIO as oiio

    try:
        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            raise RuntimeError(f"the mesh render was not written: {oiio.geterror()}")
        image = np.asarray(inp.read_image("float"), np.float32)
        inp.close()
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)
    return image.reshape(resolution, resolution, -1)[:, :, :4]


def image_mask(volume_img: np.ndarray, mesh_img: np.ndarray, threshold: float = 1e-3):
    """Pixels covered by either image (alpha above ``threshold``): (R, R) bool.

    Image PSNR is measured there, silhouette included, so that empty background does not
    inflate it and it stays comparable with the per-vertex PSNR.
    """
    return (volume_img[..., 3] > threshold) | (mesh_img[..., 3] > threshold)


def compare_view(surface_obj, volume_obj, d, *, mode: str | None = None, samples: int = 64,
                 mesh_samples: int = 16, resolution: int = 512, seed: int = 0,
                 volume_render=None) -> dict:
    """Both renders of direction ``d`` (towards the viewer), their difference and PSNR.

    ``volume_render``: a ``(image, seconds)`` pair from :func:`render_volume` of the same
    view, to compare several modes against one volume render.
    """
    d = np.asarray(d, np.float64)
    d = d / np.linalg.norm(d)
    if mode is not None and not live.set_model(surface_obj, mode):
        raise ValueError(f"mode {mode}: {surface_obj.get('pvrt_live_status', 'not available')}")
    started = time.perf_counter()
    live.recolour_direction(surface_obj, d, name=mode)
    recolour_seconds = time.perf_counter() - started
    volume_img, volume_s = volume_render or render_volume(
        volume_obj, d, samples=samples, resolution=resolution, seed=seed)
    mesh_img, mesh_s = render_mesh(surface_obj, volume_obj, d, samples=mesh_samples,
                                   resolution=resolution)
    covered = image_mask(volume_img, mesh_img)
    return {"direction": d.tolist(), "mode": mode or live.model_name(surface_obj),
            "volume": volume_img, "mesh": mesh_img,
            "psnr": metrics.psnr(mesh_img, volume_img, covered),
            "alpha_rmse": metrics.alpha_rmse(mesh_img, volume_img, covered),
            "covered_pixels": int(covered.sum()),
            "volume_seconds": volume_s, "mesh_seconds": mesh_s,
            "recolour_seconds": recolour_seconds, "resolution": resolution,
            "samples": samples}


def to_srgb8(rgba: np.ndarray, background: float = 0.05) -> np.ndarray:
    """Premultiplied linear RGBA over a dark grey -> (H, W, 3) uint8 sRGB."""
    rgb = rgba[..., :3] + (1.0 - np.clip(rgba[..., 3:4], 0, 1)) * background
    rgb = np.clip(rgb, 0.0, 1.0)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * rgb ** (1 / 2.4) - 0.055)
    return (255.0 * srgb + 0.5).astype(np.uint8)


def save_side_by_side(result: dict, path, diff_gain: float = 4.0) -> Path:
    """PNG: volume render | recoloured mesh | |difference| x ``diff_gain``."""
    from PIL import Image

    diff = np.abs(result["mesh"] - result["volume"]) * diff_gain
    diff[..., 3] = 1.0
    row = np.concatenate([to_srgb8(result["volume"]), to_srgb8(result["mesh"]),
                          to_srgb8(diff, background=0.0)], axis=1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(row).save(path)
    return path
