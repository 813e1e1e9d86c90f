"""Thesis chapter 4 on the shared AMASS walking set: rank-1 (Borda), SVM table, open-set curve.

    .venv/bin/python -m tools.table_4 [--index ../shared/data/amass-cmu/walk/walk_index.csv]
                                      [--out out/] [--json] [--folds 10] [--no-svm]

Rank-1 is leave-one-trial-out over the probes whose subject has at least two trials, for each
distance, side and feature set (dynamics = the thesis method). The SVM table is one-vs-rest,
linear, 10-fold cross-validation over single strides (a left and the next right cycle) at 106,
53 and 36 samples per cycle, with folds by stride as the thesis (strides of one trial may sit
in both train and test) and grouped by trial (they may not). Open set: genuine scores
leave-one-trial-out, impostors leave-one-subject-out; FMR/FNMR curve and EER, for the raw
match distance and for the population model's log-likelihood ratio (gateway/gait/likelihood.py,
refitted without each probe's subject), with the 1 % FMR threshold checked on held-out
subject folds. The Borda block shows the thesis method with each reading of its rank-ordered
lists (what they rank: subjects or templates; one list per joint or per curve) at 106/53/36
samples, and the probes it misses.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from gateway.commands.gait import plot_confusion
from gateway.errors import GatewayError
from gateway.formats import read_motion
from gateway.gait.angles import (
    CURVES,
    POSTURE_NAMES,
    POSTURE_SPREAD_DEG,
    GaitKinematics,
    motion_kinematics,
)
from gateway.gait.cycles import SAMPLE_COUNTS, Cycle, kinematic_cycles, resample_cycle
from gateway.gait.dataset import read_index
from gateway.gait.likelihood import TARGET_FMR, evidence_curve
from gateway.gait.match import (
    BORDA_LISTS,
    CANDIDATES,
    DEFAULT_THRESHOLDS,
    DISTANCES,
    FEATURE_SETS,
    SIDES_CHOICE,
    build_template,
    leave_one_trial_out,
    open_set,
)
from gateway.gait.trust import GUESSED_SHARE
from gateway.progress import track
from gateway.stream.params import StreamParams
from tools.gait_camera import camera_templates
from tools.gait_camera import rank1 as camera_rank1
from tools.gait_link import (
    LOSS_BURST,
    clip_probes,
    decoded_motion,
    decoded_probes,
    enrollable,
    one_cycle_probes,
    rank1_with_refusals,
    sealed_sizes,
    watcher_cpu,
    window_rank1,
)
from tools.gait_open_set import eer_interval
from tools.report import data_absent, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_INDEX = shared_data_dir() / "amass-cmu" / "walk" / "walk_index.csv"
#: Thesis figures (CSU perturbed-walking set, dynamics only), for the tables' side column.
THESIS_RANK1 = {("manhattan", "both"): 1.0, ("euclidean", "both"): 0.978,
                ("correlation", "both"): 0.78, ("manhattan", "right"): 0.89}
THESIS_SVM = {106: (0.946, 0.009), 53: (0.931, 0.018), 36: (0.929, 0.0125)}


def load(index: Path) -> tuple[list, list]:
    rows = read_index(index)
    trials, skipped = [], []
    for row in rows:
        try:
            kin = motion_kinematics(read_motion(row.path))
        except GatewayError as exc:
            skipped.append((row.trial, str(exc)))
            continue
        trials.append((row, kin, kinematic_cycles(kin)))
    return trials, skipped


def templates_at(trials: list, samples: int) -> tuple[list, list]:
    out, skipped = [], []
    for row, kin, cycles in trials:
        try:
            out.append(build_template(kin, cycles, samples, row.subject, row.trial,
                                      str(row.path)))
        except GatewayError as exc:
            skipped.append((row.trial, str(exc)))
    return out, skipped


def strides(kin: GaitKinematics, cycles: list[Cycle], samples: int
            ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(dynamics 6×samples flattened, posture) per stride: a left cycle and the right cycle
    starting next within it."""
    lefts = [c for c in cycles if c.side == "left"]
    rights = [c for c in cycles if c.side == "right"]
    out = []
    for left in lefts:
        right = next((r for r in rights if left.start <= r.start < left.end), None)
        if right is None:
            continue
        dyn = np.concatenate([resample_cycle(kin.angles[:, :3], kin.fps, left, samples).T,
                              resample_cycle(kin.angles[:, 3:], kin.fps, right, samples).T])
        a, b = int(left.start * kin.fps), int(np.ceil(right.end * kin.fps)) + 1
        out.append((dyn.ravel(), kin.posture[a:b].mean(axis=0)))
    return out


