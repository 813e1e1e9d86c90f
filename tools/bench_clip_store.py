"""The clip store's method at its error bound: ratio, mean joint error and CPU share of a core.

    .venv/bin/python tools/bench_clip_store.py [--clips 17_10,85_12,60_01,85_14] [--bound 0.05]
        [--methods fixed,optimized,rd,predictive] [--repeat 3] [--no-hands] [--calibrate]
        [--data ../shared/data] [--out out/] [--json]

Each body clip (../shared/data/amass-cmu/named) and each Leap recording
(../shared/data/leap/decoded, fitted to the hand skeleton) is looped to one minute at its own
frame rate and compressed exactly as the store does (``store._compress_job`` with the store's
settings: every method at ``max_error_cm = --bound``, plus the old shipped default, fixed at
``tolerance_cm = 0.1``), the clip metadata included in the size.  Figures per clip: ratio (raw
float32 channel bytes over file bytes), mean joint error against the source by forward
kinematics (cm; for hands also over the tracked hand's joints only, the fit holding an absent
hand still), CPU seconds (``time.process_time``, best of ``--repeat``: the box is shared) and
the share of one core that costs at the clip's frame rate, and at 30 fps.  The shipped segment
length (``[clips] segment_s``, 10 s) is measured too: the minute cut into 10-s clips.

The Pi-class projection multiplies the share by :data:`PI_FACTOR`: the published time of the
Computer Language Benchmarks Game n-body program in plain Python on a Raspberry Pi 4
(Cortex-A72, 1.5 GHz, performance governor: 158.3 s for 5 M steps) over the same program's
time here (``--calibrate`` measures it again: 20.8 and 19.9 s in two runs, ×7.6 and ×8.0).
Plain Python is the coder's bottleneck (the range coder runs symbol by symbol); numpy on the
A72 (NEON) is closer, so the factor is an upper bound.

Skips a clip set (with a message) whose folder is absent; exits 2 when the shared data is.  Writes
``bench_clip_store.json`` and ``bench_clip_store.png`` (ratio against CPU share) under --out.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gateway.compress import store as store_module  # noqa: E402
from gateway.compress.clipfile import ClipMeta, with_metadata  # noqa: E402
from gateway.compress.codec import decompress  # noqa: E402
from gateway.compress.store import ClipStoreSettings  # noqa: E402
from gateway.errors import GatewayError  # noqa: E402
from gateway.formats import read_bvh, read_leap  # noqa: E402
from gateway.metrics import joint_distances  # noqa: E402
from gateway.skeleton.hand import fit_recording, tracked_joint_mask  # noqa: E402
from tools.report import data_absent, shared_data_dir  # noqa: E402

DATA = shared_data_dir()
BODY_UNIT_CM = 100.0  # AMASS files are metres
HAND_UNIT_CM = 0.1  # Leap positions are millimetres
#: Pi 4 / this machine for plain-Python n-body (see the module docstring).
PI4_NBODY_S = 158.3
PI4_NBODY_STEPS = 5_000_000
PI_FACTOR = 8.0
SEGMENT_S = 10.0
GOALS = {"ratio": 6.0, "error_cm": 0.05, "core_percent_30fps": 2.0, "hand_ratio": 4.0}


def looped_minute(motion):
    need = int(round(60.0 / motion.frame_time))
    reps = int(np.ceil(need / motion.frames))
    return motion.with_channels(np.concatenate([motion.channels] * reps)[:need])


def _settings(method: str, **target) -> ClipStoreSettings:
    return ClipStoreSettings.from_mapping({"directory": ".", "quota_bytes": 1 << 40,
                                           "method": method, **target})


def stored_clip(motion, settings: ClipStoreSettings) -> bytes:
    """What the store writes for ``motion``: its compression job, then its metadata."""
    data, _, error = store_module._compress_job(motion, settings)
    target, value = store_module.target_of(settings)
    return with_metadata(data, ClipMeta(1, 0, 0, time.time(), settings.method, target, value,
                                        error, True))


def measure(motion, unit_cm: float, settings: ClipStoreSettings, repeat: int,
            segment_frames: int | None = None, mask=None) -> dict:
    """Best-of-``repeat`` CPU seconds of storing ``motion`` (whole, or cut into segments) and
    the stored files' ratio and errors against the source."""
    pieces = [motion] if segment_frames is None else [
        motion.slice(k, k + segment_frames) for k in range(0, motion.frames, segment_frames)]
    best, files = math.inf, None
    for _ in range(repeat):
        cpu = time.process_time()
        files = [stored_clip(p, settings) for p in pieces]
        best = min(best, time.process_time() - cpu)
    decoded = np.concatenate([decompress(f).channels for f in files])
    distances = joint_distances(motion, motion.with_channels(decoded)) * unit_cm
    real = motion.skeleton.real_joints
    seconds = motion.frames * motion.frame_time
    out = {"ratio": round(motion.channels.size * 4 / sum(map(len, files)), 3),
           "bytes": sum(map(len, files)), "files": len(files),
           "error_cm": round(float(distances[:, real].mean()), 5),
           "cpu_s": round(best, 3), "seconds": round(seconds, 2), "fps": round(motion.fps, 2),
           "core_percent": round(100 * best / seconds, 3),
           "core_percent_30fps": round(100 * best / seconds * 30.0 / motion.fps, 3)}
    if mask is not None:
        out["tracked_error_cm"] = round(float(distances[:, real][mask[:, real]].mean()), 5)
    return out


