"""Hand clips in the compression table: Leap recordings fitted to the hand skeleton, compressed at
20:1 with and without the finger PCA path, RMSE and RMSE_End (fingertips) over tracked frames.

    .venv/bin/python -m tools.table_3_hands [RECORDING.json ...] [--ratio 20]
        [--methods fixed,rd,optimized] [--leverage real,all] [--out out/] [--json]

Without arguments it measures every recording in ../shared/data/leap/decoded (exits 2 with a
message when that is absent).  Errors are means over (frame, joint) pairs of the hand that was
tracked in that frame (``gateway.skeleton.hand.tracked_joint_mask``): the fit holds an absent
hand's last pose, which costs the coder almost nothing and would dilute the mean, so untracked
frames and the channel-less ``Hands`` root are left out.  The compressor's own figures (all
frames, all joints) are kept in the JSON as ``coder_rmse_cm`` / ``coder_rmse_end_cm``.
``--leverage real`` is the compressor's default weighting (real joints, as in the body tables);
``all`` also weights by fingertip displacement, which the DIP flexion alone moves.
Writes ``table_3_hands.json`` under --out.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

from gateway.compress.clipfile import decode_clip
from gateway.compress.codec import CompressionError, compress, decompress, raw_bytes
from gateway.compress.pca import finger_groups
from gateway.errors import GatewayError
from gateway.formats import read_leap
from gateway.metrics import rmse, rmse_end
from gateway.progress import track
from gateway.skeleton.hand import fit_recording, tracked_joint_mask
from tools.report import data_absent, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]

DATA = shared_data_dir() / "leap" / "decoded"
UNIT_CM = 0.1  # Leap positions are millimetres
PCA_PATHS = ("off", "fingers")
#: Smoothing tolerance of the near-lossless clip that shows the PCA's own error floor.
FLOOR_TOLERANCE_CM = 1e-4


def measure(motion, valid, pca: str, leverage: str = "real", variance: float = 0.95,
            **target) -> dict:
    """One compression of a fitted recording and its errors over the tracked hands."""
    groups = finger_groups(motion.skeleton) if pca == "fingers" else None
    cpu = time.process_time()
    try:
        result = compress(motion, unit_cm=UNIT_CM, groups=groups, leverage=leverage,
                          pca_variance=variance, **target)
    except CompressionError as exc:
        return {"error": str(exc)}
    cpu = time.process_time() - cpu
    decoded = decompress(result.data)
    mask = tracked_joint_mask(motion.skeleton, valid)
    clip = decode_clip(result.data)
    err = rmse(motion, decoded, unit_cm=UNIT_CM, mask=mask)
    err_end = rmse_end(motion, decoded, unit_cm=UNIT_CM, mask=mask)
    return {"ratio": round(result.ratio, 3), "bytes": len(result.data),
            "rmse_cm": round(err, 5), "rmse_mm": round(10 * err, 4),
            "rmse_end_cm": round(err_end, 5), "rmse_end_mm": round(10 * err_end, 4),
            "coder_rmse_cm": round(result.rmse_cm, 5),
            "coder_rmse_end_cm": round(result.rmse_end_cm, 5),
            "pca_components": [int(g.basis.shape[1]) for g in clip.groups],
            "pca_members": [len(g.members) for g in clip.groups],
            "iterations": result.iterations, "seconds": round(result.seconds, 3),
            "cpu_seconds": round(cpu, 3)}


def recording_entry(path: Path, args, methods, leverages) -> dict | None:
    try:
        fit = fit_recording(read_leap(path))
    except GatewayError as exc:
        print(f"skip {path.name}: {exc}", file=sys.stderr)
        return None
    motion = fit.motion
    entry = {"frames": motion.frames, "fps": round(motion.fps, 2),
             "duration_s": round(motion.duration, 3), "raw_bytes": raw_bytes(motion),
             "tracked_share": [round(float(v), 3) for v in fit.valid.mean(axis=0)],
             "results": {}}
    # what the PCA's dropped variance alone costs: a near-lossless clip through the same path
    floor = measure(motion, fit.valid, "fingers", "all", args.pca_variance,
                    tolerance_cm=FLOOR_TOLERANCE_CM)
    entry["pca_floor"] = {k: floor.get(k) for k in ("ratio", "rmse_mm", "rmse_end_mm", "error")
                          if k in floor}
    for method in methods:
        for leverage in leverages:
            for pca in PCA_PATHS:
                r = measure(motion, fit.valid, pca, leverage, args.pca_variance,
                            ratio=args.ratio, method=method, max_iter=args.iterations)
                entry["results"][f"{method}/{leverage}/{pca}"] = r
                note = r.get("error") or (f"{r['ratio']:.2f}:1 RMSE_End {r['rmse_end_mm']:.3f} "
                                          f"mm ({r['seconds']:.1f} s)")
                print(f"{path.name} {method:9s} leverage={leverage:4s} pca={pca:7s} {note}",
                      file=sys.stderr)
    return entry


def summarise(recordings: dict, methods, leverages) -> dict:
    """Per method and leverage: mean errors with and without PCA over the recordings both
    reached."""
    out = {}
    for method, leverage in ((m, lev) for m in methods for lev in leverages):
        key = f"{method}/{leverage}"
        pairs = [(e["results"][f"{key}/off"], e["results"][f"{key}/fingers"])
                 for e in recordings.values()]
        pairs = [(a, b) for a, b in pairs if "error" not in a and "error" not in b]
        if not pairs:
            continue
        row = {"recordings": len(pairs)}
        for field in ("rmse_mm", "rmse_end_mm"):
            plain = sum(a[field] for a, _ in pairs) / len(pairs)
            pca = sum(b[field] for _, b in pairs) / len(pairs)
            row[field] = {"off": round(plain, 4), "fingers": round(pca, 4),
                        "fingers_over_off": round(pca / plain, 3) if plain > 0 else math.nan}
        row["pca_better"] = sum(b["rmse_end_mm"] < a["rmse_end_mm"] for a, b in pairs)
        out[key] = row
    return out


def print_markdown(report: dict) -> None:
    print(f"machine: {report['machine']}, Python {report['python']}; "
          f"command: {report['command']}\n")
    print(f"Hand clips at {report['ratio']:g}:1 — errors over tracked hands only\n")
    print("| recording | frames | method | leverage | PCA | ratio | RMSE cm | RMSE mm "
          "| RMSE_End cm | RMSE_End mm | PCA comps | s |")
    print("|---|---:|---|---|---|---:|---:|---:|---:|---:|---|---:|")
    for name, e in report["recordings"].items():
        for key, r in e["results"].items():
            method, leverage, pca = key.split("/")
            head = f"| {name} | {e['frames']} | {method} | {leverage} | {pca}"
            if "error" in r:
                print(f"{head} | — | {r['error']} | | | | | |")
                continue
            comps = "/".join(f"{k}of{n}" for k, n in zip(r["pca_components"], r["pca_members"],
                                                         strict=True)) or "—"
            print(f"{head} | {r['ratio']:.2f} "
                  f"| {r['rmse_cm']:.4f} | {r['rmse_mm']:.3f} | {r['rmse_end_cm']:.4f} "
                  f"| {r['rmse_end_mm']:.3f} | {comps} | {r['seconds']:.2f} |")
    print(f"\nFinger PCA alone ({report['pca_variance']:.1%} of the variance; near-lossless "
          f"clip, tolerance {FLOOR_TOLERANCE_CM} cm)\n")
    print("| recording | ratio | RMSE mm | RMSE_End mm |")
    print("|---|---:|---:|---:|")
    for name, e in report["recordings"].items():
        f = e["pca_floor"]
        if "error" in f:
            print(f"| {name} | — | {f['error']} | |")
        else:
            print(f"| {name} | {f['ratio']:.2f} | {f['rmse_mm']:.3f} | {f['rmse_end_mm']:.3f} |")
    print("\nMean over recordings (mm): PCA off vs fingers\n")
    print("| method / leverage | n | RMSE off | RMSE fingers | RMSE_End off | RMSE_End fingers "
          "| fingers/off (End) | PCA better |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for key, s in report["summary"].items():
        r, e = s["rmse_mm"], s["rmse_end_mm"]
        print(f"| {key} | {s['recordings']} | {r['off']:.3f} | {r['fingers']:.3f} "
              f"| {e['off']:.3f} | {e['fingers']:.3f} | {e['fingers_over_off']:.2f} "
              f"| {s['pca_better']}/{s['recordings']} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="*", type=Path,
                    help=f"Leap recordings (default: every *.json in {DATA})")
    ap.add_argument("--ratio", type=float, default=20.0)
    ap.add_argument("--methods", default="fixed,rd,optimized",
                    help="comma-separated compress methods")
    ap.add_argument("--leverage", default="real,all",
                    help="comma-separated fit weightings: real (body tables) and/or all "
                    "(end sites too, i.e. fingertips)")
    ap.add_argument("--pca-variance", type=float, default=0.95,
                    help="variance share the finger PCA keeps (the thesis: 0.95)")
    ap.add_argument("--iterations", type=int, default=20, help="heuristic MaxIter (optimized)")
    ap.add_argument("--out", type=Path, default=ROOT / "out")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    leverages = [m.strip() for m in args.leverage.split(",") if m.strip()]
    paths = args.recordings
    if not paths:
        if not DATA.is_dir():
            return data_absent(DATA)
        paths = sorted(DATA.glob("*.json"))
    report = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "command": " ".join(["tools/table_3_hands.py",
                                   *(sys.argv[1:] if argv is None else argv)]),
              "python": platform.python_version(), "ratio": args.ratio,
              "pca_variance": args.pca_variance, "recordings": {}}
    for path in track(paths, "recordings"):
        entry = recording_entry(path, args, methods, leverages)
        if entry is not None:
            report["recordings"][path.stem] = entry
    report["summary"] = summarise(report["recordings"], methods, leverages)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table_3_hands.json").write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
    else:
        print_markdown(report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