def svm_table(trials: list, folds: int) -> list[dict]:
    from sklearn.model_selection import GroupKFold, StratifiedKFold, cross_val_score
    from sklearn.multiclass import OneVsRestClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    rows = []
    for samples in track(SAMPLE_COUNTS, "sample counts"):
        dyn, post, labels, groups = [], [], [], []
        for row, kin, cycles in trials:
            for d, p in strides(kin, cycles, samples):
                dyn.append(d)
                post.append(p)
                labels.append(row.subject)
                groups.append(row.trial)
        y, g = np.array(labels), np.array(groups)
        # only subjects with enough strides for every fold to see them; grouped by trial, only
        # those with two trials or more (else the test trial's subject was never trained on)
        keep = np.isin(y, [s for s in set(y) if (y == s).sum() >= folds])
        keep_g = keep & np.isin(y, [s for s in set(y) if len(set(g[y == s])) >= 2])
        features = {"dynamics": np.array(dyn), "posture": np.array(post),
                    "fused": np.hstack([np.array(dyn), np.array(post)])}
        for name, x in features.items():
            model = make_pipeline(StandardScaler(),
                                  OneVsRestClassifier(SVC(kernel="linear", C=1.0)))
            strat = cross_val_score(model, x[keep], y[keep],
                                    cv=StratifiedKFold(folds, shuffle=True, random_state=0))
            grouped = cross_val_score(model, x[keep_g], y[keep_g], groups=g[keep_g],
                                      cv=GroupKFold(min(folds, len(set(g[keep_g])))))
            rows.append({"samples": samples, "features": name, "strides": int(keep.sum()),
                         "subjects": len(set(y[keep])),
                         "subjects_by_trial": len(set(y[keep_g])),
                         "accuracy": float(strat.mean()), "std": float(strat.std()),
                         "accuracy_by_trial": float(grouped.mean()),
                         "std_by_trial": float(grouped.std()),
                         "thesis": THESIS_SVM[samples] if name == "dynamics" else None})
    return rows