def nbody_seconds(steps: int) -> float:
    """CPU seconds of the benchmarks game's plain-Python n-body for ``steps`` steps."""
    pi, days = 3.14159265358979323, 365.24
    solar = 4 * pi * pi
    bodies = [([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], solar)] + [
        ([x, y, z], [vx * days, vy * days, vz * days], m * solar) for x, y, z, vx, vy, vz, m in (
            (4.84143144246472090e+00, -1.16032004402742839e+00, -1.03622044471123109e-01,
             1.66007664274403694e-03, 7.69901118419740425e-03, -6.90460016972063023e-05,
             9.54791938424326609e-04),
            (8.34336671824457987e+00, 4.12479856412430479e+00, -4.03523417114321381e-01,
             -2.76742510726862411e-03, 4.99852801234917238e-03, 2.30417297573763929e-05,
             2.85885980666130812e-04),
            (1.28943695621391310e+01, -1.51111514016986312e+01, -2.23307578892655734e-01,
             2.96460137564761618e-03, 2.37847173959480950e-03, -2.96589568540237556e-05,
             4.36624404335156298e-05),
            (1.53796971148509165e+01, -2.59193146099879641e+01, 1.79258772950371181e-01,
             2.68067772490389322e-03, 1.62824170038242295e-03, -9.51592254519715870e-05,
             5.15138902046611451e-05))]
    pairs = [(bodies[i], b) for i in range(len(bodies) - 1) for b in bodies[i + 1:]]
    dt = 0.01
    cpu = time.process_time()
    for _ in range(steps):
        for ([x1, y1, z1], v1, m1), ([x2, y2, z2], v2, m2) in pairs:
            dx, dy, dz = x1 - x2, y1 - y2, z1 - z2
            mag = dt * ((dx * dx + dy * dy + dz * dz) ** (-1.5))
            b1m, b2m = m1 * mag, m2 * mag
            v1[0] -= dx * b2m
            v1[1] -= dy * b2m
            v1[2] -= dz * b2m
            v2[0] += dx * b1m
            v2[1] += dy * b1m
            v2[2] += dz * b1m
        for r, [vx, vy, vz], _m in bodies:
            r[0] += dt * vx
            r[1] += dt * vy
            r[2] += dt * vz
    return time.process_time() - cpu


