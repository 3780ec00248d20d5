"""The HTML report: Table 1 rebuilt, speed against error, images, scaling (numpy + matplotlib).

``write_report(out_dir, data)`` takes plain measurements (see ``REPORT_KEYS``) so that the
numbers it shows are exactly the ones the pipeline measured.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

#: The paper's Table 1 (Neghip 64^3, 35,435 vertices, 512x512, GeForce FX 5900).
PAPER_TABLE1 = {
    "cycles": {"bytes_per_vertex": None, "fps": 0.042, "label": "OpenSplat"},
    "sh49": {"bytes_per_vertex": 294, "fps": 15.8},
    "sh100": {"bytes_per_vertex": 600, "fps": 12.5},
    "sh196": {"bytes_per_vertex": 1200, "fps": 7.9},
    "sh400": {"bytes_per_vertex": 2400, "fps": 4.5},
    "interp": {"bytes_per_vertex": 12000, "fps": 31.5},
}

REPORT_KEYS = ("title", "machine", "command", "vertices", "resolution", "rows", "images",
               "scaling")

COLUMNS = (("mode", "mode"), ("bytes_per_vertex", "bytes/vertex"), ("stored_bits", "bits"),
           ("recolours_per_s", "frames/s (recolour, or render)"),
           ("recolours_per_s_perspective", "perspective recolours/s"),
           ("render_s", "render s/frame"), ("bake_s", "bake s"), ("fit_s", "fit s"),
           ("psnr_vertex", "per-vertex PSNR dB"), ("psnr_image", "image PSNR dB (pooled)"),
           ("psnr_image_min", "worst view dB"), ("psnr_image_max", "best view dB"),
           ("paper_bytes_per_vertex", "paper bytes/vertex"), ("paper_fps", "paper frames/s"),
           ("note", "note"))


def fit_exponent(x, y) -> float:
    """Least-squares slope of log y against log x: y ~ x**slope."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    keep = (x > 0) & (y > 0)
    if keep.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[keep]), np.log(y[keep]), 1)[0])


def _paper_columns(row: dict) -> dict:
    ref = PAPER_TABLE1.get(row["mode"], {})
    return {"paper_bytes_per_vertex": ref.get("bytes_per_vertex"), "paper_fps": ref.get("fps")}


def _cell(value) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "&ndash;"
    if isinstance(value, float):
        return f"{value:,.3g}" if abs(value) < 1000 else f"{value:,.0f}"
    return html.escape(str(value))


