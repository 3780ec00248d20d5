"""A CT of clinical size through ``./pvrt run`` with its default budget (``make bench-clinical``).

The volume is generated (cached in ``$BENCH_OUT/clinical/ct``): 512 x 512 x 400 voxels, 0.7 x
0.7 x 1.0 mm, a DICOM series in Hounsfield units: air, an elliptic body of soft tissue under a
layer of fat, two lungs, a spine of vertebrae and a ring of ribs (bone 700-1,400 HU), Gaussian
noise (sigma 20 HU). Then ``./pvrt run`` on it with the default preset (ct_bone) and budget, in
its own process: wall time, peak RSS (``wait4``), the vertices, directions and report size the budget chose,
the full run's estimate, the phases and every mode's per-vertex and image PSNR. One JSON line
last on stdout, also in ``$BENCH_OUT/bench_clinical.json``.

    make bench-clinical      (about 30 minutes on 2 cores, the volume made once)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SHAPE = (512, 512, 400)
SPACING = (0.7, 0.7, 1.0)


def ct_volume(shape=SHAPE, seed: int = 0) -> np.ndarray:
    """(X, Y, Z) int16 Hounsfield units of a CT-like chest, see the module docstring."""
    rng = np.random.default_rng(seed)
    x = (np.arange(shape[0]) - shape[0] / 2) * SPACING[0]
    y = (np.arange(shape[1]) - shape[1] / 2) * SPACING[1]
    xx, yy = np.meshgrid(x, y, indexing="ij")
    out = np.empty(shape, np.int16)
    body = (xx / 160) ** 2 + (yy / 110) ** 2
    lungs = ((np.abs(xx) - 70) / 50) ** 2 + ((yy + 5) / 70) ** 2
    for k in range(shape[2]):
        z = (k - shape[2] / 2) * SPACING[2]
        hu = np.full(xx.shape, -1000.0)
        hu[body < 1.0] = -100.0                                       # fat
        hu[body < 0.85] = 40.0                                        # soft tissue
        hu[(lungs < 1.0) & (body < 0.85)] = -800.0                    # lungs
        vertebra = (k % 30) < 24                                      # discs between
        spine = (xx / 18) ** 2 + ((yy - 70) / 16) ** 2
        hu[spine < 1.0] = 1200.0 if vertebra else 80.0
        hu[(spine < 0.5) & vertebra] = 700.0                          # cancellous core
        if (k % 40) < 8:                                              # a pair of ribs
            ring = np.abs(np.sqrt((xx / 150) ** 2 + (yy / 100) ** 2) - 0.93)
            hu[(ring < 0.03) & (yy < 60)] = 1400.0
        hu += 0.02 * z
        out[:, :, k] = np.clip(hu + rng.normal(0, 20, hu.shape), -1024, 3071)
    return out


def write_series(folder: Path, hu: np.ndarray) -> None:
    """One CT slice per file (int16 stored, rescale intercept -1024)."""
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    folder.mkdir(parents=True, exist_ok=True)
    series = generate_uid()
    for k in range(hu.shape[2]):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(str(folder / f"{k:04d}.dcm"), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID, ds.SOPInstanceUID = CTImageStorage, meta.MediaStorageSOPInstanceUID
        ds.SeriesInstanceUID, ds.Modality, ds.InstanceNumber = series, "CT", k + 1
        ds.ImagePositionPatient = [0.0, 0.0, float(k * SPACING[2])]
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.PixelSpacing = [SPACING[1], SPACING[0]]
        ds.SliceThickness = SPACING[2]
        ds.RescaleSlope, ds.RescaleIntercept = 1.0, -1024.0
        stored = (hu[:, :, k].T.astype(np.int32) + 1024).astype(np.int16)
        ds.set_pixel_data(stored, "MONOCHROME2", 16, generate_instance_uid=False)
        ds.save_as(folder / f"{k:04d}.dcm", enforce_file_format=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget-minutes", type=float, default=None, help="default: pvrt's")
    ap.add_argument("--memory-gb", type=float, default=None, help="default: pvrt's")
    args = ap.parse_args(argv)
    work = Path(os.environ.get("BENCH_OUT", ROOT / "bench-out")) / "clinical"
    series = work / "ct"
    if not (series / f"{SHAPE[2] - 1:04d}.dcm").exists():
        t0 = time.perf_counter()
        write_series(series, ct_volume())
        print(f"wrote the series in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    blend = work / "ct.blend"
    cmd = [sys.executable, str(ROOT / "tools" / "pvrt_main.py"), "run", str(series), "-o",
           str(blend)]
    if args.budget_minutes:
        cmd += ["--budget-minutes", str(args.budget_minutes)]
    if args.memory_gb:
        cmd += ["--memory-gb", str(args.memory_gb)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    lines = out.strip().splitlines()
    result = json.loads(lines[-1]) if lines else {}
    budget = result.get("budget") or {}
    full = budget.get("full") or {}
    report = {"shape": list(SHAPE), "spacing_mm": list(SPACING), "exit_code": code,
              "wall_s": round(wall, 1), "peak_rss_gb": round(usage.ru_maxrss / 2 ** 20, 2),
              "vertices_chosen": result.get("vertices"),
              "directions_chosen": budget.get("directions"),
              "estimate_chosen_s": budget.get("estimate_s"),
              "estimate_chosen_phase_seconds": budget.get("estimate_phase_seconds"),
              "spent_before_plan_s": budget.get("spent_s"), "reimport_s": budget.get("reimport_s"),
              "estimate_chosen_peak_rss_gb": budget.get("estimate_peak_rss_gb"),
              "report_views": budget.get("views"), "report_resolution": budget.get("resolution"),
              "memory_budget_gb": budget.get("memory_gb"),
              "full_run": {k: full.get(k) for k in ("vertices", "directions", "rays",
                                                      "seconds", "bake_parts", "report_cost",
                                                      "peak_rss_gb")},
              "phase_seconds": result.get("phase_seconds"),
              "modes": [{k: m.get(k) for k in ("mode", "psnr_vertex", "psnr_image",
                                               "psnr_image_min", "psnr_image_max")}
                        for m in result.get("modes", [])],
              "cpu_count": os.cpu_count()}
    work.parent.mkdir(parents=True, exist_ok=True)
    (work.parent / "bench_clinical.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report))


if __name__ == "__main__":
    main()