def plot(rows: list[dict], bound: float, path: Path) -> None:
    """Ratio against CPU share at 30 fps, one marker per body clip and method (those that
    keep the bound: the old default's 1.2 cm is in the table only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.2, 4.6))
    for config in dict.fromkeys(r["config"] for r in rows
                                if r["kind"] == "body" and r["error_cm"] <= bound * 1.01):
        pts = [(r["core_percent_30fps"], r["ratio"], r["clip"]) for r in rows
               if r["kind"] == "body" and r["config"] == config]
        ax.scatter([p[0] for p in pts], [p[1] for p in pts], label=config, s=28)
    ax.axhline(GOALS["ratio"], color="grey", lw=0.8, ls="--")
    ax.axvline(GOALS["core_percent_30fps"], color="grey", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("CPU, % of a core at 30 fps (this machine)")
    ax.set_ylabel("compression ratio")
    ax.set_title(f"one-minute AMASS clips, mean joint error bound {bound:g} cm "
                 "(dashed: the goals)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clips", default="17_10,85_12,60_01,85_14")
    p.add_argument("--bound", type=float, default=store_module.DEFAULT_MAX_ERROR_CM,
                   help="max_error_cm every method is held to")
    p.add_argument("--methods", default="fixed,optimized,rd,predictive")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--no-hands", action="store_true")
    p.add_argument("--calibrate", action="store_true",
                   help="measure the Pi factor here (n-body, ~20 s)")
    p.add_argument("--data", type=Path, default=DATA, help="the shared data (default: "
                   "../shared/data beside the project)")
    p.add_argument("--out", type=Path, default=ROOT / "out")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if not args.data.is_dir():
        return data_absent(args.data)
    body_dir, hand_dir = args.data / "amass-cmu" / "named", args.data / "leap" / "decoded"
    load_before = os.getloadavg()
    factor, nbody = PI_FACTOR, None
    if args.calibrate:
        nbody = nbody_seconds(PI4_NBODY_STEPS // 10) * 10
        factor = PI4_NBODY_S / nbody
    configs = {f"{m}, max error {args.bound:g} cm": _settings(m, max_error_cm=args.bound)
               for m in args.methods.split(",")}
    configs["old default: fixed, tolerance 0.1 cm"] = _settings("fixed", tolerance_cm=0.1)
    default = f"{store_module.DEFAULT_METHOD}, max error {args.bound:g} cm"
    rows = []
    if body_dir.is_dir():
        for name in args.clips.split(","):
            path = body_dir / f"{name}_poses.bvh"
            if not path.exists():
                print(f"skip {name}: {path} is absent", file=sys.stderr)
                continue
            minute = looped_minute(read_bvh(path))
            for label, settings in configs.items():
                rows.append({"clip": name, "kind": "body", "config": label, **measure(
                    minute, BODY_UNIT_CM, settings, args.repeat)})
            if default in configs:
                seg = int(round(SEGMENT_S * minute.fps))
                rows.append({"clip": name, "kind": "body",
                             "config": f"{default}, {SEGMENT_S:g}-s segments", **measure(
                                 minute, BODY_UNIT_CM, configs[default], args.repeat, seg)})
    else:
        print(f"skip body clips: {body_dir} is absent", file=sys.stderr)
    if not args.no_hands and hand_dir.is_dir():
        hand_settings = _settings(store_module.DEFAULT_METHOD, max_error_cm=args.bound)
        for path in sorted(hand_dir.glob("*.json")):
            try:
                fit = fit_recording(read_leap(path))
            except GatewayError as exc:
                print(f"skip {path.name}: {exc}", file=sys.stderr)
                continue
            minute = looped_minute(fit.motion)
            reps = int(np.ceil(minute.frames / fit.motion.frames))
            valid = np.concatenate([fit.valid] * reps)[: minute.frames]
            mask = tracked_joint_mask(minute.skeleton, valid)
            real = minute.skeleton.real_joints
            fraction = float(mask[:, real].mean())
            rows.append({"clip": path.stem, "kind": "hand", "config": default, **measure(
                minute, HAND_UNIT_CM, hand_settings, args.repeat, mask=mask)})
            # the bound held on the tracked hand's joints alone (the absent hand holds still,
            # coded exactly, and would halve the mean)
            strict = _settings(store_module.DEFAULT_METHOD, max_error_cm=args.bound * fraction)
            rows.append({"clip": path.stem, "kind": "hand",
                         "config": f"{default} on tracked joints", **measure(
                             minute, HAND_UNIT_CM, strict, args.repeat, mask=mask)})
    elif not args.no_hands:
        print(f"skip hand clips: {hand_dir} is absent", file=sys.stderr)
    for r in rows:
        r["pi_core_percent_30fps"] = round(r["core_percent_30fps"] * factor, 2)
    load_after = os.getloadavg()
    result = {"rows": rows, "bound_cm": args.bound, "default": default, "goals": GOALS,
              "pi_factor": round(factor, 2), "nbody_5M_s_here": nbody and round(nbody, 2),
              "pi4_nbody_5M_s": PI4_NBODY_S, "repeat": args.repeat,
              "load_before": [round(x, 2) for x in load_before],
              "load_after": [round(x, 2) for x in load_after],
              "machine": platform.processor() or platform.machine(),
              "python": platform.python_version()}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_clip_store.json").write_text(json.dumps(result, indent=1) + "\n")
    if any(r["kind"] == "body" for r in rows):
        try:
            plot(rows, args.bound, args.out / "bench_clip_store.png")
        except ImportError:
            print("matplotlib missing (pip install -e '.[tools]'): no PNG", file=sys.stderr)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{'clip':22} {'config':44} {'ratio':>7} {'err cm':>8} {'tracked':>8} "
          f"{'CPU s':>6} {'%core':>6} {'%@30':>6} {'Pi %@30':>8}")
    for r in rows:
        tracked = f"{r['tracked_error_cm']:8.4f}" if "tracked_error_cm" in r else f"{'':8}"
        print(f"{r['clip']:22} {r['config']:44} {r['ratio']:7.2f} {r['error_cm']:8.4f} "
              f"{tracked} {r['cpu_s']:6.3f} {r['core_percent']:6.2f} "
              f"{r['core_percent_30fps']:6.2f} {r['pi_core_percent_30fps']:8.2f}")
    print(f"Pi factor {factor:.2f}"
          + (f" (n-body 5 M steps here {nbody:.1f} s, Pi 4 {PI4_NBODY_S} s)" if nbody else "")
          + f"; load average before {load_before[0]:.2f}, after {load_after[0]:.2f}; best of "
          f"{args.repeat}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
