"""Estimates against measured runs (``make bench-estimate``): three phantom sizes.

For each size: ``./pvrt run phantom:N --estimate`` (the probe), then the same run for real
(``--no-budget``, reusing the import), each in its own process; the estimate's bake, fit and
report seconds and peak memory beside the measured phases and the run's peak RSS (its
process's ``ru_maxrss``). One JSON line last on stdout, also written to
``$BENCH_OUT/bench_estimate.json``.

    make bench-estimate        (about 15 minutes on 2 cores)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(args) -> tuple[dict, float, float]:
    """(last JSON line, wall seconds, peak RSS GB) of ``./pvrt`` with ``args``."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, str(ROOT / "tools" / "pvrt_main.py"), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"pvrt {' '.join(args)} failed")
    return (json.loads(out.strip().splitlines()[-1]), time.perf_counter() - t0,
            usage.ru_maxrss / 2 ** 20)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="48,72,96")
    args = ap.parse_args(argv)
    work = Path(os.environ.get("BENCH_OUT", ROOT / "bench-out")) / "estimate"
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        blend = work / f"phantom{n}" / "p.blend"
        shutil.rmtree(blend.parent, ignore_errors=True)      # a fresh run: nothing cached
        common = ["run", f"phantom:{n}", "-o", str(blend)]
        plan, est_wall, _ = run(common + ["--estimate"])
        plan = plan["estimate"]
        result, wall, rss = run(common + ["--no-budget"])
        measured = result["phase_seconds"]
        est = plan["seconds"]
        row = {"size": n, "vertices": plan["vertices"], "rays": plan["rays"]["total"],
               "estimate_wall_s": round(est_wall, 1),
               "estimate_s": est, "measured_s": {**measured,
                                                 "total": round(sum(measured.values()), 1)},
               "estimate_peak_gb": plan["peak_rss_gb"], "measured_peak_gb": round(rss, 2)}
        row["ratio"] = {k: round(est[k] / row["measured_s"][k], 2)
                        for k in ("bake", "fit", "report", "total") if row["measured_s"][k]}
        row["ratio"]["peak"] = round(plan["peak_rss_gb"] / rss, 2)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    out = {"rows": rows, "cpu_count": os.cpu_count()}
    work.mkdir(parents=True, exist_ok=True)
    (work.parent / "bench_estimate.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
