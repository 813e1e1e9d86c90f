"""``gait enroll | match | eval``: enrol walkers, identify a clip, evaluate on a trial index."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from gateway.commands.common import add_motion_options, check_directory, read_motion_arg
from gateway.errors import GatewayError
from gateway.gait.cycles import DEFAULT_SAMPLES
from gateway.gait.dataset import index_windows, read_index, read_trials
from gateway.gait.gallery import Gallery, check_subject
from gateway.gait.likelihood import (
    TARGET_FMR,
    calibrate,
    calibrate_live,
    evidence_curve,
    rank_subjects_llr,
)
from gateway.gait.match import (
    BORDA_LISTS,
    CANDIDATES,
    DEFAULT_CANDIDATES,
    DEFAULT_DISTANCE,
    DEFAULT_FEATURES,
    DEFAULT_LISTS,
    DEFAULT_THRESHOLDS,
    DISTANCES,
    FEATURE_SETS,
    SIDES_CHOICE,
    Evaluation,
    comparison,
    leave_one_trial_out,
    motion_template,
    open_set,
    rank_subjects,
)
from gateway.gait.trust import read_trusted
from gateway.progress import ProgressBar


def _method_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--distance", choices=DISTANCES, default=DEFAULT_DISTANCE)
    p.add_argument("--side", choices=SIDES_CHOICE, default="both")
    p.add_argument("--features", choices=FEATURE_SETS, default=DEFAULT_FEATURES,
                   help="dynamics = the thesis method; fused (default) adds static posture")
    p.add_argument("--candidates", choices=CANDIDATES, default=DEFAULT_CANDIDATES,
                   help="what each Borda list ranks: enrolled subjects (default) or every "
                   "template")
    p.add_argument("--borda-lists", choices=BORDA_LISTS, default=DEFAULT_LISTS,
                   help="one Borda list per joint (default; left and right together) or per "
                   "curve")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def register(sub: argparse._SubParsersAction) -> None:
    gait = sub.add_parser("gait", help="gait recognition: enrol, match, evaluate")
    gsub = gait.add_subparsers(dest="gait_command", metavar="{enroll,calibrate,match,eval}",
                               required=True)

    p = gsub.add_parser("enroll", help="add a subject's walking clips to a gallery")
    p.add_argument("--gallery", type=Path, required=True, help="gallery directory")
    p.add_argument("--subject", required=True, help="subject id (also the file name)")
    p.add_argument("clips", type=Path, nargs="+", metavar="CLIP")
    add_motion_options(p, "AMC clips")
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help="samples per cycle")
    p.set_defaults(func=run_enroll)

    p = gsub.add_parser("calibrate", help="fit the gallery's population model and open-set "
                        "threshold on background walks (leave-one-subject-out)")
    p.add_argument("--gallery", type=Path, required=True, help="gallery directory")
    p.add_argument("--index", type=Path, required=True, help="background walk_index.csv")
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help="samples per cycle")
    p.add_argument("--fmr", type=float, default=TARGET_FMR,
                   help="false-match rate the stored thresholds keep")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_calibrate)

    p = gsub.add_parser("match", help="rank the gallery's subjects against a walking clip")
    p.add_argument("--gallery", type=Path, required=True)
    p.add_argument("clip", type=Path)
    add_motion_options(p, "an AMC clip")
    p.add_argument("--threshold", type=float,
                   help="open-set threshold: log-likelihood ratio (nats) with a calibrated "
                   "gallery, else Manhattan distance (default: the gallery's calibrated one, "
                   "else the built-in one of the feature set)")
    p.add_argument("--top", type=int, default=5, help="subjects to list")
    _method_options(p)
    p.set_defaults(func=run_match)

    p = gsub.add_parser("eval", help="rank-1 leave-one-trial-out and open-set trade-off")
    p.add_argument("--index", type=Path, required=True, help="walk_index.csv")
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help="samples per cycle")
    p.add_argument("--plot", type=Path, nargs="?", const=Path("out") / "gait_confusion.png",
                   metavar="PNG", help="write the normalised confusion matrix as a PNG "
                   "(default out/gait_confusion.png)")
    p.add_argument("--gallery", type=Path, help="a calibrated gallery whose stored threshold "
                   "is judged on this index (else only the curve and a subject-fold check)")
    _method_options(p)
    p.set_defaults(func=run_eval)


def run_enroll(args: argparse.Namespace) -> int:
    check_subject(args.subject)
    check_directory(args.gallery, "--gallery")
    templates = []
    for clip in args.clips:
        motion = read_motion_arg(args, clip)
        templates.append(motion_template(motion, args.samples, args.subject, clip.stem))
    path = Gallery(args.gallery).enroll(args.subject, templates)
    for t in templates:
        print(f"{t.source}: {t.cycles[0]} left + {t.cycles[1]} right cycles")
    print(f"enrolled {len(templates)} template(s) for {args.subject} in {path}")
    return 0


def run_calibrate(args: argparse.Namespace) -> int:
    if not 0.0 < args.fmr < 1.0:
        raise GatewayError(f"--fmr {args.fmr}: expected a rate between 0 and 1")
    check_directory(args.gallery, "--gallery")
    gallery = Gallery(args.gallery)
    enrolled = {t.samples for t in gallery.templates()}
    if enrolled and enrolled != {args.samples}:
        raise GatewayError(f"{args.gallery}: enrolled templates have {sorted(enrolled)} "
                           f"samples per cycle; calibrate with --samples {enrolled.pop()}")
    bar = ProgressBar(enabled=not args.json)
    _, templates, unreadable, no_cycle = _read_index_trials(args, bar)
    skipped = unreadable + no_cycle
    windows = index_windows(templates, args.samples)
    models, rows = {}, []
    for k, features in enumerate(FEATURE_SETS):
        bar("calibrating", k, len(FEATURE_SETS))
        model, curve = calibrate(templates, features, args.fmr)
        live = calibrate_live(model, templates, windows, args.fmr).curve()
        models[features] = model
        for kind, c, tau in (("trial", curve, model.threshold),
                             ("window", live, model.live_threshold)):
            held, _ = c.held_out_fmr(fmr=args.fmr)
            fmr, fnmr = c.rates_at(tau)
            rows.append({"features": features, "probe": kind, "threshold": tau, "eer": c.eer,
                         "fmr": fmr, "fnmr": fnmr, "held_out_fmr": held,
                         "impostors": effective_impostors(c)})
    bar.close()
    subjects = len({t.subject for t in templates})
    for warning in small_gallery_warnings(rows, subjects, args.fmr):
        print(f"{args.index}: warning: {warning}", file=sys.stderr)
    path = gallery.save_models(models, background=str(args.index))
    if args.json:
        print(json.dumps({"gallery": str(args.gallery), "model_file": str(path),
                          "templates": len(templates), "windows": len(windows),
                          "skipped": len(skipped), "target_fmr": args.fmr, "models": rows}))
        return 0
    print(f"{args.index}: {len(templates)} background templates of "
          f"{len({t.subject for t in templates})} subjects ({len(skipped)} skipped), "
          f"{len(windows)} live windows (rates: each trial's windows weigh one trial)")
    print(f"  {'features':<9} {'probe':<7} {'threshold':>9} {'EER':>6} {'FMR':>6} {'FNMR':>6} "
          f"{'FMR held out':>12}")
    for r in rows:
        print(f"  {r['features']:<9} {r['probe']:<7} {r['threshold']:9.3f} "
              f"{100 * r['eer']:5.1f}% {100 * r['fmr']:5.1f}% {100 * r['fnmr']:5.1f}% "
              f"{100 * r['held_out_fmr']:11.1f}%")
    print(f"  population models and thresholds (clips: trial, the daemon: window) stored in "
          f"{path}")
    return 0


#: Held out, a stored threshold may pass this many times the false matches asked for before
#: the calibration is said not to mean its FMR.
HELD_OUT_SLACK = 2.0


def effective_impostors(curve) -> int | None:
    """How many independent impostor scores set a curve's thresholds (windows of one trial
    share its weight: their effective number, (Σw)²/Σw²)."""
    impostor = getattr(curve, "impostor", None)
    if impostor is None:
        return None
    weights = np.asarray(getattr(curve, "impostor_weights", ()), dtype=float)
    if len(weights) != len(impostor) or not weights.any():
        return len(impostor)
    return int(round(weights.sum() ** 2 / (weights ** 2).sum()))


def small_gallery_warnings(rows: list[dict], subjects: int, fmr: float) -> list[str]:
    """Why a calibration's thresholds may not mean the FMR they were set at: fewer impostor
    scores than 1/FMR (no score lies above the threshold: the rate is not resolved), or
    subjects held out pass far more false matches than asked."""
    out = []
    counts = [r["impostors"] for r in rows if r.get("impostors") is not None]
    if counts and min(counts) * fmr < 1.0:
        out.append(f"{min(counts)} impostor scores ({subjects} background subjects) cannot "
                   f"resolve an FMR of {100 * fmr:g} % (needs {int(np.ceil(1 / fmr))}): enrol "
                   "more background walkers, or calibrate at a higher --fmr")
    worst = max(rows, key=lambda r: r["held_out_fmr"], default=None)
    if worst is not None and worst["held_out_fmr"] > HELD_OUT_SLACK * fmr:
        out.append(f"held out, the thresholds pass up to {100 * worst['held_out_fmr']:.1f} % "
                   f"of another subject's impostors ({worst['features']} {worst['probe']}) "
                   f"against the {100 * fmr:g} % asked: {subjects} background subjects are too "
                   "few for the threshold to mean what it says")
    return out


def run_match(args: argparse.Namespace) -> int:
    store = Gallery(args.gallery)
    gallery = store.templates()
    if not gallery:
        raise GatewayError(f"{args.gallery}: no enrolled subjects")
    samples = {t.samples for t in gallery}
    # A short walk (one full cycle of one foot) is matched, flagged low-confidence.
    motion = read_motion_arg(args, args.clip)
    # A decoded session's summary lists the frames the decoder guessed: no cycle across them.
    trusted = read_trusted(args.clip, motion.frames)
    probe = motion_template(motion, samples.pop(), min_feet=1, trusted=trusted)
    low_confidence = bool(probe.meta.get("low_confidence"))
    basis = comparison(probe, gallery, args.features)
    model = store.models().get(args.features) if args.side == "both" else None
    if basis.cross_family:
        model = None  # calibrated within one family; the ranking is on what both share
    if model is not None:
        ranking = rank_subjects_llr(probe, gallery, model, args.threshold, args.distance,
                                    candidates=args.candidates, borda_lists=args.borda_lists)
        threshold = model.threshold if args.threshold is None else args.threshold
    else:
        threshold = args.threshold
        if threshold is None:
            threshold = DEFAULT_THRESHOLDS[args.features]
        ranking = rank_subjects(probe, gallery, args.distance, args.side, args.features,
                                threshold, args.candidates, args.borda_lists)
    score = "evidence (log-likelihood ratio)" if model is not None else "distance"
    top = ranking[:max(args.top, 1)]
    if args.json:
        print(json.dumps({
            "clip": str(args.clip), "features": args.features, "distance": args.distance,
            "side": args.side, "threshold": threshold, "cycles": list(probe.cycles),
            "low_confidence": low_confidence, "compared_on": basis.as_dict(),
            "guessed_frames": None if trusted is None else int((~trusted).sum()),
            "cycles_on_guessed_frames": int(probe.meta.get("guessed_frames", 0)),
            **({"compared_side": probe.meta["feet"][0]} if low_confidence else {}),
            "open_set_score": "llr" if model is not None else "distance",
            "match": top[0].subject if top[0].accepted else None,
            "ranking": [{"subject": m.subject, "score": round(m.points, 6),
                         "distance": round(m.distance, 6), "trial": m.trial,
                         "accepted": m.accepted,
                         **({"llr": round(m.evidence, 6)} if m.evidence is not None else {})}
                        for m in top]}))
        return 0
    print(f"{args.clip}: {probe.cycles[0]} left + {probe.cycles[1]} right cycles, "
          f"features {args.features}, distance {args.distance}, side {args.side}")
    if basis.cross_family:
        print(f"  skeleton families {', '.join(basis.cross_family)} differ: compared on "
              f"{' and '.join(basis.joints)} flexion only, no open-set acceptance")
    elif basis.left_out:
        print(f"  {basis.left_out} template(s) of other skeleton families left out")
    if low_confidence:
        print(f"  low confidence: one foot's cycle only, compared on the {probe.meta['feet'][0]} "
              f"side")
    llr = f" {'LLR':>9}" if model is not None else ""
    print(f"  {'rank':>4}  {'subject':<16} {'score':>10} {'distance':>9}{llr}  trial")
    for k, m in enumerate(top, start=1):
        llr = f" {m.evidence:>9.3f}" if m.evidence is not None else ""
        print(f"  {k:>4}  {m.subject:<16} {m.points:>10.3f} {m.distance:>9.3f}{llr}  {m.trial}")
    verdict = (f"match: {top[0].subject}" if top[0].accepted
               else "no match (skeleton families differ: nearest listed, not accepted)"
               if basis.cross_family else "no match (best below the open-set threshold)")
    print(f"  {verdict} ({score} threshold {threshold:g})")
    return 0


def plot_confusion(evaluation: Evaluation, path: Path, title: str) -> None:
    """Row-normalised confusion matrix (true subject × predicted subject) as a PNG."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise GatewayError("--plot needs matplotlib: pip install 'mocap-gateway[tools]'") from None
    counts = evaluation.confusion.astype(float)
    rows = counts.sum(axis=1, keepdims=True)
    # rows: subjects that were probed; columns: every enrolled subject a probe could be given
    keep = rows[:, 0] > 0
    norm = np.divide(counts, rows, out=np.zeros_like(counts), where=rows > 0)[keep]
    fig, ax = plt.subplots(figsize=(10, 5 + 0.12 * int(keep.sum())))
    image = ax.imshow(norm, vmin=0, vmax=1, cmap="Blues", aspect="auto")
    ax.set_xticks(range(len(evaluation.subjects)), evaluation.subjects, rotation=90, fontsize=6)
    ax.set_yticks(range(int(keep.sum())), np.array(evaluation.subjects)[keep], fontsize=6)
    ax.set_xlabel("predicted subject")
    ax.set_ylabel("true subject (probe)")
    ax.set_title(title, fontsize=9)
    fig.colorbar(image, ax=ax, fraction=0.046, label="fraction of the subject's probes")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _read_index_trials(args: argparse.Namespace, bar: ProgressBar):
    """The index's templates, and its unreadable files and trials without a cycle, apart;
    every unreadable file is named on stderr (a typo in a path is not a short walk)."""
    rows = read_index(args.index)
    templates, unreadable, no_cycle = read_trials(
        rows, args.samples, progress=lambda k, n: bar("reading", k, n))
    bar.close()
    for row, why in unreadable:
        print(f"{args.index}: trial {row.trial} ({row.subject}): could not read {row.path}: "
              f"{why}", file=sys.stderr)
    if not templates:
        raise GatewayError(f"{args.index}: none of its {len(rows)} trials is usable "
                           f"({len(unreadable)} unreadable, {len(no_cycle)} without a full "
                           "cycle of each foot)")
    return rows, templates, unreadable, no_cycle


