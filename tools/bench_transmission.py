"""Benchmark: RMSE vs bytes and loss of simple, ildpc, the erasure baseline, repetition, v2,
v2-ldpc (BP syndromes) and v3 (dithered coarse copies).

Clips 85_14, 60_01 and the subject-36 uneven-terrain stand-in (AMASS, 30 fps); loss 20/40/60 %
at mean burst 12 and the thesis's perceptual settings (78 %/28, 74 %/35); each seed draws one
loss trace that every method goes through.  Mean ± standard error over seeds, bytes per frame
(all datagrams, headers included), added delay.  v2 also at 0 % loss (quantisation alone).
Writes bench_transmission.md / .json / .png under --out.  ``--merge`` builds the same tables
from the per-seed rows of earlier runs (e.g. the baselines once, a new method later): a method
found in two runs must agree seed by seed (ildpc, which every run has unless
``--no-reference``, or any method the runs share checks that they went through the same
traces; runs that share none on a seed are refused).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gateway.errors import FormatError  # noqa: E402
from gateway.fileio import read_bounded  # noqa: E402
from gateway.stream.channel import loss_trace  # noqa: E402
from gateway.stream.params import StreamParams  # noqa: E402
from gateway.stream.rate import added_delay_frames  # noqa: E402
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
CLIPS = {"85_14": NAMED / "85_14_poses.bvh", "60_01": NAMED / "60_01_poses.bvh",
         "03_03*": NAMED / "uneven-terrain-36" / "36_04_poses.bvh"}
SETTINGS = [(0.2, 12.0), (0.4, 12.0), (0.6, 12.0), (0.78, 28.0), (0.74, 35.0)]
#: Budgets (bytes/s at 30 fps): ≈ ildpc's bytes per frame, about half, and near the least.
BUDGETS = {"full": 22_500.0, "half": 11_000.0, "quarter": 7_000.0}
DECODER_BATCH = 4
#: Rows per v2-ldpc syndrome copy (of a 6-channel group's 96 code bits): 96 measured best of
#: 48/72/96 (85_14, 60 %/12, 300 frames, 2 seeds: 4.6 / 3.0 / 1.3 cm).
LDPC_ROWS = 96
#: A run's JSON (100 seeds × 16 rows × every method is ~40 MB).
MAX_RUN_BYTES = 256 << 20


def methods() -> dict[str, StreamParams]:
    out = {"simple": StreamParams(method="simple"), "ildpc": StreamParams(method="ildpc")}
    for name in ("full", "half"):
        out[f"erasure@{name}"] = StreamParams(method="erasure", budget=BUDGETS[name],
                                              interleave_window=15, lookahead=30)
    for name, budget in BUDGETS.items():
        out[f"repetition@{name}"] = StreamParams(method="repetition", budget=budget)
        out[f"v2@{name}"] = StreamParams(method="v2", budget=budget)
    # the low-latency preset's window and lookahead, with v2 whatever the preset's method
    for name in ("half", "full"):
        out[f"v2-lowlat@{name}"] = StreamParams.preset("low-latency", method="v2",
                                                       budget=BUDGETS[name])
    for name in ("full", "half"):
        out[f"v2-ldpc@{name}"] = StreamParams(method="v2-ldpc", budget=BUDGETS[name],
                                              syndrome_bits=LDPC_ROWS)
    for name, budget in BUDGETS.items():
        out[f"v3@{name}"] = StreamParams(method="v3", budget=budget)
    for name in ("half", "full"):
        out[f"v3-lowlat@{name}"] = StreamParams.preset("low-latency", method="v3",
                                                       budget=BUDGETS[name])
    return {n: p for n, p in out.items() if _selected(n)}


#: ``--methods``: comma-separated name prefixes to run (all when empty); ildpc always runs
#: (the rows' reference) unless ``--no-reference`` (a run to be merged with one that has it).
#: Set in the parent before the pool starts (workers inherit it).
SELECTED: list[str] = []
REFERENCE = [True]


def _selected(name: str) -> bool:
    return not SELECTED or (name == "ildpc" and REFERENCE[0]) or any(
        name.startswith(p) for p in SELECTED)


def _bp() -> str:
    try:
        import ldpc  # noqa: F401  (C++ BP: faster for the thesis baseline; same min-sum)
        return "ldpc"
    except ImportError:
        return "numpy"


def one_seed(task: tuple) -> dict:
    clip, loss, burst, seed, max_frames, selected, reference = task
    SELECTED[:] = selected
    REFERENCE[0] = reference
    motion = clip_at_30fps(CLIPS[clip], max_frames)
    trace = loss_trace("thesis", trace_length(motion.frames), loss, burst, seed)
    out = {"clip": clip, "loss": loss, "burst": burst, "seed": seed}
    for name, params in methods().items():
        if loss == 0 and not name.startswith(("v2", "v3")):
            continue
        bp = _bp() if params.uses_ldpc else "numpy"
        t0 = time.process_time()
        stats = run(motion, params, trace, seed=seed, bp_backend=bp).stats
        stats["cpu_s"] = time.process_time() - t0
        out[name] = stats
    return out


def _mean_se(v) -> dict:
    v = np.asarray(v, dtype=np.float64)
    return {"mean": float(v.mean()),
            "se": float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0,
            "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0}


def summarise(rows: list[dict]) -> dict:
    """Mean ± SE of every method over the seeds that have it (merged runs may hold a method
    on fewer seeds: its ``seeds`` says so), its paired difference to ildpc, and per budget
    the seeds where v3 is below v2."""
    s: dict = {"seeds": len(rows), "methods": {}}
    for name in methods():
        stats = [r[name] for r in rows if name in r]
        if not stats:
            continue
        s["methods"][name] = {k: _mean_se([x[k] for x in stats]) for k in stats[0]}
        s["methods"][name]["seeds"] = len(stats)
        d = [r[name]["rmse_cm"] - r["ildpc"]["rmse_cm"] for r in rows
             if name in r and "ildpc" in r]
        if d:
            s["methods"][name]["minus_ildpc"] = _mean_se(d)
    s["below"] = {}
    for b in BUDGETS:
        both = [r for r in rows if f"v3@{b}" in r and f"v2@{b}" in r]
        if both:
            n = sum(r[f"v3@{b}"]["rmse_cm"] < r[f"v2@{b}"]["rmse_cm"] for r in both)
            s["below"][b] = f"{n}/{len(both)}"
    return s


class RunError(Exception):
    """A run given to ``--merge`` that cannot be merged (one line: file, field, value)."""


_KEY = ("clip", "loss", "burst", "seed")


def merge_runs(paths: list[Path]) -> list[dict]:
    """The per-seed rows of the runs at ``paths``, one row per clip, loss, burst and seed with
    every method any run has; a method in two runs must give the same RMSE on each seed."""
    rows: dict = {}
    for path in paths:
        try:
            doc = json.loads(read_bounded(path, MAX_RUN_BYTES, "benchmark run"))
            per_seed = doc["per_seed"]
            if not isinstance(per_seed, list):
                raise TypeError
        except FormatError as exc:
            raise RunError(str(exc)) from None
        except (ValueError, KeyError, TypeError):
            raise RunError(f"{path}: per_seed: not a benchmark run's JSON") from None
        for i, r in enumerate(per_seed):
            try:
                key = tuple(r[k] for k in _KEY)
                named = {n: v for n, v in r.items() if n not in _KEY}
                rmses = {n: float(v["rmse_cm"]) for n, v in named.items()}
            except (KeyError, TypeError, ValueError):
                raise RunError(f"{path}: per_seed[{i}]: not a row of clip, loss, burst, seed "
                               "and methods with rmse_cm") from None
            have = rows.setdefault(key, dict(zip(_KEY, key, strict=True)))
            if len(have) > len(_KEY) and not set(named) & set(have):
                raise RunError(f"{path}: per_seed[{i}]: no method in common with another run "
                               f"on {key}, so nothing checks that the traces are the same")
            for n, v in named.items():
                if n in have and float(have[n]["rmse_cm"]) != rmses[n]:
                    raise RunError(f"{path}: per_seed[{i}] {n}.rmse_cm = {rmses[n]!r}, another "
                                   f"run gave {have[n]['rmse_cm']!r} on {key}: not the same "
                                   "traces or code")
                have.setdefault(n, v)
    if not rows:
        raise RunError(f"{paths[0]}: per_seed: no rows")
    return list(rows.values())


def latency_ms(params: StreamParams, fps: float = 30.0) -> float:
    return 1000.0 * added_delay_frames(params, DECODER_BATCH) / fps


def markdown(table: list[dict], meta: dict) -> str:
    lossy = [s for s in table if s["loss"] > 0]
    names = [n for n in methods() if any(n in s["methods"] for s in lossy)]
    lines = ["## Transmission benchmark: RMSE (cm), mean ± standard error over seeds", "",
             f"Seeds per row: {meta['seeds']}; frames per clip: {meta['max_frames'] or 'all'}; "
             f"thesis loss model (burnt in); the same loss trace for every method of a seed. "
             f"03_03* = subject 36 uneven-terrain walk (stand-in). Budgets in bytes/s at 30 fps: "
             + ", ".join(f"{k} {v:g}" for k, v in BUDGETS.items())
             + ". Bytes/frame count every datagram (stream headers too). A cell on fewer "
             "seeds than its row (merged runs) gives its count in brackets: the first seeds "
             "of the row's traces.", "",
             "| method | bytes/frame | added delay (ms) |", "|---|---|---|"]
    for n in names:
        m = next(s["methods"][n] for s in lossy if n in s["methods"])
        lines.append(f"| {n} | {m['bytes_per_frame']['mean']:.0f} | "
                     f"{latency_ms(methods()[n]):.0f} |")
    lines += ["", "| clip | loss / burst (measured) | " + " | ".join(names) + " |",
              "|---|---|" + "---|" * len(names)]
    for s in table:
        if s["loss"] == 0:
            continue
        ms = s["methods"]
        ref = ms.get("ildpc") or next(iter(ms.values()))
        lr, mb = ref["loss_rate"]["mean"], ref["mean_burst"]["mean"]
        cells = [(f"{ms[n]['rmse_cm']['mean']:.3f} ± {ms[n]['rmse_cm']['se']:.3f}"
                  + (f" ({ms[n]['seeds']})" if ms[n]["seeds"] < s["seeds"] else ""))
                 if n in ms else "–" for n in names]
        lines.append(f"| {s['clip']} | {s['loss']:.0%}/{s['burst']:g} ({lr:.1%}/{mb:.1f}) | "
                     + " | ".join(cells) + " |")
    pairs = [b for b in BUDGETS if any(b in s["below"] for s in lossy)]
    if pairs:
        lines += ["", "v3 ÷ v2 at the same budget (seeds where v3 is below v2):", "",
                  "| clip | loss / burst | " + " | ".join(pairs) + " |",
                  "|---|---|" + "---|" * len(pairs)]
        for s in table:
            if s["loss"] == 0:
                continue
            ms = s["methods"]
            cells = [f"{ms[f'v3@{b}']['rmse_cm']['mean'] / ms[f'v2@{b}']['rmse_cm']['mean']:.3f} "
                     f"({s['below'][b]})" if b in s["below"] else "–" for b in pairs]
            lines.append(f"| {s['clip']} | {s['loss']:.0%}/{s['burst']:g} | "
                         + " | ".join(cells) + " |")
    zero = [s for s in table if s["loss"] == 0 and "v2@half" in s["methods"]]
    if zero:
        lines += ["", "At 0 % loss (quantisation alone): " + ", ".join(
            f"{s['clip']} v2@half {s['methods']['v2@half']['rmse_cm']['mean']:.4f} cm"
            for s in zero) + "."]
    return "\n".join(lines) + "\n"


def goals(table: list[dict]) -> dict:
    out: dict = {}
    rows = [s for s in table if s["loss"] > 0]
    # The methods every row has (a partial merge may hold some rows only).
    have = set.intersection(*(set(s["methods"]) for s in rows)) if rows else set()

    def rmse(s: dict, n: str) -> float:
        return s["methods"][n]["rmse_cm"]["mean"]

    key = [s for s in rows if s["clip"] == "85_14" and s["loss"] == 0.6 and s["burst"] == 12]
    if key and {"v2@full", "v2@half", "ildpc"} <= have:
        ms = key[0]["methods"]
        il, ilb = ms["ildpc"]["rmse_cm"]["mean"], ms["ildpc"]["bytes_per_frame"]["mean"]
        for n in ("v2@full", "v2@half"):
            out[f"{n}_over_ildpc_rmse"] = ms[n]["rmse_cm"]["mean"] / il
            out[f"{n}_over_ildpc_bytes"] = ms[n]["bytes_per_frame"]["mean"] / ilb
        out["v2@full_goal_0.25x_at_le_bytes"] = bool(
            out["v2@full_over_ildpc_rmse"] <= 0.25 and out["v2@full_over_ildpc_bytes"] <= 1.0)
        out["v2@half_goal_1.0x_at_half_bytes"] = bool(
            out["v2@half_over_ildpc_rmse"] <= 1.0 and out["v2@half_over_ildpc_bytes"] <= 0.5)
    if key and all(f"{m}@{b}" in have for m in ("v2", "v3") for b in BUDGETS):
        # v3 against v2 at the same budget: 0.75x at half and quarter, no worse at full.
        for b in BUDGETS:
            out[f"v3@{b}_over_v2"] = rmse(key[0], f"v3@{b}") / rmse(key[0], f"v2@{b}")
        out["v3_goal_85_14_60"] = bool(out["v3@half_over_v2"] <= 0.75
                                       and out["v3@quarter_over_v2"] <= 0.75
                                       and out["v3@full_over_v2"] <= 1.0)
    if all(f"{m}@{b}" in have for m in ("v2", "v3") for b in BUDGETS):
        below = [rmse(s, f"v3@{b}") < rmse(s, f"v2@{b}") for s in rows for b in BUDGETS]
        out["v3_below_v2_cells"] = f"{sum(below)}/{len(below)}"
        if len(below) == len(CLIPS) * len(SETTINGS) * len(BUDGETS):
            out["v3_goal_40_of_45_cells"] = bool(sum(below) >= 40)
        for b in BUDGETS:
            at = [rmse(s, f"v3@{b}") < rmse(s, f"v2@{b}") for s in rows]
            out[f"v3_below_v2_cells@{b}"] = f"{sum(at)}/{len(at)}"
    if all(f"{m}@{b}" in have for m in ("v2", "repetition") for b in BUDGETS):
        beats = [rmse(s, f"v2@{b}") < rmse(s, f"repetition@{b}") for s in rows for b in BUDGETS]
        out["v2_beats_repetition_rows"] = f"{sum(beats)}/{len(beats)}"
    if {"v2@half", "v2@full", "ildpc"} <= have:
        below = [rmse(s, "v2@half") < rmse(s, "ildpc") for s in rows]
        full = [rmse(s, "v2@full") < rmse(s, "ildpc") for s in rows]
        out["v2@half_below_ildpc_rows"] = f"{sum(below)}/{len(below)}"
        out["v2@full_below_ildpc_rows"] = f"{sum(full)}/{len(full)}"
    zero = [s["methods"][n]["rmse_cm"]["mean"] for s in table if s["loss"] == 0
            for n in ("v2@half", "v3@half") if n in s["methods"]]
    if zero:
        out["quantisation_rmse_cm_max"] = max(zero)
    return out


def _style(ax, title: str, xlabel: str) -> None:
    ax.set_yscale("log")
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("RMSE (cm)")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def plot(table: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clips = sorted({s["clip"] for s in table})
    fig, axes = plt.subplots(2, len(clips), figsize=(4.6 * len(clips), 7.4), squeeze=False)
    for col, clip in enumerate(clips):
        ax = axes[0][col]
        row = [s for s in table if s["clip"] == clip and s["loss"] == 0.6 and s["burst"] == 12]
        if row:
            ms = row[0]["methods"]
            for family in ("v2", "v3", "v2-ldpc", "repetition", "erasure"):
                pts = sorted((m["bytes_per_frame"]["mean"], m["rmse_cm"]["mean"],
                              m["rmse_cm"]["se"]) for n, m in ms.items()
                             if n.startswith(family + "@"))
                if pts:
                    x, y, e = zip(*pts, strict=True)
                    ax.errorbar(x, y, yerr=[2 * v for v in e], marker="o", capsize=3,
                                label=family)
            for n in ("simple", "ildpc"):
                if n not in ms:
                    continue
                ax.errorbar([ms[n]["bytes_per_frame"]["mean"]], [ms[n]["rmse_cm"]["mean"]],
                            yerr=[2 * ms[n]["rmse_cm"]["se"]], marker="s", capsize=3, label=n)
        _style(ax, f"{clip}: 60 % loss, burst 12 (±2 SE)", "bytes per frame")
        ax = axes[1][col]
        rows = sorted((s for s in table if s["clip"] == clip and s["burst"] == 12
                       and s["loss"] > 0), key=lambda s: s["loss"])
        for n in ("simple", "ildpc", "erasure@half", "repetition@half", "v2@half", "v2@full",
                  "v3@half", "v3@full"):
            have = [s for s in rows if n in s["methods"]]
            if not have:
                continue
            ax.errorbar([100 * s["loss"] for s in have],
                        [s["methods"][n]["rmse_cm"]["mean"] for s in have],
                        yerr=[2 * s["methods"][n]["rmse_cm"]["se"] for s in have],
                        marker="o", capsize=3, label=n)
        _style(ax, f"{clip}: RMSE vs loss (burst 12)", "requested loss (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--max-frames", type=int, default=None, help="cut clips (quick runs)")
    parser.add_argument("--only", help="clip:loss:burst, e.g. 85_14:0.6:12 (one row)")
    parser.add_argument("--tag", default="", help="suffix of the output file names")
    parser.add_argument("--methods", default="",
                        help="comma-separated method-name prefixes to run, e.g. v2@,v3@ "
                             "(ildpc always runs)")
    parser.add_argument("--no-reference", action="store_true",
                        help="do not run ildpc (for a run merged with one that has it)")
    parser.add_argument("--merge", type=Path, nargs="+", metavar="RUN.json",
                        help="tabulate the per-seed rows of earlier runs instead of running")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    args = parser.parse_args()
    SELECTED[:] = [p for p in args.methods.split(",") if p]
    REFERENCE[0] = not args.no_reference
    t0 = time.time()
    if args.merge:
        try:
            results = merge_runs(args.merge)
        except RunError as exc:
            print(f"bench_transmission: {exc}", file=sys.stderr)
            return 2
        args.seeds = max(r["seed"] for r in results) + 1
        clips = sorted({r["clip"] for r in results})
    else:
        clips = [c for c, p in CLIPS.items() if p.is_file()]
        if not clips:
            return data_absent(*CLIPS.values())
        settings = [(0.0, 12.0)] + SETTINGS
        if args.only:
            c, lo, bu = args.only.split(":")
            clips, settings = [c], [(float(lo), float(bu))]
        tasks = [(c, lo, bu, seed if lo else 0, args.max_frames, SELECTED, REFERENCE[0])
                 for c in clips for lo, bu in settings
                 for seed in range(args.seeds if lo else 1)]
        results = run_seeds(one_seed, tasks, args.jobs)
    groups: dict = {}
    for r in results:
        groups.setdefault((r["clip"], r["loss"], r["burst"]), []).append(r)
    table = [{"clip": c, "loss": lo, "burst": bu, **summarise(rows)}
             for (c, lo, bu), rows in sorted(groups.items())]
    meta = {"seeds": args.seeds, "max_frames": args.max_frames, "clips": clips,
            "seconds": round(time.time() - t0, 1), "command": " ".join(sys.argv),
            "machine": f"{platform.machine()} {os.cpu_count()} cpus",
            "latency_ms": {n: latency_ms(p) for n, p in methods().items()},
            "params": {n: p.to_dict() for n, p in methods().items()}}
    if args.merge:
        meta["merged"] = [str(p) for p in args.merge]
    doc = {"meta": meta, "table": table, "goals": goals(table), "per_seed": results}
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "bench_transmission" + (f"_{args.tag}" if args.tag else "")
    md = markdown(table, meta) + "\nGoals: " + json.dumps(doc["goals"]) + \
        f"\n\nRun took {meta['seconds']} s.\n"
    publish(args.out, stem, md, doc, lambda png: plot(table, png), args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