def plot_misses(templates: list, misses: list[dict], path: Path) -> None:
    """One row per missed probe: its six mean curves (black) against its subject's other
    trials (blue) and the trials of the subject it was taken for (red)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not misses:
        return
    fig, axes = plt.subplots(len(misses), len(CURVES), figsize=(13, 1.9 * len(misses)),
                             squeeze=False, sharex=True)
    for row, miss in enumerate(misses):
        probes = [t for t in templates if t.trial == miss["trial"]]
        for col, name in enumerate(CURVES):
            ax = axes[row, col]
            for t in templates:
                if t.trial == miss["trial"]:
                    continue
                if t.subject in (miss["subject"], miss["predicted"]):
                    ax.plot(t.dynamics[col], lw=0.7, alpha=0.6,
                            color="tab:blue" if t.subject == miss["subject"] else "tab:red")
            for t in probes:
                ax.plot(t.dynamics[col], color="black", lw=1.4)
            if row == 0:
                ax.set_title(name, fontsize=8)
            if col == 0:
                ax.set_ylabel(f"{miss['trial']}\n{miss['subject']}->{miss['predicted']}",
                              fontsize=7)
            ax.tick_params(labelsize=6)
    fig.suptitle("thesis method's misses: probe (black), its subject's other trials (blue), "
                 "the subject it was taken for (red); degrees by gait %", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.25 / len(misses)))
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_open_set(curves: dict, evidence: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 5))
    for name, curve in curves.items():
        ax.plot(100 * curve.fmr, 100 * curve.fnmr, ":",
                label=f"{name}, distance (EER {100 * curve.eer:.1f}%)")
        fmr, fnmr = curve.rates_at(DEFAULT_THRESHOLDS[name])
        ax.plot([100 * fmr], [100 * fnmr], "o", color=ax.lines[-1].get_color(), mfc="none")
    for name, curve in evidence.items():
        ax.plot(100 * curve.fmr, 100 * curve.fnmr,
                label=f"{name}, population LLR (EER {100 * curve.eer:.1f}%)")
        fmr, fnmr = curve.rates_at(curve.threshold_at(TARGET_FMR))
        ax.plot([100 * fmr], [100 * fnmr], "o", color=ax.lines[-1].get_color())
    ax.plot([0, 100], [0, 100], ":", color="grey", lw=0.8)
    ax.set_xlabel("false-match rate (%)")
    ax.set_ylabel("false-non-match rate (%)")
    ax.set_xlim(0, 60)
    ax.set_ylim(0, 100)
    ax.set_title("open set, AMASS CMU walks: impostors leave-one-subject-out\n"
                 "circles: built-in distance thresholds; dots: LLR at 1 % FMR", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


CAMERA_GOALS = {1.0: 0.95, 2.0: 0.90}


def camera_table(index: Path, mocap: list, noises: list[float]) -> list[dict]:
    """Rank-1 (fused, leave-one-trial-out) of camera-path probes against a gallery enrolled
    through the camera path and against the mocap templates, per keypoint noise."""
    rows = read_index(index)
    out = [{"path": "mocap", "noise_cm": None, "gallery": "mocap", "features": "fused",
            **camera_rank1(mocap, mocap), "goal": None}]
    for noise in noises:
        started = time.process_time()
        cam, skipped = camera_templates(rows, 106, noise)
        cpu = time.process_time() - started
        # Across families (camera probe, mocap gallery) every feature set comes down to the
        # hip and knee curves, so the mocap gallery has one row.
        runs = [("camera", cam, f) for f in FEATURE_SETS] + [("mocap", mocap, "fused")]
        for gallery, templates, features in runs:
            out.append({"path": "camera", "noise_cm": noise, "gallery": gallery,
                        "features": features, **camera_rank1(cam, templates, features),
                        "goal": CAMERA_GOALS.get(noise) if features == "fused" else None,
                        "templates": len(cam), "skipped": [t for t, _ in skipped],
                        "camera_cpu_s": cpu})
    return out


def format_camera(rows: list[dict]) -> str:
    lines = ["Camera path (keypoints synthesised from the trials, 5 % dropouts, camera fps and "
             "lag, body fit), rank-1 leave-one-trial-out",
             f"  {'path':<7} {'noise':>6} {'gallery':<8} {'features':<9} {'rank-1':>7} "
             f"{'probes':>6} {'goal':>6}  compared on"]
    for r in rows:
        noise = f"{r['noise_cm']:g} cm" if r["noise_cm"] is not None else "-"
        goal = f"{100 * r['goal']:.0f}%" if r["goal"] else "-"
        lines.append(f"  {r['path']:<7} {noise:>6} {r['gallery']:<8} {r['features']:<9} "
                     f"{100 * r['rank1']:6.1f}% {r['probes']:>6} {goal:>6}  "
                     f"{', '.join(r['compared_on'])}")
    skipped = sorted({t for r in rows for t in r.get("skipped", [])})
    if skipped:
        lines.append(f"  camera templates skipped (a skeleton the synthesiser cannot read, or no "
                     f"full cycle of each foot; reasons in the JSON): "
                     f"{', '.join(skipped)}")
    return "\n".join(lines)


def measured(block):
    """Run ``block()``; its rows with the CPU seconds it took and the load average around it."""
    load, started = os.getloadavg()[0], time.process_time()
    rows = block()
    return {"rows": rows, "cpu_s": time.process_time() - started,
            "load": [round(load, 2), round(os.getloadavg()[0], 2)]}


LOSS_RATES = (0.3, 0.6)
#: v2 at 30 % loss: within a point of the lossless rank-1 (fused).
LOSS_GOAL_POINTS = 1.0


#: Seeds of a trial's loss trace in repeated runs (``--loss-seeds``): run r uses r * this + row.
SEED_STRIDE = 1000


def loss_table(index: Path, mocap: list, losses: tuple[float, ...] = LOSS_RATES,
               seeds: int = 1) -> list[dict]:
    """Rank-1 (leave-one-trial-out) of the decoder's output of v2 streams through burst loss:
    probes decoded (built as ``gait match`` builds a clip's; a trial left without a full cycle
    of either foot is a miss) as they come out (``probe`` "decoded") and with the cycles
    across frames the decoder guessed left out ("masked", as ``gait match`` does with the
    session summary beside the clip), the gallery enrolled from the clean mocap or decoded
    through the same link, per feature set, beside the same probes as recorded; with the
    decoded trials' error.  The goal is judged per seed and on the mean over the seeds."""
    rows = read_index(index)
    # the lossless reference: the same trials as recorded, probes built the same way
    clean, clean_refused = clip_probes(rows, 106)
    lossless = {f: rank1_with_refusals(clean, clean_refused, mocap, f) for f in FEATURE_SETS}
    out = [{"loss": None, "gallery": "mocap", "features": f, "probe": "recorded",
            **lossless[f]} for f in FEATURE_SETS]
    for base, loss in [(r * SEED_STRIDE, x) for r in range(seeds) for x in losses]:
        started = time.process_time()
        probes, runs = decoded_probes(rows, 106, loss, base)
        cpu = time.process_time() - started
        err = np.array([r["rmse_cm"] for r in runs])
        measured_loss = np.array([r["loss_rate"] for r in runs])
        guessed = np.array([r["guessed"] / max(r["frames"], 1) for r in runs])
        worst = runs[int(np.argmax(err))]
        dec = probes["decoded"][0]
        for probe, gallery, templates in (("decoded", "mocap", mocap),
                                          ("decoded", "decoded", enrollable(dec)),
                                          ("masked", "mocap", mocap)):
            probe_templates, refused = probes[probe]
            for f in FEATURE_SETS:
                r = rank1_with_refusals(probe_templates, refused, templates, f)
                goal = None
                if loss == LOSS_RATES[0] and f == "fused" and gallery == "mocap":
                    goal = r["rank1"] >= lossless[f]["rank1"] - LOSS_GOAL_POINTS / 100 - 1e-12
                out.append({"loss": loss, "burst": LOSS_BURST, "seed": base,
                            "gallery": gallery, "probe": probe,
                            "features": f, **r, "goal_met": goal,
                            "rmse_cm_mean": float(err.mean()),
                            "rmse_cm_median": float(np.median(err)),
                            "rmse_cm_max": float(err.max()), "worst": worst,
                            "loss_measured": float(measured_loss.mean()),
                            "guessed_share": float(guessed.mean()),
                            "cycles_on_guessed": sum(1 for t in probe_templates
                                                     if t.meta.get("guessed_frames")),
                            "templates": len(probe_templates),
                            "skipped": [t for t, _, _ in refused],
                            "link_cpu_s": cpu})
    return out


