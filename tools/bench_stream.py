"""Benchmark: stream encode and decode cost in µs per frame, on one core.

The 31-joint ``cmu_60_01.bvh`` skeleton from the shared data, resampled to 30 and 120 fps, each
method, decoding lossless and through the thesis loss model.  The decoder is fed as a live
decoder is: one frame's datagrams, then ``pop_ready``.  Goals: encode ≤ 80 µs per
frame at 120 fps, decode ≤ 660 µs per frame (lossy included).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: BLAS threads would spread the work

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gateway.formats import read_bvh  # noqa: E402
from gateway.progress import track  # noqa: E402
from gateway.skeleton.resample import resample  # noqa: E402
from gateway.stream import StreamParams, packet  # noqa: E402
from gateway.stream.channel import loss_trace  # noqa: E402
from gateway.stream.decoder import StreamDecoder  # noqa: E402
from gateway.stream.encoder import StreamEncoder  # noqa: E402
from tools.report import data_absent, shared_data_dir  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

CLIP = shared_data_dir() / "cmu-original" / "cmu_60_01.bvh"


def bench_encode(motion, params, repeat: int) -> tuple[float, list[list[bytes]]]:
    best = np.inf
    for _ in range(repeat):
        enc = StreamEncoder(motion.skeleton, motion.fps, params, 1, seed=0)
        per_frame = []
        t0 = time.process_time()
        for frame in motion.channels:
            per_frame.append(enc.push(frame))
        per_frame.append(enc.flush())
        best = min(best, time.process_time() - t0)
    return best / motion.frames * 1e6, per_frame


def bench_decode(motion, per_frame, loss: float, bp: str, repeat: int) -> tuple[float, dict]:
    trace = loss_trace("thesis", sum(len(x) for x in per_frame) + 10, loss, 12.0, seed=1)
    delivered, i = [], 0
    for datagrams in per_frame:
        kept = []
        for d in datagrams:
            if packet.is_data(d):
                i += 1
                if trace[i - 1]:
                    continue
            kept.append(d)
        delivered.append(kept)
    best, counters = np.inf, {}
    for _ in range(repeat):
        dec = StreamDecoder(bp_backend=bp)
        t0 = time.process_time()
        for datagrams in delivered:
            for d in datagrams:
                dec.feed(d)
            dec.pop_ready()
        dec.finish()
        best = min(best, time.process_time() - t0)
        counters = dict(dec.counters)
    return best / motion.frames * 1e6, counters


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", type=Path, default=CLIP)
    parser.add_argument("--frames", type=int, default=1200, help="frames per run")
    parser.add_argument("--methods", default="simple,interleaved,ildpc,v2,v3")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    args = parser.parse_args()
    if not args.clip.is_file():
        return data_absent(args.clip)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    source = read_bvh(args.clip)
    rows = []
    for fps in (30.0, 120.0):
        motion = resample(source, fps).slice(0, args.frames)
        for method in track(args.methods.split(","), f"{fps:.0f} fps"):
            # v2's and v3's budget is bytes per second: about 400 bytes per frame at either
            # rate.
            params = StreamParams(method=method, budget=400.0 * fps)
            enc_us, per_frame = bench_encode(motion, params, args.repeat)
            for loss in (0.0, 0.4, 0.6):
                lossy_ldpc = method == "ildpc" and loss
                for bp in (("ldpc", "numpy", "ldpc-osd") if lossy_ldpc else ("ldpc",)):
                    dec_us, counters = bench_decode(motion, per_frame, loss, bp, args.repeat)
                    rows.append({"fps": fps, "method": method, "loss": loss, "bp": bp,
                                 "frames": motion.frames, "encode_us_per_frame": enc_us,
                                 "decode_us_per_frame": dec_us,
                                 "repaired": counters["recovered_ldpc"],
                                 "interpolated": counters["interpolated"]})
    doc = {"clip": str(args.clip), "joints": len(source.skeleton.real_joints),
           "machine": f"{platform.machine()} {os.cpu_count()} cpus, {platform.processor()}",
           "python": platform.python_version(), "numpy": np.__version__,
           "goals_us": {"encode_120fps": 80, "decode": 660}, "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_stream.json").write_text(json.dumps(doc, indent=1))
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{args.clip.name}: {doc['joints']} joints, {args.frames} frames, one core, "
          f"{doc['machine']}")
    print(f"{'fps':>5} {'method':<12} {'loss':>5} {'bp':<8} {'encode µs/f':>12} "
          f"{'decode µs/f':>12} {'repaired':>10} {'interp':>8}")
    for r in rows:
        print(f"{r['fps']:5.0f} {r['method']:<12} {r['loss']:5.0%} {r['bp']:<8} "
              f"{r['encode_us_per_frame']:12.1f} {r['decode_us_per_frame']:12.1f} "
              f"{r['repaired']:10d} {r['interpolated']:8d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