def run_eval(args: argparse.Namespace) -> int:
    if args.plot:
        check_directory(args.plot.parent if str(args.plot.parent) else Path("."), "--plot")
        if args.plot.is_dir():
            raise GatewayError(f"--plot {args.plot}: is a directory, expected a PNG file name")
    bar = ProgressBar(enabled=not args.json)
    rows, templates, unreadable, no_cycle = _read_index_trials(args, bar)
    skipped = unreadable + no_cycle
    bar("evaluating", 0, 3)
    evaluation = leave_one_trial_out(templates, args.distance, args.side, args.features,
                                     args.candidates, args.borda_lists)
    bar("evaluating", 1, 3)
    curve = open_set(templates, args.distance, args.side, args.features)
    bar("evaluating", 2, 3)
    calibrated = curve.threshold_at(0.01)
    default = DEFAULT_THRESHOLDS[args.features] if args.distance == DEFAULT_DISTANCE else None
    at_default = curve.rates_at(default) if default is not None else None
    evidence = evidence_report(templates, args.features, args.gallery) \
        if args.side == "both" else None
    bar.close()
    title = (f"{args.features}, {args.distance}, side {args.side}: rank-1 "
             f"{100 * evaluation.accuracy:.1f}% of {evaluation.probes} probes")
    if args.plot:
        plot_confusion(evaluation, args.plot, title)
    if args.json:
        print(json.dumps({
            "index": str(args.index), "features": args.features, "distance": args.distance,
            "side": args.side, "candidates": args.candidates, "borda_lists": args.borda_lists,
            "samples": args.samples, "trials": len(rows),
            "templates": len(templates),
            "skipped": [{"trial": r.trial, "reason": why} for r, why in skipped],
            "unreadable": [{"trial": r.trial, "path": str(r.path), "reason": why}
                           for r, why in unreadable],
            "without_cycle": [{"trial": r.trial, "reason": why} for r, why in no_cycle],
            "rank1": evaluation.accuracy, "probes": evaluation.probes,
            "per_subject": evaluation.per_subject,
            "open_set": {"eer": curve.eer, "eer_threshold": curve.eer_threshold,
                         "threshold_fmr_1pct": calibrated,
                         "fnmr_at_fmr_1pct": curve.rates_at(calibrated)[1],
                         "default_threshold": default,
                         "fmr_fnmr_at_default": at_default,
                         "curve": {"threshold": curve.thresholds.tolist(),
                                   "fmr": curve.fmr.tolist(), "fnmr": curve.fnmr.tolist()}},
            "open_set_llr": evidence,
            "plot": str(args.plot) if args.plot else None}))
        return 0
    print(f"{args.index}: {len(templates)} of {len(rows)} trials usable"
          + (f"; {len(no_cycle)} without a full cycle of each foot" if no_cycle else "")
          + (f"; {len(unreadable)} files could not be read (named on stderr)"
             if unreadable else ""))
    print(f"  {title}")
    for subject, acc in evaluation.per_subject.items():
        print(f"    subject {subject:<6} {100 * acc:5.1f}%")
    print(f"  open set (leave-one-subject-out impostors): EER {100 * curve.eer:.1f}% at "
          f"{curve.eer_threshold:.3f}; FMR <= 1% at threshold {calibrated:.3f} "
          f"(FNMR {100 * curve.rates_at(calibrated)[1]:.1f}%)")
    if at_default is not None:
        print(f"  default threshold {default:g}: FMR {100 * at_default[0]:.1f}%, "
              f"FNMR {100 * at_default[1]:.1f}%")
    if evidence is not None:
        print(f"  open set, population model (log-likelihood ratio, refitted without each "
              f"probe's subject): EER {100 * evidence['eer']:.1f}%; FMR <= 1% from "
              f"{evidence['threshold_fmr_1pct']:.2f} nats (FNMR "
              f"{100 * evidence['fnmr_at_fmr_1pct']:.1f}%); a threshold set on 4/5 of the "
              f"subjects passes {100 * evidence['held_out_fmr']:.1f}% of the others' impostors")
        if evidence["gallery_threshold"] is not None:
            fmr, fnmr = evidence["fmr_fnmr_at_gallery"]
            print(f"  {args.gallery} threshold {evidence['gallery_threshold']:.2f}: FMR "
                  f"{100 * fmr:.1f}%, FNMR {100 * fnmr:.1f}%")
    if args.plot:
        print(f"  confusion matrix: {args.plot}")
    return 0


def evidence_report(templates: list, features: str, gallery: Path | None) -> dict:
    """The log-likelihood-ratio open set on an index, and a calibrated gallery's threshold
    judged on it."""
    curve = evidence_curve(templates, features)
    tau = curve.threshold_at(TARGET_FMR)
    held, _ = curve.held_out_fmr()
    stored = None
    if gallery is not None:
        model = Gallery(gallery).models().get(features)
        if model is None:
            raise GatewayError(f"{gallery}: no {features} population model (gait calibrate)")
        stored = model.threshold
    return {"eer": curve.eer, "eer_threshold": curve.eer_threshold,
            "threshold_fmr_1pct": tau, "fnmr_at_fmr_1pct": curve.rates_at(tau)[1],
            "held_out_fmr": held, "gallery_threshold": stored,
            "fmr_fnmr_at_gallery": curve.rates_at(stored) if stored is not None else None,
            "genuine": len(curve.genuine), "impostor": len(curve.impostor),
            "curve": {"threshold": curve.thresholds.tolist(), "fmr": curve.fmr.tolist(),
                      "fnmr": curve.fnmr.tolist()}}