def loss_goal(rows: list[dict]) -> list[dict]:
    """Per probe kind, the fused rank-1 on the mocap gallery at the goal's loss over the
    seeds (mean, spread) against the lossless one, and whether the mean is within the goal."""
    lossless = next(r["rank1"] for r in rows if r["loss"] is None and r["features"] == "fused")
    out = []
    for probe in ("decoded", "masked"):
        runs = [r["rank1"] for r in rows if r["loss"] == LOSS_RATES[0] and r["probe"] == probe
                and r["gallery"] == "mocap" and r["features"] == "fused"]
        if not runs:
            continue
        mean = float(np.mean(runs))
        out.append({"probe": probe, "loss": LOSS_RATES[0], "seeds": len(runs), "mean": mean,
                    "min": float(np.min(runs)), "max": float(np.max(runs)),
                    "std": float(np.std(runs, ddof=1)) if len(runs) > 1 else 0.0,
                    "runs": runs, "lossless": lossless,
                    "goal_met": mean >= lossless - LOSS_GOAL_POINTS / 100 - 1e-12})
    return out


def format_loss(rows: list[dict]) -> str:
    lines = [f"v2 through burst loss (thesis model, burst {LOSS_BURST:g}; the decoder's output "
             "measured), rank-1 leave-one-trial-out; probe 'masked': no cycle across the "
             f"frames the decoder guessed (over {100 * GUESSED_SHARE:g} % of a frame's "
             "channels interpolated)",
             f"  {'loss':>5} {'probe':<8} {'gallery':<8} {'features':<9} {'rank-1':>7} "
             f"{'probes':>6} {'1-foot':>6} {'refused':>7} {'measured':>9} {'guessed':>8} "
             f"{'RMSE cm median/mean/max':>24}  goal"]
    for r in rows:
        if r["loss"] is None:
            lines.append(f"  {'none':>5} {'recorded':<8} {'mocap':<8} {r['features']:<9} "
                         f"{100 * r['rank1']:6.1f}% {r['probes']:>6} {'-':>6} {'-':>7} "
                         f"{'-':>9} {'-':>8} {'-':>24}  (the trials as recorded)")
            continue
        if r["seed"]:  # repeated runs: summed up below
            continue
        goal = {None: "", True: "met (within 1 point)", False: "missed"}[r["goal_met"]]
        lines.append(f"  {100 * r['loss']:4.0f}% {r['probe']:<8} {r['gallery']:<8} "
                     f"{r['features']:<9} "
                     f"{100 * r['rank1']:6.1f}% {r['probes']:>6} {r['low_confidence']:>6} "
                     f"{r['refused']:>7} {100 * r['loss_measured']:8.1f}% "
                     f"{100 * r['guessed_share']:7.1f}% "
                     f"{r['rmse_cm_median']:9.3f}/{r['rmse_cm_mean']:.3f}/"
                     f"{r['rmse_cm_max']:.3f}  {goal}")
    seeds = sorted({r["seed"] for r in rows if r["loss"]})
    for loss in sorted({r["loss"] for r in rows if r["loss"]}):
        for seed in seeds:
            w = next(r["worst"] for r in rows if r["loss"] == loss and r["seed"] == seed)
            lines.append(f"  worst trial at {100 * loss:.0f} % (seeds {seed}+row): {w['trial']} "
                         f"{w['rmse_cm']:.2f} cm (it met {100 * w['loss_rate']:.0f} % loss, "
                         f"mean burst {w['mean_burst']:.0f} datagrams)")
        if len(seeds) > 1:
            for probe in ("decoded", "masked"):
                fused = [r["rank1"] for r in rows if r["loss"] == loss and r["gallery"] == "mocap"
                         and r["features"] == "fused" and r["probe"] == probe]
                lines.append(f"  fused, {probe} probes, mocap gallery at {100 * loss:.0f} % "
                             f"over {len(seeds)} seeds: {100 * np.mean(fused):.1f} % (spread "
                             f"{100 * np.min(fused):.1f}-{100 * np.max(fused):.1f}; runs "
                             f"{', '.join(f'{100 * x:.1f}' for x in fused)})")
    for g in loss_goal(rows):
        verdict = "met" if g["goal_met"] else "missed"
        lines.append(f"  goal (fused, {g['probe']} probes, mean of {g['seeds']} seeds at "
                     f"{100 * g['loss']:.0f} %): {100 * g['mean']:.1f} % vs lossless "
                     f"{100 * g['lossless']:.1f} %, within {LOSS_GOAL_POINTS:g} point: "
                     f"{verdict}")
    return "\n".join(lines)


