"""Thesis Tables 3.1/3.2 and Fig. 3.5 reproduced on AMASS CMU 17_10 and 85_12, plus the
rate–distortion curve, ACL's figures beside ours, range coder vs lzma, and speed.

    .venv/bin/python -m tools.table_3_1 [--out out/] [--json] [--quick] [--iterations 20]
        [--skip curve --skip speed]

Needs ../shared/data/amass-cmu/named (skips a clip that is absent).  Writes
``rate_distortion.png``, ``heuristic_iterations.png`` and ``table_3_1.json`` under --out.
Hand clips (Leap recordings, finger PCA, RMSE_End over fingertips): tools/table_3_hands.py.
"""

from __future__ import annotations

import argparse
import json
import lzma
import platform
import sys
import time
from pathlib import Path

import numpy as np

from gateway.compress.clipfile import decode_clip
from gateway.compress.codec import compress, decompress, raw_bytes
from gateway.compress.entropy import encode_ints
from gateway.formats import read_bvh
from gateway.metrics import rmse
from gateway.progress import track
from tools.bench_compress import minute_of
from tools.report import data_absent, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]

DATA = shared_data_dir() / "amass-cmu" / "named"
UNIT_CM = 100.0  # AMASS files are metres

#: name → (ratio of the thesis table, thesis fixed cm, thesis heuristic cm, our goal cm)
CLIPS = {"17_10": (62.0, 3.65, 2.6, 1.3), "85_12": (58.0, 4.72, 4.48, 2.2)}
#: ACL on the same clips: setting → (ratio, mean joint error cm), and our goal ratio
ACL = {
    "17_10": {"default": (2.93, 0.003), "0.1 cm": (4.04, 0.030), "1 cm": (6.30, 0.300)},
    "85_12": {"default": (2.84, 0.003), "0.1 cm": (3.92, 0.031), "1 cm": (6.07, 0.292)},
}
ACL_GOAL = {"0.1 cm": 8.0, "1 cm": 12.0}
RD_RATIOS = (5, 10, 20, 30, 45, 62, 80, 100)
#: The heuristic exactly as the thesis sets it (RMSE_End, i+/i− by ΔCost), beside the default
#: (all joints, ranked per bit; see heuristic.HEURISTIC_DEFAULTS).
THESIS_HEURISTIC = "optimized (thesis setting)"
THESIS_SETTING = {"method": "optimized", "cost": "end", "heuristic": {"rank": "cost"}}
#: Methods run at ACL's errors (``--max-mean-error``): rd, and predictive (the high-fidelity end).
ACL_METHODS = ("rd", "predictive")
#: Error bounds (cm) of the predictive method's points on the rate–distortion curve.
PREDICTIVE_ERRORS = (0.01, 0.03, 0.1, 0.3, 1.0)


def load(name: str):
    path = DATA / f"{name}_poses.bvh"
    if not path.exists():
        print(f"skip {name}: {path} not present", file=sys.stderr)
        return None
    return read_bvh(path)


def run(motion, **kw) -> dict:
    cpu = time.process_time()
    result = compress(motion, unit_cm=UNIT_CM, **kw)
    cpu = time.process_time() - cpu
    started, decode_cpu = time.perf_counter(), time.process_time()
    decoded = decompress(result.data)
    decode_s = time.perf_counter() - started
    decode_cpu = time.process_time() - decode_cpu
    check = rmse(motion, decoded, unit_cm=UNIT_CM)
    out = result.summary()
    out["_data"] = result.data  # popped before the report is written
    # the machine is shared: CPU seconds say what the code costs, wall seconds what we waited
    out.update(decode_seconds=round(decode_s, 4), decode_cpu_seconds=round(decode_cpu, 4),
               cpu_seconds=round(cpu, 4), rmse_check_cm=round(check, 6),
               realtime=round(motion.duration / result.seconds, 2),
               realtime_cpu=round(motion.duration / max(cpu, 1e-9), 2),
               history_cm=[round(h, 5) for h in result.history])
    return out


