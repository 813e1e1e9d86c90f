"""Body-fit benchmark: keypoints synthesised from AMASS CMU clips (1 cm noise, 5% dropouts) run
through the depthai-replay source's path; mean joint position error of the fitted skeleton (cm).

The error is the distance between each fitted joint that sits at a keypoint (hips, knees,
ankles, shoulders, elbows, wrists, nose) and the noise-free keypoint, averaged over frames and
joints.  The goal is <= 2 cm.  Speed: CPU milliseconds per frame of the source path
(conditioning and fitting, one frame at a time as the daemon runs it), best of ``--repeat``
runs; the goal is <= 1.5 ms.

    .venv/bin/python -m tools.bench_body_fit [--clips 60_01 17_10] [--json] [--out out/]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from gateway.formats import read_motion
from gateway.formats.keypoints import LAYOUTS
from gateway.skeleton.body_fit import JOINT_KEYPOINTS
from gateway.skeleton.kinematics import forward_kinematics
from gateway.sources.depthai import (
    DepthAISettings,
    KeypointSource,
    StreamFeed,
    load_settings,
)
from gateway.testing.keypoint_synth import (
    camera_facing,
    synthesise,
    world_keypoints_cm,
)
from tools.report import data_absent, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]

DATA = shared_data_dir() / "amass-cmu" / "named"
GOAL_CM = 2.0
SPEED_GOAL_MS = 1.5  # CPU ms per frame for the whole source path


def run_clip(path: Path, noise_cm: float, dropout: float, seed: int,
             settings: DepthAISettings, repeat: int = 1) -> dict:
    motion = read_motion(path)
    truth = world_keypoints_cm(motion)
    camera = camera_facing(truth)
    frames = synthesise(truth, camera, motion.fps, noise_cm, dropout, seed)
    settings = DepthAISettings(**{**settings.__dict__,
                                  "camera_height_mm": 10.0 * camera.position_cm[1]})
    cpu_s = []
    for _ in range(max(1, repeat)):
        source = KeypointSource(StreamFeed(frames=frames), settings)
        start = time.process_time()
        source.open()
        out = []
        while (frame := source.read()) is not None:
            out.append(frame)
        cpu_s.append(time.process_time() - start)
    elapsed = min(cpu_s)
    channels = np.stack([f.channels for f in out])
    fitted = forward_kinematics(source.skeleton, channels)
    names = LAYOUTS["coco17"]
    joints = [source.skeleton.index(j) for j in JOINT_KEYPOINTS]
    kps = [names.index(k) for k in JOINT_KEYPOINTS.values()]
    # The source's world is the camera's, raised by its height: same as truth minus the
    # camera's horizontal position.
    expected = truth - camera.position_cm * np.array([1.0, 0.0, 1.0])
    err = np.linalg.norm(fitted[:, joints] - expected[: len(out), kps], axis=-1)
    noisy_err = np.linalg.norm(
        np.stack([source.mount.to_world_cm(f.spatial_mm) for f in frames])[:, kps]
        - expected[:, kps], axis=-1)
    valid = np.array([f.valid for f in out])
    return {"clip": path.stem.replace("_poses", ""), "frames": len(out),
            "mpjpe_cm": float(err.mean()), "p95_cm": float(np.percentile(err, 95)),
            "raw_keypoint_error_cm": float(np.median(noisy_err)),
            "valid_frames": float(valid.mean()), "fit_ms_per_frame": 1e3 * elapsed / len(out),
            "fit_cpu_s_runs": cpu_s,
            "per_joint_cm": dict(zip(JOINT_KEYPOINTS, map(float, err.mean(axis=0)), strict=True))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", nargs="*", help="clip stems (default: all named clips and "
                        "the uneven-terrain walks)")
    parser.add_argument("--noise-cm", type=float, default=1.0)
    parser.add_argument("--dropout", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lag", type=int, default=None, help="smoothing half-window (frames)")
    parser.add_argument("--data", type=Path, default=DATA,
                        help="folder of the AMASS named clips (default: ../shared/data/...)")
    parser.add_argument("--repeat", type=int, default=5,
                        help="runs of the fit per clip; the fastest counts (shared box)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    args = parser.parse_args()
    data = args.data
    if not data.is_dir():
        return data_absent(data)
    paths = sorted(data.glob("*_poses.bvh")) + sorted((data / "uneven-terrain-36").glob("*.bvh"))
    if args.clips:
        paths = [p for p in paths if p.stem.replace("_poses", "") in args.clips]
    settings = load_settings()
    if args.lag is not None:
        settings = DepthAISettings(**{**settings.__dict__, "lag_frames": args.lag})
    load_before = os.getloadavg()
    rows = [run_clip(p, args.noise_cm, args.dropout, args.seed, settings, args.repeat)
            for p in paths]
    load_after = os.getloadavg()
    frames = sum(r["frames"] for r in rows)
    overall = sum(r["mpjpe_cm"] * r["frames"] for r in rows) / frames
    ms_per_frame = sum(r["fit_ms_per_frame"] * r["frames"] for r in rows) / frames
    result = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "noise_cm": args.noise_cm, "dropout": args.dropout, "lag_frames":
              settings.lag_frames, "clips": rows, "mpjpe_cm": overall, "goal_cm": GOAL_CM,
              "goal_met": overall <= GOAL_CM, "fit_ms_per_frame": ms_per_frame,
              "speed_goal_ms": SPEED_GOAL_MS, "repeat": args.repeat,
              "load_average_before": load_before, "load_average_after": load_after}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_body_fit.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"body fit: {args.noise_cm:g} cm noise, {100 * args.dropout:g}% dropouts, "
          f"lag {settings.lag_frames} frames")
    print(f"{'clip':<10} {'frames':>7} {'MPJPE cm':>9} {'p95 cm':>7} {'raw kp cm':>10} "
          f"{'valid':>6} {'ms/frame':>9}")
    for r in rows:
        print(f"{r['clip']:<10} {r['frames']:>7} {r['mpjpe_cm']:>9.2f} {r['p95_cm']:>7.2f} "
              f"{r['raw_keypoint_error_cm']:>10.2f} {r['valid_frames']:>6.1%} "
              f"{r['fit_ms_per_frame']:>9.2f}")
    print(f"{'all':<10} {frames:>7} {overall:>9.2f}   goal <= {GOAL_CM:g} cm: "
          f"{'met' if overall <= GOAL_CM else 'MISSED'}")
    print(f"CPU ms per frame (condition + fit, best of {args.repeat}): {ms_per_frame:.2f}, "
          f"goal <= {SPEED_GOAL_MS:g}: {'met' if ms_per_frame <= SPEED_GOAL_MS else 'MISSED'}; "
          f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
