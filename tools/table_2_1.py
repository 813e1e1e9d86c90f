"""Reproduce the thesis's Table 2.1: RMSE of simple / interleaved / I-LDPC under bursty loss.

Clips 85_14 and 60_01 (AMASS refits of the CMU takes) and a subject-36 uneven-terrain walk
standing in for 03_03, 30 fps; loss 20/40/60 % at mean burst 12 through the thesis's loss
model; D_I = 30, D_L = 15, 96 syndrome bits.  Every seed draws one loss trace that all three
methods go through, so methods are compared on the same losses (the paired difference and its
standard error are reported too).  Also the thesis's perceptual settings (D_I = 90).
Writes table_2_1.md, table_2_1.json and table_2_1.png under --out.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gateway.stream.channel import loss_trace  # noqa: E402
from gateway.stream.params import StreamParams  # noqa: E402
from gateway.stream.simulate import run, trace_length  # noqa: E402
from tools.report import (  # noqa: E402
    clip_at_30fps,
    data_absent,
    publish,
    run_seeds,
    shared_data_dir,
)

ROOT = Path(__file__).resolve().parents[1]

NAMED = shared_data_dir() / "amass-cmu" / "named"
CLIPS = {  # thesis name → our file
    "03_03": NAMED / "uneven-terrain-36" / "36_04_poses.bvh",
    "60_01": NAMED / "60_01_poses.bvh",
    "85_14": NAMED / "85_14_poses.bvh",
}
THESIS = {  # Table 2.1, RMSE "cm": simplified, interleaved, I-LDPC
    ("03_03", 0.2): (0.049, 0.036, 0.021), ("03_03", 0.4): (0.063, 0.054, 0.034),
    ("03_03", 0.6): (0.105, 0.101, 0.063), ("60_01", 0.2): (0.073, 0.068, 0.034),
    ("60_01", 0.4): (0.114, 0.092, 0.048), ("60_01", 0.6): (0.239, 0.209, 0.089),
    ("85_14", 0.2): (0.111, 0.071, 0.042), ("85_14", 0.4): (0.163, 0.142, 0.063),
    ("85_14", 0.6): (0.372, 0.323, 0.064),
}
PERCEPTUAL = {  # clip → (loss, burst); D_I = 90, D_L = 15; thesis mean scores s / i / I-LDPC
    "03_03": (0.74, 28.0, (3.6, 3.6, 4.0)),
    "60_01": (0.78, 28.0, (3.5, 3.0, 4.0)),
    "85_14": (0.74, 35.0, (2.3, 3.0, 4.1)),
}

#: Columns: the thesis's three methods, plus I-LDPC with OSD-0 after BP (our extension).
VARIANTS = {"simple": ("simple", "ldpc"), "interleaved": ("interleaved", "ldpc"),
            "ildpc": ("ildpc", "ldpc"), "ildpc_osd": ("ildpc", "ldpc-osd")}
#: The thesis's three methods (the stream offers more since wire format v2).
THESIS_METHODS = ("simple", "interleaved", "ildpc")

def one_seed(task: tuple) -> dict:
    """All three methods through one seeded loss trace."""
    clip, loss, burst, window, offset, seed, max_frames = task
    motion = clip_at_30fps(CLIPS[clip], max_frames)
    trace = loss_trace("thesis", trace_length(motion.frames), loss, burst, seed)
    out = {"clip": clip, "loss": loss, "burst": burst, "window": window, "seed": seed}
    for name, (method, bp) in VARIANTS.items():
        params = StreamParams(method=method, interleave_window=window, syndrome_offset=offset)
        out[name] = run(motion, params, trace, seed=seed, bp_backend=bp).stats
    return out


def _mean_se(values) -> tuple[float, float]:
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0


def summarise(rows: list[dict]) -> dict:
    s: dict = {"seeds": len(rows)}
    for method in VARIANTS:
        stats = [r[method] for r in rows]
        s[method] = {k: dict(zip(("mean", "se"), _mean_se([x[k] for x in stats]), strict=True))
                     for k in stats[0]}
    diff = [r["ildpc"]["rmse_cm"] - r["simple"]["rmse_cm"] for r in rows]
    s["ildpc_minus_simple"] = dict(zip(("mean", "se"), _mean_se(diff), strict=True))
    diff_i = [r["interleaved"]["rmse_cm"] - r["simple"]["rmse_cm"] for r in rows]
    s["interleaved_minus_simple"] = dict(zip(("mean", "se"), _mean_se(diff_i), strict=True))
    s["ratio_ildpc_simple"] = s["ildpc"]["rmse_cm"]["mean"] / s["simple"]["rmse_cm"]["mean"]
    s["ratio_osd_simple"] = s["ildpc_osd"]["rmse_cm"]["mean"] / s["simple"]["rmse_cm"]["mean"]
    return s


def _cell(s: dict, method: str) -> str:
    r = s[method]["rmse_cm"]
    return f"{r['mean']:.3f} ± {r['se']:.3f}"


def markdown(table: list[dict], perceptual: list[dict], meta: dict) -> str:
    lines = [
        "## Table 2.1 reproduction: RMSE (cm), mean ± standard error over seeds",
        "",
        f"{meta['seeds']} seeds per row; each seed's loss trace is shared by the three methods. "
        f"Thesis loss model, burnt in (not started at P_1 = U). D_I = 30, D_L = 15, "
        f"96 syndrome bits, decoder lookahead 30 frames, 30 fps. 03_03 is not available: "
        f"{CLIPS['03_03'].name} (subject 36, uneven terrain) stands in. "
        f"Measured loss and mean burst are of the DATA datagrams actually sent (mean over seeds"
        f" and methods). Δ = paired mean of (I-LDPC − simple) per seed ± its standard error. "
        f"+OSD: I-LDPC whose failed BP words get ordered-statistics decoding (order 0), an "
        f"answer kept only within 6 expected errors of the estimate — not in the thesis.",
        "",
        "| clip | loss (measured) | burst (measured) | simple | interleaved | I-LDPC | "
        "Δ I-LDPC−simple | ratio I-LDPC/simple | thesis s / i / I-LDPC | thesis ratio | "
        "I-LDPC+OSD (ratio) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in table:
        th = THESIS[(s["clip"], s["loss"])]
        loss = np.mean([s[m]["loss_rate"]["mean"] for m in THESIS_METHODS])
        burst = np.mean([s[m]["mean_burst"]["mean"] for m in THESIS_METHODS])
        d = s["ildpc_minus_simple"]
        lines.append(
            f"| {s['clip']} | {s['loss']:.0%} ({loss:.1%}) | 12 ({burst:.1f}) | "
            f"{_cell(s, 'simple')} | {_cell(s, 'interleaved')} | {_cell(s, 'ildpc')} | "
            f"{d['mean']:+.3f} ± {d['se']:.3f} ({d['mean'] / d['se'] if d['se'] else 0:+.1f} SE)"
            f" | {s['ratio_ildpc_simple']:.2f} | {th[0]:.3f} / {th[1]:.3f} / {th[2]:.3f} | "
            f"{th[2] / th[0]:.2f} | {_cell(s, 'ildpc_osd')} ({s['ratio_osd_simple']:.2f}) |")
    lines += ["", "## The thesis's perceptual settings (D_I = 90, D_L = 15)", "",
              "| clip | loss (measured) | burst (measured) | simple | interleaved | I-LDPC | "
              "Δ I-LDPC−simple | ratio | thesis scores s / i / I-LDPC | I-LDPC+OSD |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for s in perceptual:
        loss = np.mean([s[m]["loss_rate"]["mean"] for m in THESIS_METHODS])
        burst = np.mean([s[m]["mean_burst"]["mean"] for m in THESIS_METHODS])
        d = s["ildpc_minus_simple"]
        sc = PERCEPTUAL[s["clip"]][2]
        lines.append(
            f"| {s['clip']} | {s['loss']:.0%} ({loss:.1%}) | {s['burst']:g} ({burst:.1f}) | "
            f"{_cell(s, 'simple')} | {_cell(s, 'interleaved')} | {_cell(s, 'ildpc')} | "
            f"{d['mean']:+.3f} ± {d['se']:.3f} | {s['ratio_ildpc_simple']:.2f} | "
            f"{sc[0]} / {sc[1]} / {sc[2]} | {_cell(s, 'ildpc_osd')} |")
    lines += ["", "Traffic (mean bytes per frame, all datagrams incl. headers): " + ", ".join(
        f"{m} {table[0][m]['bytes_per_frame']['mean']:.0f}" for m in THESIS_METHODS) +
        f" ({table[0]['clip']}). Keyframes repaired by LDPC at 60 % loss: " + ", ".join(
        f"{s['clip']} {s['ildpc']['recovered_by_ldpc']['mean']:.0f} of "
        f"{s['ildpc']['keyframes_lost']['mean']:.0f} lost (+OSD "
        f"{s['ildpc_osd']['recovered_by_ldpc']['mean']:.0f})" for s in table if s["loss"] == 0.6)
        + ".", ""]
    return "\n".join(lines)


def plot(table: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clips = sorted({s["clip"] for s in table})
    fig, axes = plt.subplots(1, len(clips), figsize=(4.2 * len(clips), 3.6), squeeze=False)
    for ax, clip in zip(axes[0], clips, strict=True):
        rows = sorted((s for s in table if s["clip"] == clip), key=lambda s: s["loss"])
        x = [100 * s["loss"] for s in rows]
        labels = ("simple", "interleaved", "I-LDPC", "I-LDPC+OSD")
        for method, label in zip(VARIANTS, labels, strict=True):
            y = [s[method]["rmse_cm"]["mean"] for s in rows]
            e = [2 * s[method]["rmse_cm"]["se"] for s in rows]
            ax.errorbar(x, y, yerr=e, marker="o", capsize=3, label=label)
        ax.set_title(f"{clip} (burst 12, ±2 SE)")
        ax.set_xlabel("requested loss (%)")
        ax.set_ylabel("RMSE (cm)")
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--perceptual-seeds", type=int, default=None,
                        help="seeds for the perceptual settings (default: --seeds)")
    parser.add_argument("--jobs", type=int, default=1, help="worker processes")
    parser.add_argument("--max-frames", type=int, default=None, help="cut clips (quick runs)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    args = parser.parse_args()
    missing = [f"{k} ({p})" for k, p in CLIPS.items() if not p.is_file()]
    clips = [k for k, p in CLIPS.items() if p.is_file()]
    if not clips:
        return data_absent(*CLIPS.values())
    if missing:
        print(f"skipping clips not present: {', '.join(missing)}", file=sys.stderr)
    pseeds = args.perceptual_seeds if args.perceptual_seeds is not None else args.seeds
    tasks = [(c, loss, 12.0, 30, 15, seed, args.max_frames)
             for c in clips for loss in (0.2, 0.4, 0.6) for seed in range(args.seeds)]
    tasks += [(c, PERCEPTUAL[c][0], PERCEPTUAL[c][1], 90, 15, seed, args.max_frames)
              for c in clips for seed in range(pseeds)]
    t0 = time.time()
    results = run_seeds(one_seed, tasks, args.jobs, chunksize=4)
    groups: dict = {}
    for r in results:
        groups.setdefault((r["clip"], r["loss"], r["burst"], r["window"]), []).append(r)
    table, perceptual = [], []
    for (clip, loss, burst, window), rows in groups.items():
        s = {"clip": clip, "loss": loss, "burst": burst, "window": window, **summarise(rows)}
        (table if window == 30 else perceptual).append(s)
    table.sort(key=lambda s: (s["clip"], s["loss"]))
    meta = {"seeds": args.seeds, "perceptual_seeds": pseeds, "max_frames": args.max_frames,
            "clips": {c: str(CLIPS[c]) for c in clips}, "seconds": round(time.time() - t0, 1)}
    checks = {f"{s['clip']} {s['loss']:.0%}": {
        "ildpc_below_simple_by_2se_paired":
            bool(s["ildpc_minus_simple"]["mean"] < -2 * s["ildpc_minus_simple"]["se"]),
        "ildpc_below_simple_by_2se_unpaired":
            bool(s["simple"]["rmse_cm"]["mean"] - s["ildpc"]["rmse_cm"]["mean"]
                 > 2 * np.hypot(s["simple"]["rmse_cm"]["se"], s["ildpc"]["rmse_cm"]["se"]))}
        for s in table if s["loss"] in (0.4, 0.6)}
    doc = {"meta": meta, "thesis": {f"{k[0]} {k[1]}": v for k, v in THESIS.items()},
           "table": table, "perceptual": perceptual, "checks": checks,
           "per_seed": results}
    args.out.mkdir(parents=True, exist_ok=True)
    md = markdown(table, perceptual, meta)
    md += "\nChecks (I-LDPC below simple by > 2 SE at 40 % and 60 %): " + ", ".join(
        f"{k}: paired {'yes' if v['ildpc_below_simple_by_2se_paired'] else 'NO'}, unpaired "
        f"{'yes' if v['ildpc_below_simple_by_2se_unpaired'] else 'NO'}"
        for k, v in checks.items()) + f". Run took {meta['seconds']} s.\n"
    publish(args.out, "table_2_1", md, doc, lambda png: plot(table, png), args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
