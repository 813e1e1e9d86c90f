"""``simulate``: send a clip through the stream encoder, a lossy channel and the decoder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gateway.commands.common import add_motion_options, check_output, read_motion_arg
from gateway.daemon.codec import COUNTER_WORDS, public_counters
from gateway.errors import GatewayError
from gateway.formats import write_bvh
from gateway.progress import track
from gateway.skeleton.kinematics import bake_axes
from gateway.skeleton.resample import resample
from gateway.stream.channel import LOSS_MODELS
from gateway.stream.ldpc import BACKENDS, DEFAULT_BACKEND
from gateway.stream.params import DEFAULT_METHOD, METHODS, StreamParams
from gateway.stream.simulate import RESULT_FIELDS, simulate, summarise


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="stream a clip through a lossy channel and measure RMSE")
    p.add_argument("clip", type=Path)
    add_motion_options(p, "an AMC clip")
    p.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD)
    p.add_argument("--budget", type=float, default=0.0,
                   help="bytes per second for v3, v2, v2-ldpc, repetition and erasure (0: "
                        "automatic, about what ildpc sends)")
    p.add_argument("--packets-per-frame", type=int, default=0, help="0: from the budget")
    p.add_argument("--lookahead", type=int, default=30, help="decoder lookahead (frames)")
    p.add_argument("--loss", type=float, default=0.6, help="requested loss rate (0..1)")
    p.add_argument("--burst", type=float, default=12.0, help="requested mean burst (packets)")
    p.add_argument("--loss-model", choices=LOSS_MODELS, default="thesis")
    p.add_argument("--fps", type=float, default=30.0, help="resample the clip to this rate first")
    p.add_argument("--interleave-window", type=int, default=30, help="D_I in frames")
    p.add_argument("--syndrome-offset", type=int, default=15, help="D_L in frames")
    p.add_argument("--syndrome-bits", type=int, default=96)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--bp", choices=BACKENDS, default=DEFAULT_BACKEND,
                   help="belief-propagation implementation (ldpc-osd: BP then OSD-0, beyond "
                   "the thesis)")
    p.add_argument("--out", type=Path, help="write the first seed's decoded motion as BVH")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_simulate)


def run_simulate(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise GatewayError(f"--seeds must be at least 1, got {args.seeds}")
    if not 0 <= args.loss < 1:
        raise GatewayError(f"--loss must be in [0, 1), got {args.loss}")
    if not args.burst >= 1:
        raise GatewayError(f"--burst must be at least 1 packet, got {args.burst}")
    if args.fps and not 0 < args.fps < 1e5:
        raise GatewayError(f"--fps must be a positive rate, got {args.fps}")
    if args.out is not None:
        check_output(args.out, args.clip, option="--out")
    params = StreamParams(method=args.method, interleave_window=args.interleave_window,
                          syndrome_offset=args.syndrome_offset, syndrome_bits=args.syndrome_bits,
                          budget=args.budget, packets_per_frame=args.packets_per_frame,
                          lookahead=args.lookahead)
    motion = read_motion_arg(args, args.clip)
    if motion.skeleton.has_axes:
        motion = bake_axes(motion)
    if args.fps and abs(motion.fps - args.fps) > 1e-6:
        motion = resample(motion, args.fps)
    runs = []
    for seed in track(range(args.seeds), "seeds", enabled=not args.json):
        result = simulate(motion, params, loss=args.loss, burst=args.burst,
                          loss_model=args.loss_model, seed=seed, bp_backend=args.bp)
        runs.append(public_counters(result.stats))
        if seed == 0 and args.out:
            write_bvh(result.decoded, args.out)
    summary = summarise(runs)
    doc = {"clip": str(args.clip), "method": args.method, "loss_model": args.loss_model,
           "requested_loss": args.loss, "requested_burst": args.burst, "fps": motion.fps,
           "frames": motion.frames, "params": params.to_dict(),
           "seeds": [{"seed": i, **r} for i, r in enumerate(runs)],
           "mean": {k: v["mean"] for k, v in summary.items()},
           "std": {k: v["std"] for k, v in summary.items()}}
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{args.clip}: {motion.frames} frames at {motion.fps:g} fps, method {args.method}, "
          f"{args.loss_model} loss {args.loss:.0%} burst {args.burst:g}, {args.seeds} seeds")
    for key in (COUNTER_WORDS.get(k, k) for k in RESULT_FIELDS):
        print(f"  {key:<18} {summary[key]['mean']:12.4f} ± {summary[key]['std']:.4f} (std)")
    if args.out:
        print(f"wrote {args.out} (seed 0)")
    return 0