def payload_symbols(data: bytes) -> list[int]:
    """The integers the coder codes, in payload order (for the lzma comparison)."""
    clip = decode_clip(data)
    symbols = []
    for c in clip.curves:
        symbols.append(2 * len(c.knots) + int(c.uniform))
        if not c.uniform:
            symbols.extend((np.diff(np.concatenate([[0], c.knots])) - 1).tolist())
        symbols.append(c.predictor)
        symbols.extend(c.residuals().tolist())
    return symbols


def zigzag_varints(values: list[int]) -> bytes:
    out = bytearray()
    for v in values:
        n = 2 * v if v >= 0 else -2 * v - 1
        while True:
            b = n & 0x7F
            n >>= 7
            out.append(b | (0x80 if n else 0))
            if not n:
                break
    return bytes(out)


def coder_vs_lzma(data: bytes) -> dict:
    symbols = payload_symbols(data)
    started = time.perf_counter()
    ours = encode_ints(symbols)
    ours_s = time.perf_counter() - started
    raw = zigzag_varints(symbols)
    xz = lzma.compress(raw, preset=9 | lzma.PRESET_EXTREME)
    raw_lzma = lzma.compress(raw, format=lzma.FORMAT_RAW,
                             filters=[{"id": lzma.FILTER_LZMA2, "preset": 9 | lzma.PRESET_EXTREME}])
    return {"symbols": len(symbols), "varint_bytes": len(raw), "range_coder_bytes": len(ours),
            "lzma_raw_bytes": len(raw_lzma), "xz_bytes": len(xz),
            "range_coder_seconds": round(ours_s, 4)}


