"""Decoder service cost: many concurrent streams through one DecoderService, BVH sinks included.

Pre-encodes the bundled clip (resampled to 30 fps, looped to ``--seconds``) once per stream
id, drops DATA datagrams by the simulator's Gilbert trace when ``--loss`` > 0, then times, on one
core, the service's own path: routing by stream id, per-stream decode, the BVH sinks and session
close.  Reports CPU seconds, µs per decoded frame and how many 30-fps streams one core could
serve at that cost (the goals: 100 at 30 % loss, 60 at 60 %), and the load average.  On a
shared box ``--repeat N`` runs each row N times and keeps the least CPU (others' load only
adds to it).

    .venv/bin/python -m tools.bench_decoder_service [--streams 1 8 32] [--loss 0 0.3 0.6]
        [--methods v3 v2] [--seconds 20] [--batch 4] [--repeat 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from gateway.config import parse_decoder_config
from gateway.daemon.decoder import DecoderService
from gateway.daemon.systemd import Notifier
from gateway.formats import read_bvh
from gateway.skeleton.model import Motion
from gateway.skeleton.resample import resample
from gateway.stream.channel import loss_trace
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import DEFAULT_METHOD, StreamParams
from gateway.stream.relay import is_data

ROOT = Path(__file__).resolve().parents[1]

CLIP = ROOT / "firmware-config" / "clips" / "cmu_60_01_short.bvh"
#: 30-fps streams per core the decoder service is to serve, by loss rate.
GOALS = {0.3: 100, 0.6: 60}


def encoded(motion, stream_id: int, loss: float, seed: int, method: str = DEFAULT_METHOD
            ) -> list[bytes]:
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(method=method), stream_id,
                            seed=seed)
    out = [d for row in motion.channels for d in encoder.push(row)] + encoder.flush()
    if loss <= 0:
        return out
    trace = loss_trace("gilbert", len(out), loss, 12.0, seed)
    kept, k = [], 0
    for d in out:
        if is_data(d):
            k += 1
            if trace[k - 1]:
                continue
        kept.append(d)
    return kept


def run(motion, streams: int, loss: float, batch: int = 4, method: str = DEFAULT_METHOD
        ) -> dict:
    feeds = [encoded(motion, 1000 + s, loss, s, method) for s in range(streams)]
    with tempfile.TemporaryDirectory() as out:
        config = parse_decoder_config({"network": {"listen": "127.0.0.1:0"},
                                       "sessions": {"output_dir": out,
                                                    "max_streams": max(streams, 1),
                                                    "decode_batch_frames": batch}})
        service = DecoderService(config, Notifier(""))
        longest = max(map(len, feeds))
        began = time.process_time()
        for k in range(longest):  # interleave the streams as they would arrive
            for feed in feeds:
                if k < len(feed):
                    service.feed(feed[k], now=0.0)
            if k % 8 == 0:
                service.service_sessions(0.0)
        service.service_sessions(0.0)
        for session in list(service.sessions.values()):
            service.close_session(session, "benchmark end", 0.0)
        cpu = time.process_time() - began
        service.receiver.close()
        frames = motion.frames * streams
        written = sum(read_bvh(p).frames for p in Path(out).glob("stream-*.bvh"))
    us = cpu / frames * 1e6
    return {"method": method, "streams": streams, "loss": loss, "batch": batch, "frames": frames,
            "frames_written": written,
            "datagrams": sum(map(len, feeds)), "cpu_s": cpu, "us_per_frame": us,
            "streams_30fps_per_core": 1e6 / (us * 30.0)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--streams", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--loss", type=float, nargs="+", default=[0.0, 0.3, 0.6])
    parser.add_argument("--seconds", type=float, default=20.0,
                        help="session length: the 4-s clip looped (default 20)")
    parser.add_argument("--batch", type=int, default=4,
                        help="[sessions] decode_batch_frames (default 4)")
    parser.add_argument("--methods", nargs="+", default=[DEFAULT_METHOD],
                        help=f"stream methods to compare (default {DEFAULT_METHOD}, the default "
                             f"method)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs per row, the least CPU kept (default 1)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    args = parser.parse_args()
    clip = resample(read_bvh(CLIP), 30.0)
    for method in args.methods:  # warm-up: lazy imports (ldpc) are not part of the cost
        run(clip.slice(0, 60), 1, 0.3, method=method)
    frames = max(round(args.seconds * clip.fps), 1)
    laps = -(-frames // clip.frames)
    motion = Motion(clip.skeleton, np.concatenate([clip.channels] * laps)[:frames],
                    clip.frame_time, clip.unit_cm)
    load_before = os.getloadavg()[0]
    rows = [min((run(motion, n, loss, args.batch, m) for _ in range(max(args.repeat, 1))),
                key=lambda r: r["cpu_s"])
            for m in args.methods for loss in args.loss for n in args.streams]
    report = {"seconds": frames / clip.fps, "batch": args.batch, "repeat": args.repeat,
              "load_before": round(load_before, 2),
              "load_after": round(os.getloadavg()[0], 2), "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_decoder_service.json").write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{report['seconds']:.0f}-s sessions, decode_batch_frames = {args.batch}, "
          f"least CPU of {max(args.repeat, 1)}, load average "
          f"{report['load_before']} → {report['load_after']} (CPU s are per process)")
    print(f"{'method':>7} {'streams':>8} {'loss':>5} {'frames':>7} {'datagrams':>9} "
          f"{'CPU s':>7} {'µs/frame':>9} {'30-fps streams/core':>20}")
    for r in rows:
        print(f"{r['method']:>7} {r['streams']:>8} {r['loss']:>5.2f} {r['frames']:>7} "
              f"{r['datagrams']:>9} {r['cpu_s']:>7.2f} {r['us_per_frame']:>9.0f} "
              f"{r['streams_30fps_per_core']:>20.1f}")
    for m in args.methods:
        for loss, goal in GOALS.items():
            at = [r for r in rows if r["loss"] == loss and r["method"] == m]
            if at:
                worst = min(r["streams_30fps_per_core"] for r in at)
                print(f"{m} streams/core at {loss:.0%} loss: {worst:.1f} (fewest over the "
                      f"stream counts; goal ≥ {goal})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