ONE_CYCLE_GOAL = 0.85


def one_cycle_table(index: Path, mocap: list) -> list[dict]:
    """Rank-1 (leave-one-trial-out, the gallery the whole mocap trials) of probes cut to one
    full cycle of one foot: the first cycle to close in each trial, and every cycle (each
    trial weighing the same); a cut the short-walk path refuses counts as a miss."""
    rows = read_index(index)
    out = []
    for every in (False, True):
        probes, refused = one_cycle_probes(rows, 106, every)
        for f in FEATURE_SETS:
            r = rank1_with_refusals(probes, refused, mocap, f, per_trial=every)
            out.append({"cut": "every cycle" if every else "first cycle", "features": f, **r,
                        "goal": ONE_CYCLE_GOAL if f == "fused" and not every else None,
                        "refusals": sorted({t for t, _, _ in refused})})
    return out


def format_one_cycle(rows: list[dict]) -> str:
    lines = ["Probes cut to one full cycle of one foot (0.2 s either side), gallery the whole "
             "mocap trials, rank-1 leave-one-trial-out",
             f"  {'cut':<12} {'features':<9} {'rank-1':>7} {'probes':>6} {'trials':>6} "
             f"{'refused':>7} {'goal':>5}"]
    for r in rows:
        goal = f"{100 * r['goal']:.0f}%" if r["goal"] else "-"
        lines.append(f"  {r['cut']:<12} {r['features']:<9} {100 * r['rank1']:6.1f}% "
                     f"{r['probes']:>6} {r['trials']:>6} {r['refused']:>7} {goal:>5}")
    return "\n".join(lines)


def placement_table(index: Path, mocap: list, loss: float = LOSS_RATES[0]) -> dict:
    """Where the gait watcher runs: on the gateway (the clean skeleton, before the link) or on
    the decoder host (the decoded stream after ``loss``).  Live-window rank-1 on both, the
    watcher's CPU per stream second (the daemon's GaitWatcher) beside the v2 encoder's and
    decoder's, and what goes over the wire under [auth] for each placement."""
    from gateway.daemon.events import event_record
    from gateway.gait.watch import MatchEvent
    from gateway.stream.authlink import stream_max_payload
    from gateway.stream.encoder import StreamEncoder

    rows = [r for r in read_index(index)]
    clean, decoded, link_cpu, encode_cpu, stream_s = [], [], 0.0, 0.0, 0.0
    watcher_s = 0.0
    sealed = None
    for k, row in enumerate(rows):
        try:
            motion = read_motion(row.path)
        except GatewayError:
            continue
        started = time.process_time()
        encoder = StreamEncoder(motion.skeleton, motion.fps,
                                StreamParams.preset("default",
                                                    max_payload=stream_max_payload(True)), 1)
        datagrams = [d for frame in motion.channels for d in encoder.push(frame)]
        datagrams += encoder.flush()
        encode_cpu += time.process_time() - started
        started = time.process_time()
        out, _ = decoded_motion(motion, loss, k)
        link_cpu += time.process_time() - started
        stream_s += motion.frames / motion.fps
        clean.append((motion, row.subject, row.trial))
        decoded.append((out, row.subject, row.trial))
        others = [t for t in mocap if t.trial != row.trial]
        if others:
            watcher_s += watcher_cpu(motion, others)
        if sealed is None:
            subjects = ("08", "walker-20261224T142000Z")
            records = [event_record(MatchEvent(s, 31.5, 2.4, (2, 2), "llr").as_dict(), 1)
                       for s in subjects]
            sealed = {"trial": row.trial, "seconds": motion.frames / motion.fps,
                      "subjects": list(subjects), **sealed_sizes(records, datagrams)}
    gateway_side = window_rank1(clean, mocap, 106)
    decoder_side = window_rank1(decoded, mocap, 106)
    return {"loss": loss, "burst": LOSS_BURST, "streams": len(clean),
            "stream_s": stream_s,
            "window_rank1": {"gateway": gateway_side, "decoder": decoder_side},
            "watcher_cpu_s_per_stream_s": watcher_s / stream_s,
            "encoder_cpu_s_per_stream_s": encode_cpu / stream_s,
            "link_cpu_s_per_stream_s": link_cpu / stream_s,
            "wire": sealed}