def one_minute(motions) -> object:
    """A 60 s motion at 30 fps from the clips back to back (same AMASS skeleton)."""
    return minute_of(motions)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true", help="fewer rate–distortion points")
    ap.add_argument("--iterations", type=int, default=20, help="heuristic MaxIter")
    ap.add_argument("--acl-default", action="store_true",
                    help="also match ACL's default (0.003 cm; slow: knots nearly every frame)")
    ap.add_argument("--no-curve", action="store_true",
                    help="reuse the rate–distortion points of an existing table_3_1.json")
    ap.add_argument("--speed-only", action="store_true",
                    help="only the one-minute speed measurements (merged into an existing "
                    "table_3_1.json under --out)")
    ap.add_argument("--skip", action="append", choices=("curve", "speed"), default=[],
                    help="leave out the rate–distortion curve or the one-minute speed runs "
                    "(repeatable)")
    ap.add_argument("--rd-iterations", type=int, default=4,
                    help="heuristic MaxIter for the rate–distortion curve's points")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        return data_absent(DATA)
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "command": " ".join(["tools/table_3_1.py", *(argv or sys.argv[1:])]),
              "python": platform.python_version(), "clips": {}}
    motions = {}
    previous = args.out / "table_3_1.json"
    if args.speed_only and previous.exists():
        report = {**json.loads(previous.read_text()), "machine": report["machine"]}
    for name, (ratio, th_fixed, th_heur, goal) in track(CLIPS.items(), "clips",
                                                        total=len(CLIPS)):
        motion = load(name)
        if motion is None:
            continue
        motions[name] = motion
        if args.speed_only:
            continue
        entry = {"frames": motion.frames, "duration_s": motion.duration,
                 "raw_bytes": raw_bytes(motion), "ratio": ratio,
                 "thesis": {"fixed_cm": th_fixed, "heuristic_cm": th_heur}, "goal_cm": goal}
        for method in ("fixed", "optimized", "rd", THESIS_HEURISTIC):
            kw = THESIS_SETTING if method == THESIS_HEURISTIC else {"method": method}
            entry[method] = run(motion, ratio=ratio, max_iter=args.iterations, **kw)
            data = entry[method].pop("_data")
            if method == "rd":
                rd_data = data
            print(f"{name} {method:9s} {entry[method]['ratio']:.2f}:1 "
                  f"{entry[method]['rmse_cm']:.3f} cm ({entry[method]['seconds']:.1f} s)",
                  file=sys.stderr)
        entry["acl"] = {}
        for setting, (acl_ratio, acl_err) in ACL[name].items():
            if setting == "default" and not args.acl_default:
                continue
            row = {"acl_ratio": acl_ratio, "acl_error_cm": acl_err,
                   "goal_ratio": ACL_GOAL.get(setting)}
            for method in ACL_METHODS:
                row[method] = run(motion, max_error_cm=acl_err, method=method)
                row[method].pop("_data")
                print(f"{name} ACL {setting}: {method} {row[method]['ratio']:.2f}:1 at "
                      f"{row[method]['rmse_cm']:.4f} cm", file=sys.stderr)
            entry["acl"][setting] = row
        entry["coder"] = coder_vs_lzma(rd_data)  # the rd clip at the table ratio
        ratios = (10, 30, 62, 100) if args.quick else RD_RATIOS
        if "curve" in args.skip:
            ratios = ()
            entry["rate_distortion"] = {}
        elif args.no_curve and previous.exists():
            old = json.loads(previous.read_text()).get("clips", {}).get(name, {})
            ratios = () if "rate_distortion" in old else ratios
            entry["rate_distortion"] = old.get("rate_distortion", {})
        if ratios:
            entry["rate_distortion"] = {
                m: [[r, run(motion, ratio=r, method=m, max_iter=args.rd_iterations)["rmse_cm"]]
                    for r in ratios] for m in ("fixed", "optimized", "rd")}
            # the predictive method's own range: the high-fidelity end
            entry["rate_distortion"]["predictive"] = [
                [round(p["ratio"], 3), p["rmse_cm"]] for p in
                (run(motion, max_error_cm=e, method="predictive") for e in PREDICTIVE_ERRORS)]
        report["clips"][name] = entry
    if motions and "speed" not in args.skip:
        minute = one_minute(list(motions.values()))
        speed = {}
        for label, kw in (("old store default: fixed, tolerance 0.1 cm", {"tolerance_cm": 0.1}),
                          ("fixed, mean error ≤ 1 cm", {"max_error_cm": 1.0}),
                          ("fixed, ratio 62", {"ratio": 62.0}),
                          ("optimized, ratio 62", {"ratio": 62.0, "method": "optimized"}),
                          ("rd, ratio 62", {"ratio": 62.0, "method": "rd"})):
            r = run(minute, **kw)
            speed[label] = {"compress_s": r["seconds"], "realtime": r["realtime"],
                            "compress_cpu_s": r["cpu_seconds"], "realtime_cpu": r["realtime_cpu"],
                            "decompress_s": r["decode_seconds"],
                            "decompress_cpu_s": r["decode_cpu_seconds"], "ratio": r["ratio"],
                            "rmse_cm": r["rmse_cm"]}
        report["one_minute"] = speed
    (args.out / "table_3_1.json").write_text(json.dumps(report, indent=1))
    draw(report, args.out)
    if args.json:
        print(json.dumps(report))
    else:
        print_tables(report)
    return 0


