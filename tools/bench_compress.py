"""Compression speed on one-minute clips: CPU seconds, × real time, ratio and RMSE per method.

    .venv/bin/python -m tools.bench_compress [--clips 17_10,85_12,both] [--rd] [--repeat 5]
                                             [--methods fixed,optimized,predictive,rd]
                                             [--out out/] [--json]

Each clip (../shared/data/amass-cmu/named, skipped when absent) is looped to 60 s at its own
frame rate; ``both`` is 17_10 and 85_12 back to back (table_3_1's one-minute clip).  Times are
CPU seconds of this process (``time.process_time``; the machine is shared, so wall time says
more about the neighbours than about the code; both are in the JSON) and the best of
``--repeat`` runs (5 by default: on this shared 2-core box one run of rd's minute has measured
anywhere from 1.7 to 3.0 CPU s, its neighbours' load inflating CPU time too; the fastest run is
the code's own cost).  Issue 6's goal: ≥ 30× real time compressing, < 1 s decompressing a minute.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from gateway.compress.codec import compress, decompress
from gateway.formats import read_bvh
from gateway.progress import track
from tools.report import data_absent, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]

DATA = shared_data_dir() / "amass-cmu" / "named"
UNIT_CM = 100.0  # AMASS files are metres
GOAL_REALTIME = 30.0

#: label → compress() keywords
CONFIGS = {
    "old store default: fixed, tolerance 0.1 cm": {"tolerance_cm": 0.1},
    "fixed, ratio 62": {"ratio": 62.0},
    "fixed, mean error ≤ 1 cm": {"max_error_cm": 1.0},
    "optimized, ratio 62": {"ratio": 62.0, "method": "optimized"},
    "optimized, mean error ≤ 1 cm": {"max_error_cm": 1.0, "method": "optimized"},
    # the ACL points (tools/table_3_1.py) and a ratio near the first of them
    "predictive, mean error ≤ 0.03 cm": {"max_error_cm": 0.03, "method": "predictive"},
    "predictive, mean error ≤ 0.3 cm": {"max_error_cm": 0.3, "method": "predictive"},
    "predictive, ratio 8": {"ratio": 8.0, "method": "predictive"},
}
RD_CONFIGS = {"rd, ratio 62": {"ratio": 62.0, "method": "rd"},
              "rd, mean error ≤ 1 cm": {"max_error_cm": 1.0, "method": "rd"}}


def minute_of(motions) -> object:
    """60 s of the motions back to back, looped (they share the AMASS skeleton)."""
    frames = np.concatenate([m.channels for m in motions])
    first = motions[0]
    need = int(round(60.0 / first.frame_time))
    reps = int(np.ceil(need / len(frames)))
    return first.with_channels(np.concatenate([frames] * reps)[:need])


def load_clips(names: list[str]) -> dict:
    loaded = {}
    for name in {n for spec in names for n in (("17_10", "85_12") if spec == "both"
                                                   else (spec,))}:
        path = DATA / f"{name}_poses.bvh"
        if not path.exists():
            print(f"skip {name}: {path} not present", file=sys.stderr)
            continue
        loaded[name] = read_bvh(path)
    clips = {}
    for spec in names:
        parts = ("17_10", "85_12") if spec == "both" else (spec,)
        if all(p in loaded for p in parts):
            clips[spec] = minute_of([loaded[p] for p in parts])
    return clips


def measure(motion, repeat: int, **kw) -> dict:
    best = None
    for _ in range(repeat):
        wall, cpu = time.perf_counter(), time.process_time()
        result = compress(motion, unit_cm=UNIT_CM, **kw)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        dwall, dcpu = time.perf_counter(), time.process_time()
        decompress(result.data)
        dcpu, dwall = time.process_time() - dcpu, time.perf_counter() - dwall
        row = {"compress_cpu_s": round(cpu, 3), "compress_wall_s": round(wall, 3),
               "realtime_cpu": round(motion.duration / cpu, 1),
               "decompress_cpu_s": round(dcpu, 3), "decompress_wall_s": round(dwall, 3),
               "ratio": round(result.ratio, 2), "rmse_cm": round(result.rmse_cm, 4),
               "rmse_end_cm": round(result.rmse_end_cm, 4), "iterations": result.iterations}
        if best is None or row["compress_cpu_s"] < best["compress_cpu_s"]:
            best = row
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="17_10,85_12,both")
    ap.add_argument("--rd", action="store_true",
                    help="also the rd method (the slowest: 31–36× real time at 62:1 here)")
    ap.add_argument("--methods", default="",
                    help="only the settings of these methods (comma-separated; default all)")
    ap.add_argument("--repeat", type=int, default=5, help="runs per point; the fastest counts")
    ap.add_argument("--out", type=Path, default=ROOT / "out")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        return data_absent(DATA)
    clips = load_clips([c.strip() for c in args.clips.split(",") if c.strip()])
    configs = {**CONFIGS, **(RD_CONFIGS if args.rd else {})}
    methods = {m.strip() for m in args.methods.split(",") if m.strip()}
    if methods:
        configs = {label: kw for label, kw in configs.items()
                   if kw.get("method", "fixed") in methods}
    report = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "python": platform.python_version(),
              "command": " ".join(["tools/bench_compress.py", *(argv or sys.argv[1:])]),
              "goal_realtime": GOAL_REALTIME, "cores": os.cpu_count(),
              "load_before": round(os.getloadavg()[0], 2), "clips": {}}
    for name, motion in track(clips.items(), "clips", total=len(clips)):
        entry = {"frames": motion.frames, "fps": round(motion.fps, 3),
                 "duration_s": round(motion.duration, 3), "runs": {}}
        for label, kw in configs.items():
            entry["runs"][label] = measure(motion, max(args.repeat, 1), **kw)
            r = entry["runs"][label]
            print(f"{name} {label}: {r['compress_cpu_s']} s CPU ({r['realtime_cpu']}×)",
                  file=sys.stderr)
        report["clips"][name] = entry
    report["load_after"] = round(os.getloadavg()[0], 2)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_compress.json").write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"machine: {report['machine']}, Python {report['python']}; CPU seconds, best of "
          f"{max(args.repeat, 1)}; goal ≥ {GOAL_REALTIME:.0f}× real time, decompress < 1 s")
    # this process keeps one core busy: more than that is the neighbours', which slows the
    # CPU time measured here too (rd's minute: 1.67 s quiet, ~1.9 s with a busy neighbour)
    print(f"load average (1 min) {report['load_before']} before, {report['load_after']} after, "
          f"on {report['cores']} cores")
    print(f"{'clip':6} {'setting':31} {'CPU s':>7} {'×rt':>6} {'wall s':>7} {'dec s':>6} "
          f"{'ratio':>7} {'RMSE':>7} {'RMSE_End':>8} {'iter':>4}")
    for name, entry in report["clips"].items():
        for label, r in entry["runs"].items():
            flag = "" if r["realtime_cpu"] >= GOAL_REALTIME else " <"
            print(f"{name:6} {label:31} {r['compress_cpu_s']:7.2f} {r['realtime_cpu']:6.1f} "
                  f"{r['compress_wall_s']:7.2f} {r['decompress_cpu_s']:6.3f} "
                  f"{r['ratio']:6.2f}: {r['rmse_cm']:7.3f} {r['rmse_end_cm']:8.3f} "
                  f"{r['iterations']:4d}{flag}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