def format_placement(p: dict) -> str:
    w, wire = p["window_rank1"], p["wire"]
    per_s = wire["stream_bytes"] / wire["seconds"]
    return "\n".join([
        f"Watcher placement ({p['streams']} streams, {p['stream_s']:.0f} s; decoder side after "
        f"{100 * p['loss']:.0f} % loss, burst {p['burst']:g})",
        f"  live-window rank-1 (two strides of each foot, mocap gallery, trial left out): "
        f"gateway {100 * w['gateway']['rank1']:.1f} %, decoder {100 * w['decoder']['rank1']:.1f}"
        f" % ({w['gateway']['streams']} streams)",
        f"  CPU per stream second on this host: watcher (GaitWatcher, frame by frame) "
        f"{1000 * p['watcher_cpu_s_per_stream_s']:.1f} ms, v2 encoder "
        f"{1000 * p['encoder_cpu_s_per_stream_s']:.1f} ms, encoder+link+decoder "
        f"{1000 * p['link_cpu_s_per_stream_s']:.1f} ms",
        f"  on the wire under [auth] (encrypted): the stream {per_s:.0f} B/s in "
        f"{wire['stream_datagrams']} datagrams of {wire['trial']} (either placement); a "
        f"gateway-side match event {wire['event_bytes'][0]} / {wire['event_bytes'][1]} B for "
        f"subject ids of {len(wire['subjects'][0])} / {len(wire['subjects'][1])} characters "
        f"(ciphertext as long as the record); decoder side: no event on the link"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", type=Path, default=DEFAULT_INDEX)
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--folds", type=int, default=10)
    parser.add_argument("--no-svm", action="store_true", help="skip the SVM table")
    parser.add_argument("--camera", action="store_true",
                        help="add the camera path rows (keypoints synthesised from the trials, "
                        "fitted by the body fitter) at --camera-noise cm")
    parser.add_argument("--camera-only", action="store_true",
                        help="only the camera path rows (and the mocap rank-1 beside them)")
    parser.add_argument("--camera-noise", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    for block, what in (("loss", "v2 streams decoded after 30 and 60 %% burst loss"),
                        ("one-cycle", "probes cut to one full cycle of one foot"),
                        ("placement", "the gait watcher before vs after the link")):
        parser.add_argument(f"--{block}", action="store_true", help=f"add the rows of {what}")
        parser.add_argument(f"--{block}-only", action="store_true",
                            help=f"only the rows of {what} (combinable with the other --*-only)")
    parser.add_argument("--loss-seeds", type=int, default=4,
                        help="repeat the lossy-link rows with this many trace seeds per trial")
    args = parser.parse_args(argv)
    if not args.index.exists():
        return data_absent(args.index)
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    trials, unreadable = load(args.index)
    templates, skipped = templates_at(trials, 106)
    blocks = {  # name: (report key, rows, text)
        "camera": ("camera_path", lambda: camera_table(args.index, templates, args.camera_noise),
                   format_camera),
        "loss": ("lossy_link", lambda: loss_table(args.index, templates,
                                                  seeds=args.loss_seeds), format_loss),
        "one_cycle": ("one_cycle", lambda: one_cycle_table(args.index, templates),
                      format_one_cycle),
        "placement": ("watcher_placement", lambda: placement_table(args.index, templates),
                      format_placement)}
    only = [b for b in blocks if getattr(args, f"{b}_only")]
    if only:
        report = {"index": str(args.index)}
        texts = []
        for name in only:
            key, rows, text = blocks[name]
            result = measured(rows)
            # the camera block keeps its bare rows (as before the other blocks came)
            report[key] = result["rows"] if name == "camera" else result
            texts.append(text(result["rows"]) + f"\n  ({result['cpu_s']:.1f} CPU s, load "
                         f"{result['load'][0]:.2f} -> {result['load'][1]:.2f})")
        report["seconds"] = time.perf_counter() - started
        (args.out / f"table_4_{'_'.join(only)}.json").write_text(json.dumps(report, indent=1))
        print(json.dumps(report) if args.json else "\n\n".join(texts))
        return 0
    rank1 = []
    for features in FEATURE_SETS:
        for distance in DISTANCES:
            for side in SIDES_CHOICE:
                e = leave_one_trial_out(templates, distance, side, features)
                rank1.append({"features": features, "distance": distance, "side": side,
                              "rank1": e.accuracy, "probes": e.probes,
                              "thesis": THESIS_RANK1.get((distance, side))
                              if features == "dynamics" else None})
    borda = []
    for samples in SAMPLE_COUNTS:
        at = templates if samples == 106 else templates_at(trials, samples)[0]
        for candidates in CANDIDATES:
            for borda_lists in BORDA_LISTS:
                for distance in ("manhattan", "euclidean"):
                    e = leave_one_trial_out(at, distance, "both", "dynamics", candidates,
                                            borda_lists)
                    borda.append({"samples": samples, "candidates": candidates,
                                  "borda_lists": borda_lists, "distance": distance,
                                  "rank1": e.accuracy, "probes": e.probes})
    thesis = leave_one_trial_out(templates, "manhattan", "both", "dynamics")
    misses = [{"trial": t, "subject": s, "predicted": p} for t, s, p in thesis.predictions
              if s != p]
    default = leave_one_trial_out(templates)
    plot_confusion(default, args.out / "table_4_confusion.png",
                   f"fused (default), manhattan: rank-1 {100 * default.accuracy:.1f}% "
                   f"of {default.probes} probes")
    curves = {f: open_set(templates, features=f) for f in FEATURE_SETS}
    evidence = {f: evidence_curve(templates, f) for f in FEATURE_SETS}
    plot_open_set(curves, evidence, args.out / "table_4_open_set.png")
    llr_rows = []
    for name, curve in evidence.items():
        tau = curve.threshold_at(TARGET_FMR)
        held, taus = curve.held_out_fmr()
        llr_rows.append({
            "features": name, "eer": curve.eer, "threshold_fmr_1pct": tau,
            "fmr_at_threshold": curve.rates_at(tau)[0],
            "fnmr_at_threshold": curve.rates_at(tau)[1], "held_out_fmr": held,
            "fold_thresholds": taus, "rank1_llr": float(np.isfinite(curve.genuine).mean()),
            "genuine": len(curve.genuine), "impostor": len(curve.impostor),
            # the EER's 90 % interval over subject resamplings (tools/gait_open_set.py)
            "eer_90pct": list(eer_interval(curve, np.array([t.subject for t in templates])))})
    plot_misses(templates, misses, args.out / "table_4_misses.png")
    open_rows = []
    for name, curve in curves.items():
        tau = curve.threshold_at(0.01)
        open_rows.append({
            "features": name, "eer": curve.eer, "eer_threshold": curve.eer_threshold,
            "threshold_fmr_1pct": tau, "fnmr_at_fmr_1pct": curve.rates_at(tau)[1],
            "default_threshold": DEFAULT_THRESHOLDS[name],
            "fmr_at_default": curve.rates_at(DEFAULT_THRESHOLDS[name])[0],
            "fnmr_at_default": curve.rates_at(DEFAULT_THRESHOLDS[name])[1],
            "genuine": len(curve.genuine), "impostor": len(curve.impostor)})
    # The posture scales in gateway/gait/angles.py are this set's between-trial spreads.
    spread = np.stack([t.posture for t in templates]).std(axis=0)
    spreads = {n: [round(float(a), 2), float(b)]
               for n, a, b in zip(POSTURE_NAMES, spread, POSTURE_SPREAD_DEG, strict=True)}
    svm = [] if args.no_svm else svm_table(trials, args.folds)
    camera = camera_table(args.index, templates, args.camera_noise) if args.camera else []
    extra = {blocks[b][0]: measured(blocks[b][1]) for b in ("loss", "one_cycle", "placement")
             if getattr(args, b)}
    elapsed = time.perf_counter() - started
    report = {"index": str(args.index), "trials": len(trials) + len(unreadable),
              "templates": len(templates), "skipped": skipped + unreadable,
              "rank1": rank1, "borda_variants": borda, "thesis_method_misses": misses,
              "svm": svm, "open_set": open_rows, "open_set_llr": llr_rows,
              "camera_path": camera, **extra,
              "seconds": elapsed,
              "posture_spread_deg": spreads,
              "machine": f"{platform.machine()} {platform.python_version()}",
              "plots": [str(args.out / "table_4_confusion.png"),
                        str(args.out / "table_4_open_set.png"),
                        str(args.out / "table_4_misses.png")]}
    (args.out / "table_4.json").write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{args.index}: {len(templates)} of {report['trials']} trials with a full cycle of "
          f"each foot; skipped {', '.join(t for t, _ in report['skipped']) or 'none'}")
    print(f"\nRank-1, leave-one-trial-out, Borda ({rank1[0]['probes']} probes, 106 samples)")
    print(f"  {'features':<9} {'distance':<12} {'side':<6} {'ours':>7} {'thesis':>7}")
    for r in rank1:
        thesis = f"{100 * r['thesis']:6.1f}%" if r["thesis"] is not None else "      -"
        print(f"  {r['features']:<9} {r['distance']:<12} {r['side']:<6} "
              f"{100 * r['rank1']:6.1f}% {thesis}")
    print("\nThe thesis method (dynamics, side both) by reading of the Borda lists "
          "(default: subject, joint)")
    print(f"  {'candidates':<10} {'lists':<6} " + " ".join(
        f"{d[:6]}@{n:<4}" for n in SAMPLE_COUNTS for d in ("manhattan", "euclidean")))
    for candidates in CANDIDATES:
        for borda_lists in BORDA_LISTS:
            cells = [r for r in borda if r["candidates"] == candidates
                     and r["borda_lists"] == borda_lists]
            print(f"  {candidates:<10} {borda_lists:<6} " + " ".join(
                f"{100 * r['rank1']:9.1f}%" for r in cells))
    print(f"  missed by dynamics/manhattan/both ({len(misses)} of {rank1[0]['probes']}): "
          + ", ".join(f"{m['trial']}->{m['predicted']}" for m in misses))
    if svm:
        print(f"\nSVM one-vs-rest (linear), {args.folds}-fold CV over strides")
        print(f"  {'samples':>7} {'features':<9} {'strides':>7} {'subj':>4} "
              f"{'by stride':>15} {'by trial (subj)':>20} {'thesis':>15}")
        for r in svm:
            thesis = (f"{r['thesis'][0]:.3f} ± {r['thesis'][1]:.3f}" if r["thesis"]
                      else "-")
            print(f"  {r['samples']:>7} {r['features']:<9} {r['strides']:>7} "
                  f"{r['subjects']:>4} {r['accuracy']:.3f} ± {r['std']:.3f}   "
                  f"{r['accuracy_by_trial']:.3f} ± {r['std_by_trial']:.3f} "
                  f"({r['subjects_by_trial']:>2}) {thesis:>15}")
    print("\nOpen set (Manhattan; impostors leave-one-subject-out)")
    print(f"  {'features':<9} {'EER':>6} {'tau@1%':>7} {'FNMR@1%':>8} {'default':>8} "
          f"{'FMR':>6} {'FNMR':>6}")
    for r in open_rows:
        print(f"  {r['features']:<9} {100 * r['eer']:5.1f}% {r['threshold_fmr_1pct']:7.3f} "
              f"{100 * r['fnmr_at_fmr_1pct']:7.1f}% {r['default_threshold']:8.3f} "
              f"{100 * r['fmr_at_default']:5.1f}% {100 * r['fnmr_at_default']:5.1f}%")
    print("\nOpen set, population model (log-likelihood ratio; model refitted without each "
          "probe's subject)")
    print(f"  {'features':<9} {'EER':>6} {'90% (subj.)':>11} {'tau@1%':>7} {'FMR':>6} "
          f"{'FNMR':>6} {'held-out FMR':>12} {'rank-1':>7}")
    for r in llr_rows:
        low, high = r["eer_90pct"]
        print(f"  {r['features']:<9} {100 * r['eer']:5.1f}% {100 * low:5.1f}-{100 * high:4.1f}% "
              f"{r['threshold_fmr_1pct']:7.2f} "
              f"{100 * r['fmr_at_threshold']:5.1f}% {100 * r['fnmr_at_threshold']:5.1f}% "
              f"{100 * r['held_out_fmr']:11.1f}% {100 * r['rank1_llr']:6.1f}%")
    if camera:
        print("\n" + format_camera(camera))
    for b in ("loss", "one_cycle", "placement"):
        key, _, text = blocks[b]
        if key in extra:
            print("\n" + text(extra[key]["rows"]))
    worst = max(spreads.items(), key=lambda kv: abs(kv[1][0] - kv[1][1]))
    print(f"\nPosture spreads measured here vs the built-in scales: largest difference "
          f"{worst[0]} {worst[1][0]:.2f}° vs {worst[1][1]:.1f}°")
    print(f"\n{elapsed:.1f} s on {report['machine']}; plots and JSON in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