def print_tables(report: dict) -> None:
    print(f"machine: {report['machine']}, Python {report['python']}")
    print("\nTable 3.1/3.2 — RMSE (cm) at the thesis's ratios")
    print(f"{'clip':6} {'method':10} {'ratio':>8} {'RMSE':>7} {'RMSE_End':>9} {'max':>7} "
          f"{'thesis':>7} {'goal':>6} {'iter':>5} {'CPU s':>7} {'×rt':>6}")
    for name, e in report["clips"].items():
        for method, thesis in (("fixed", e["thesis"]["fixed_cm"]),
                               ("optimized", e["thesis"]["heuristic_cm"]), ("rd", None),
                               (THESIS_HEURISTIC, None)):
            if method not in e:
                continue
            r = e[method]
            label = "opt.thesis" if method == THESIS_HEURISTIC else method
            print(f"{name:6} {label:10} {r['ratio']:7.2f}: {r['rmse_cm']:7.3f} "
                  f"{r['rmse_end_cm']:9.3f} {r['peak_error_cm']:7.2f} "
                  f"{thesis if thesis else '':>7} {e['goal_cm'] if method == 'rd' else '':>6} "
                  f"{r['iterations']:5d} {r.get('cpu_seconds', r['seconds']):7.2f} "
                  f"{r.get('realtime_cpu', r['realtime']):6.1f}")
        print(f"{'':6} optimized/fixed = {e['optimized']['rmse_cm'] / e['fixed']['rmse_cm']:.3f}"
              f" (goal ≤ 0.9; thesis {e['thesis']['heuristic_cm'] / e['thesis']['fixed_cm']:.2f})"
              f"; RMSE_End {e['optimized']['rmse_end_cm'] / e['fixed']['rmse_end_cm']:.3f}")
        if THESIS_HEURISTIC in e:
            t = e[THESIS_HEURISTIC]
            print(f"{'':6} thesis setting/fixed = {t['rmse_cm'] / e['fixed']['rmse_cm']:.3f}"
                  f"; RMSE_End {t['rmse_end_cm'] / e['fixed']['rmse_end_cm']:.3f}")
    print("\nAgainst ACL (ratio at ACL's mean error; ours: --max-mean-error with each method)")
    print(f"{'clip':6} {'setting':8} {'ACL':>12} {'method':>11} {'ours':>18} {'goal':>7}")
    for name, e in report["clips"].items():
        for setting, a in e["acl"].items():
            goal = f"≥{a['goal_ratio']:.0f}:1" if a["goal_ratio"] else ""
            for method in ACL_METHODS:
                o = a[method]
                print(f"{name:6} {setting:8} {a['acl_ratio']:5.2f}:1 {a['acl_error_cm']:.3f}"
                      f" {method:>11} {o['ratio']:7.2f}:1 {o['rmse_cm']:.4f} cm {goal:>7}")
    print("\nEntropy coder on the same symbols (rd clip at the table ratio)")
    for name, e in report["clips"].items():
        c = e["coder"]
        print(f"{name:6} {c['symbols']} symbols: varints {c['varint_bytes']} B, range coder "
              f"{c['range_coder_bytes']} B, lzma raw {c['lzma_raw_bytes']} B, xz "
              f"{c['xz_bytes']} B")
    if "one_minute" in report:
        print("\nOne-minute clip (30 fps; per clip and more settings: tools/bench_compress.py)")
        for label, s in report["one_minute"].items():
            print(f"  {label:40s} compress {s['compress_cpu_s']:6.2f} s CPU "
                  f"({s['realtime_cpu']:5.1f}× real time; wall {s['compress_s']:.2f} s), "
                  f"decompress {s['decompress_cpu_s']:.3f} s CPU (wall {s['decompress_s']:.3f} s)"
                  f", {s['ratio']:.1f}:1, {s['rmse_cm']:.3f} cm")


def draw(report: dict, out: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed (pip install -e '.[tools]'): no PNGs", file=sys.stderr)
        return
    fig, ax = plt.subplots(figsize=(7, 4.5))
    styles = {"fixed": "o--", "optimized": "s-", "rd": "^-", "predictive": "d:"}
    for name, e in report["clips"].items():
        for method, points in e["rate_distortion"].items():
            r, d = zip(*points, strict=True)
            ax.plot(r, d, styles[method], label=f"{name} {method}")
        ax.plot([e["ratio"]] * 2, [e["thesis"]["fixed_cm"], e["thesis"]["heuristic_cm"]], "kx",
                markersize=9)
    ax.set_xlabel("compression ratio (raw float32 channels ÷ file bytes)")
    ax.set_ylabel("RMSE (cm)")
    ax.set_yscale("log")
    ax.set_title("Rate–distortion (× = thesis fixed / heuristic)")
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # nothing to label with --skip curve
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "rate_distortion.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, e in report["clips"].items():
        for method, style, what in (("optimized", "o-", "all joints"),
                                    (THESIS_HEURISTIC, "s--", "RMSE_End, thesis setting")):
            if method not in e:
                continue
            h = e[method]["history_cm"]
            ax.plot(range(len(h)), np.array(h) / h[0], style,
                    label=f"{name} {what} ({h[0]:.2f} cm at 0)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("heuristic distortion on sampled frames / initial")
    ax.set_title("Allocation heuristic (thesis Fig. 3.5)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "heuristic_iterations.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
