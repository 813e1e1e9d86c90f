"""Hand-fit error: Leap-reported joints vs forward kinematics of the fitted hand skeleton.

For every recording in ``../shared/data/leap/decoded`` (or the files given), fit the two-hand
skeleton (bone lengths from the first frames, held fixed) and report the mean and max distance,
in mm, between the Leap MCP/PIP/DIP/tip points and the skeleton's, over tracked frames.

The error is split by what causes it:

* ``free_mm``: the same skeleton with PIP and DIP as free 3-DOF joints (each bone on its measured
  direction) — what is left is due to the fixed bone lengths and rigid MCP offsets alone;
* ``hinge_mm`` = ``fit_mm - free_mm``: the share of the 1-DOF flexion constraint (the distal
  bones projected onto the plane of the finger, and the carried-over axis of straight fingers).

The service itself re-estimates a hand's size while tracking it (``lz/confidence-demo``: the
middle finger grows 5% after 4.9 s in view); bone lengths held fixed from the first frames
cannot follow that, and it shows in ``free_mm``.

``ms/fr`` is the whole-recording fit per frame; ``live ms`` one frame per call, as the source
fits (both hands).

Usage: ``.venv/bin/python -m tools.bench_hand_fit [FILES...] [--json] [--out DIR]``
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from gateway.formats.leap import read_leap
from gateway.skeleton.hand import (
    DEFAULT_CALIBRATION_FRAMES,
    HandFitter,
    fit_recording,
    palm_frames,
)
from gateway.skeleton.kinematics import forward_kinematics
from tools.report import data_absent, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]

LEAP = shared_data_dir() / "leap"
DECODED = LEAP / "decoded"
JOINTS = ("mcp", "pip", "dip", "tip")


def free_joint_points(rec, model) -> np.ndarray:
    """``(F, 2, 5, 4, 3)`` points of the skeleton with 3-DOF PIP/DIP: rigid MCP offsets and
    fixed lengths, each bone along its measured direction."""
    rot = palm_frames(rec.palm_normal, rec.palm_direction)  # NaN where absent
    out = np.empty(rec.joints[:, :, :, 1:].shape)
    for s, dims in enumerate(model.dims):
        mcp = rec.palm_position[:, s, None] + np.einsum("fij,nj->fni", rot[:, s],
                                                        dims.mcp_offsets)
        bones = np.diff(rec.joints[:, s, :, 1:], axis=2)
        bones = bones / np.linalg.norm(bones, axis=-1, keepdims=True)
        steps = bones * dims.bone_lengths[None, :, :, None]
        out[:, s, :, 0] = mcp
        out[:, s, :, 1:] = mcp[:, :, None] + np.cumsum(steps, axis=2)
    return out


def bench(path: Path, calibration_frames: int) -> dict:
    rec = read_leap(path)
    start = time.perf_counter()
    fit = fit_recording(rec, calibration_frames=calibration_frames)
    fit_s = time.perf_counter() - start
    fitted = forward_kinematics(fit.motion)[:, fit.model.joint_indices()]
    leap = rec.joints[:, :, :, 1:]
    err = np.linalg.norm(fitted - leap, axis=-1)[fit.valid]  # (n, 5 fingers, 4 joints)
    free = np.linalg.norm(free_joint_points(rec, fit.model) - leap, axis=-1)[fit.valid]
    fit_mm, free_mm = float(err.mean()), float(free.mean())
    # what a live source pays: one frame per call (at most 200 frames, to stay modest)
    stream = HandFitter(fit.model)
    arrays = (rec.present, rec.palm_position, rec.palm_normal, rec.palm_direction, rec.joints)
    count = min(rec.frames, 200)
    start = time.perf_counter()
    for k in range(count):
        stream.fit(*(a[k:k + 1] for a in arrays))
    stream_s = time.perf_counter() - start
    return {
        "recording": path.name,
        "frames": rec.frames,
        "hand_frames": int(fit.valid.sum()),
        "fit_mm": fit_mm,
        "max_mm": float(err.max()),
        "per_joint_mm": {j: float(err[..., k].mean()) for k, j in enumerate(JOINTS)},
        "free_mm": free_mm,
        "hinge_mm": fit_mm - free_mm,
        "hinge_share": (fit_mm - free_mm) / fit_mm if fit_mm > 0 else 0.0,
        "fit_ms_per_frame": 1e3 * fit_s / rec.frames,
        "stream_ms_per_frame": 1e3 * stream_s / count,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path, help="recordings (default: shared decoded)")
    parser.add_argument("--lz", action="store_true",
                        help="also the lz/ recordings that have no decoded twin")
    parser.add_argument("--calibration-frames", type=int, default=DEFAULT_CALIBRATION_FRAMES)
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--out", type=Path, default=ROOT / "out", help="where results.json goes")
    args = parser.parse_args(argv)
    if not args.files and not DECODED.is_dir():
        return data_absent(DECODED)
    files = args.files or sorted(DECODED.glob("*.json"))
    if args.lz:
        decoded = {p.name for p in DECODED.glob("*.json")}
        files += [p for p in sorted((LEAP / "lz").glob("*.json.lz"))
                  if p.name[:-3] not in decoded]
    if not files:
        print(f"no recordings: {DECODED} is absent; pass files", file=sys.stderr)
        return 1
    rows = [bench(p, args.calibration_frames) for p in files]
    weights = np.array([r["hand_frames"] for r in rows], dtype=float)
    summary = {
        "fit_mm": float(np.average([r["fit_mm"] for r in rows], weights=weights)),
        "free_mm": float(np.average([r["free_mm"] for r in rows], weights=weights)),
        "max_mm": max(r["max_mm"] for r in rows),
        "goal_mm": 3.0,
    }
    summary["hinge_mm"] = summary["fit_mm"] - summary["free_mm"]
    result = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "command": " ".join(["tools/bench_hand_fit.py"] + (argv or sys.argv[1:])),
              "recordings": rows, "summary": summary}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_hand_fit.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result))
        return 0
    head = (f"{'recording':<36}{'frames':>7}{'hands':>7}{'fit mm':>9}{'max mm':>9}"
            + "".join(f"{j + ' mm':>9}" for j in JOINTS)
            + f"{'free mm':>9}{'hinge mm':>10}{'hinge %':>9}{'ms/fr':>7}{'live ms':>9}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['recording']:<36}{r['frames']:>7}{r['hand_frames']:>7}{r['fit_mm']:>9.4f}"
              f"{r['max_mm']:>9.3f}" + "".join(f"{r['per_joint_mm'][j]:>9.4f}" for j in JOINTS)
              + f"{r['free_mm']:>9.4f}{r['hinge_mm']:>10.4f}{100 * r['hinge_share']:>8.1f}%"
              f"{r['fit_ms_per_frame']:>7.3f}{r['stream_ms_per_frame']:>9.3f}")
    s = summary
    print(f"\nall (hand-frame weighted): fit {s['fit_mm']:.4f} mm (goal <= {s['goal_mm']} mm: "
          f"{'met' if s['fit_mm'] <= s['goal_mm'] else 'MISSED'}), max {s['max_mm']:.3f} mm; "
          f"fixed lengths + rigid palm {s['free_mm']:.4f} mm, 1-DOF hinges {s['hinge_mm']:.4f} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