def _table(rows) -> str:
    head = "".join(f"<th>{html.escape(t)}</th>" for _, t in COLUMNS)
    body = []
    for row in rows:
        full = {**row, **_paper_columns(row)}
        body.append("<tr>" + "".join(f"<td>{_cell(full.get(k))}</td>" for k, _ in COLUMNS)
                    + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def _pyplot():
    """matplotlib's pyplot on the Agg backend (no display in a background Blender)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(plt, fig, path: Path, dpi: int) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


#: The speed-against-error plot's panels: (x key, y key, x label, y label).
SPEED_ERROR_PANELS = (
    ("bytes_per_vertex", "psnr_vertex", "bytes per vertex", "per-vertex held-out PSNR (dB)"),
    ("recolours_per_s", "psnr_vertex", "recolours per second", "per-vertex held-out PSNR (dB)"),
    # the views are perspective: a mode's perspective rate beside EEVEE's frames a second
    ("frames_per_s", "psnr_image", "frames per second (perspective recolour, or EEVEE's "
     "render)", "image PSNR (dB, pooled over the views)"))


def speed_error_points(rows) -> list[list[tuple[str, float, float]]]:
    """``(mode, x, y)`` of each panel of :data:`SPEED_ERROR_PANELS`: every row with both
    figures (EEVEE's rows have an image PSNR only; Cycles is the reference, so no point).
    ``frames_per_s``: a mode's perspective recolour rate, else the row's own rate."""
    def value(row, key):
        if key == "frames_per_s":
            return row.get("recolours_per_s_perspective") or row.get("recolours_per_s")
        return row.get(key)
    return [[(r["mode"], value(r, x_key), r[y_key]) for r in rows
             if value(r, x_key) and r.get(y_key) is not None and r["mode"] != "cycles"]
            for x_key, y_key, _, _ in SPEED_ERROR_PANELS]


def _plot_speed_error(rows, path: Path):
    plt = _pyplot()

    fig, axes = plt.subplots(1, len(SPEED_ERROR_PANELS), figsize=(15, 4))
    for ax, points, (_, _, x_label, y_label) in zip(axes, speed_error_points(rows),
                                                    SPEED_ERROR_PANELS):
        for mode, x, y in points:
            ax.scatter(x, y, marker="s" if mode.startswith("eevee") else "o")
            ax.annotate(mode, (x, y), fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel(x_label)
        ax.set_ylabel(y_label)
        ax.grid(alpha=0.3)
    _save(plt, fig, path, dpi=110)


def _psnr_text(data: dict) -> str:
    """What the report's two PSNRs are measured over."""
    size = data.get("resolution")
    views = "each view" if not size else f"each {size}x{size} view"
    return (f"{data.get('vertices', '?')} vertices. PSNR = 20 log10(peak / RMSE) over RGB, "
            "peak = 99.9th percentile of the ground truth. Per-vertex: the held-out directions "
            f"each vertex faces. Image: the pixels that the reference or the image covers in "
            f"{views}, their squared errors pooled over the views (worst and best view "
            "beside it).")


def _plot_scaling(scaling: list[dict], path: Path) -> dict:
    plt = _pyplot()

    v = [s["vertices"] for s in scaling]
    exps = {}
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (("bake_s", "bake s"), ("fit_s", "fit s"),
                       ("recolour_s", "one recolour s")):
        y = [s.get(key) for s in scaling]
        if any(val is None for val in y):
            continue
        exps[key] = fit_exponent(v, y)
        ax.loglog(v, y, "o-", label=f"{label} (exponent {exps[key]:.2f})")
    ax.set_xlabel("vertices")
    ax.set_ylabel("seconds")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    _save(plt, fig, path, dpi=110)
    return exps


def write_report(out_dir, data: dict) -> Path:
    """Write ``index.html``, its PNG plots and ``report.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = data.get("rows", [])
    parts = [f"<h1>{html.escape(data.get('title', 'PVRT report'))}</h1>",
             f"<p>{html.escape(data.get('machine', ''))}<br><code>"
             f"{html.escape(data.get('command', ''))}</code></p>",
             f"<p>{html.escape(_psnr_text(data))}</p>",
             "<h2>Table 1 rebuilt</h2>", _table(rows)]
    if rows:
        _plot_speed_error(rows, out / "speed_error.png")
        parts.append('<h2>Speed against error</h2><img src="speed_error.png">')
    variable = [r for r in rows if r.get("bytes_per_vertex_percentiles")]
    if variable:
        _plot_bytes(variable, out / "bytes_per_vertex.png")
        parts.append("<h2>Bytes per vertex (modes whose size varies per vertex)</h2>"
                     + _table_bytes(variable) + '<img src="bytes_per_vertex.png">')
    images = data.get("images", [])
    if images:
        parts.append("<h2>Images</h2><div class='grid'>")
        for title, src in images:
            parts.append(f"<figure><img src='{html.escape(str(src))}' width='256'>"
                         f"<figcaption>{html.escape(title)}</figcaption></figure>")
        parts.append("</div>")
    scaling = data.get("scaling", [])
    if len(scaling) >= 2:
        data["scaling_exponents"] = _plot_scaling(scaling, out / "scaling.png")
        parts.append("<h2>Scaling</h2><img src='scaling.png'>" + _table_scaling(scaling))
    style = ("<style>body{font-family:sans-serif;max-width:1100px;margin:auto}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px;"
             "text-align:right}.grid{display:flex;flex-wrap:wrap}figure{margin:4px}</style>")
    (out / "index.html").write_text(f"<!doctype html><meta charset='utf-8'>{style}"
                                    + "\n".join(parts))
    (out / "report.json").write_text(json.dumps(data, indent=1, default=float))
    return out / "index.html"


def _table_bytes(rows) -> str:
    """Spread of each variable mode's stored bytes over the vertices, and where they went."""
    head = ("<tr><th>mode</th><th>mean</th><th>min</th><th>5%</th><th>median</th><th>95%</th>"
            "<th>max</th><th>base</th><th>samples</th><th>shared tables</th></tr>")
    body = []
    for r in rows:
        p, split = r["bytes_per_vertex_percentiles"], r.get("bytes_split", {})
        cells = [r["mode"], r.get("bytes_per_vertex")] + [p.get(k) for k in
                                                          ("p0", "p5", "p50", "p95", "p100")]
        cells += [split.get(k) for k in ("base", "samples", "shared")]
        body.append("<tr>" + "".join(f"<td>{_cell(c)}</td>" for c in cells) + "</tr>")
    return f"<table>{head}{''.join(body)}</table>"


def _plot_bytes(rows, path: Path):
    """Histogram of the stored bytes per vertex of each variable mode."""
    plt = _pyplot()

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for r in rows:
        h = r["bytes_histogram"]
        edges = np.asarray(h["edges"], np.float64)
        ax.stairs(h["counts"], edges, label=r["mode"])
    ax.set_xlabel("stored bytes of a vertex")
    ax.set_ylabel("vertices")
    ax.legend(fontsize=8)
    _save(plt, fig, path, dpi=100)


def _table_scaling(scaling) -> str:
    keys = [k for k in ("size", "vertices", "rays", "bake_s", "rays_per_s", "step_rate",
                        "step_error_psnr", "fit_s", "recolour_s") if k in scaling[0]]
    head = "".join(f"<th>{k}</th>" for k in keys)
    rows = "".join("<tr>" + "".join(f"<td>{_cell(s.get(k))}</td>" for k in keys) + "</tr>"
                   for s in scaling)
    return f"<table><tr>{head}</tr>{rows}</table>"
