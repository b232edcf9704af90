"""Wall time of ``selfcal euclidean`` vs ``pycolmap.incremental_mapping`` on one 40-view x 3000-point database.

The database is a Hartley §11.2 scene (Table 2 camera, 1 px noise) written
like ``selfcal simulate general --views 40 --points 3000 --seed S``. In the
same run, on the same database (COLMAP on a copy):

- ``selfcal euclidean --database DB --output DIR --camera-model M`` as a
  subprocess (the whole command: imports, reading, every stage, writing the
  model, PLY and report), and its per-stage seconds from report.json;
- ``pycolmap.incremental_mapping`` with default options, in-process
  (COLMAP's logging silenced), timed around the call.

Both get the whole machine (COLMAP's default num_threads = all cores; numpy's
BLAS its default threads). Usage:
python benchmarks/bench_speed.py [--views 40] [--points 3000] [--repeats 1]
Writes benchmarks/results/speed.json and the speed block of docs/hartley.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import DOCS, GeneralSceneOptions, k_errors, median, replace_section, run_colmap, save_results, simulate  # noqa: E402

import numpy as np  # noqa: E402


def run_cli(database: Path, output: Path, camera_model: str, seed: int) -> tuple[float, dict, str]:
    exe = shutil.which("selfcal") or str(Path(sys.executable).with_name("selfcal"))
    cmd = [exe, "-q", "euclidean", "--database", str(database),
           "--output", str(output), "--camera-model", camera_model, "--seed", str(seed), "--overwrite"]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"selfcal euclidean exited {proc.returncode}: {proc.stderr.strip()[-500:]}")
    report = json.loads((output / "report.json").read_text())
    return seconds, report, proc.stderr


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=40)
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--noise", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--camera-model", default="SIMPLE_RADIAL")
    ap.add_argument("--no-docs", action="store_true")
    args = ap.parse_args(argv)
    options = GeneralSceneOptions(num_views=args.views, num_points=args.points, noise_px=args.noise)
    with tempfile.TemporaryDirectory(prefix="bench_speed_") as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        sim = simulate(tmp / "project", options, seed=args.seed)
        sim_seconds = time.perf_counter() - t
        nobs = len(sim.scene.observations)
        print(f"database: {args.views} views, {args.points} points, {nobs} observations (simulated in {sim_seconds:.1f} s)")
        runs = []
        for rep in range(args.repeats):
            sc_seconds, report, _ = run_cli(sim.database, tmp / f"out{rep}", args.camera_model, args.seed)
            col = run_colmap(sim, seed=args.seed)
            stages = {k: v.get("seconds") for k, v in report["stages"].items()}
            K_full = np.asarray(report["full_K"]["K"], float)
            runs.append({
                "selfcal_seconds": sc_seconds, "selfcal_pipeline_seconds": report.get("seconds"), "stages": stages,
                "selfcal_registered": report["num_registered_images"], "selfcal_points": report["num_points"],
                "selfcal_full_K_errors": k_errors(K_full, sim.scene.K),
                "colmap_seconds": col.seconds, "colmap_registered": col.num_registered, "colmap_points": col.num_points,
                "colmap_K_errors": k_errors(col.K, sim.scene.K) if col.ok else None,
            })
            print(f"repeat {rep}: selfcal {sc_seconds:.1f} s (pipeline {report.get('seconds', float('nan')):.1f} s), "
                  f"COLMAP {col.seconds:.1f} s; stages " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items() if v is not None),
                  flush=True)
    sc = median([r["selfcal_seconds"] for r in runs])
    co = median([r["colmap_seconds"] for r in runs])
    stage_names = list(runs[0]["stages"])
    stage_med = {k: median([r["stages"][k] for r in runs]) for k in stage_names}
    r0 = runs[0]
    lines = [
        f"{args.views} views x {args.points} points ({nobs} observations), Table 2 camera, {args.noise:g} px noise, "
        f"seed {args.seed}; {args.repeats} repeat(s), medians; machine: {os.cpu_count()} cores shared with other work.",
        "",
        "| | seconds |",
        "|---|---|",
        f"| `selfcal euclidean --camera-model {args.camera_model}` (whole command, subprocess) | {sc:.1f} |",
        f"| `pycolmap.incremental_mapping` (default options) | {co:.1f} |",
        f"| **ratio selfcal / COLMAP** | **{sc / co:.2f}** |",
        "",
        "selfcal per stage (report.json `stages.*.seconds`):",
        "",
        "| stage | seconds |",
        "|---|---|",
        *[f"| {k} | {v:.2f} |" for k, v in stage_med.items()],
        "",
        f"Registered views / points: selfcal {r0['selfcal_registered']} / {r0['selfcal_points']}, "
        f"COLMAP {r0['colmap_registered']} / {r0['colmap_points']}. Focal error: selfcal full K "
        f"{r0['selfcal_full_K_errors']['focal_rel']:.2e}"
        + (f", COLMAP {r0['colmap_K_errors']['focal_rel']:.2e} (its model has no aspect/skew)." if r0["colmap_K_errors"] else "."),
    ]
    table = "\n".join(lines)
    print(table)
    save_results("speed", {"views": args.views, "points": args.points, "observations": nobs, "runs": runs,
                           "selfcal_seconds": sc, "colmap_seconds": co, "ratio": sc / co})
    if not args.no_docs:
        replace_section(DOCS / "hartley.md", "speed", table)


if __name__ == "__main__":
    main()
