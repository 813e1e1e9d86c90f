"""Live gait watcher on continuous streams: several walkers in turn, and non-walking motion.

A split draws (by its seed) one trial of each subject with two usable ones or more to stream;
each sequence joins one walking trial of each of ``--walkers`` subjects (drawn, and ordered, by
the sequence's seed) from the shared AMASS walking set, with a stand (the last pose held, a
small sway) and a turn on the spot between them (``gateway/testing/walker_stream.py``), and
streams it through the daemon's watcher (``GaitWatcher``, 0.1 s blocks).  The gallery holds the
OTHER trials of those subjects; the population model and its live threshold are calibrated on
every trial but the streamed ones (as ``gait calibrate`` would on a background index).  Per
walker: flagged once, the right subject, the delay from the walk's first frame and from the
heel strike closing its first full cycle (found offline on the whole stream) to the flag; flags
whose cycle lies in a stand or a turn are false flags.  Then the non-walking clips (17_10
boxing, 60_01 salsa, 85_12 and 85_14 breakdance), each at several playback rates and joined
the same way, to ``--nonwalk-min`` minutes: every flag there is false.

Two decisions are run (``gateway/gait/watch_decision.py``): ``window`` (each window alone at
the model's live threshold, the daemon's default) and ``walk`` (each subject's ratio averaged
over the walk's newest windows, span and threshold chosen per walk at 1 % on the background
windows' leave-one-subject-out scores).  Both are also judged per walk on the background
(``background`` rows: the share of impostor walks flagged).  Walkers the window decision did
not flag within the goal are diagnosed: their windows' evidence against the threshold, how
often their own subject ranked first (and who else did), the whole walk scored as a clip
against the clip threshold, their walking speed against their enrolled trials', and the share
of background impostor walks a threshold at their best window would let through.

    .venv/bin/python -m tools.bench_gait_live [--splits 2] [--sequences 3] [--walkers 6]
                                              [--seed 1] [--nonwalk-min 10] [--json]
                                              [--out out/]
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

from gateway.formats import read_motion
from gateway.gait.angles import motion_kinematics
from gateway.gait.dataset import index_windows, read_index
from gateway.gait.likelihood import calibrate, calibrate_live, rank_subjects_llr
from gateway.gait.match import DEFAULT_FEATURES, motion_template
from gateway.gait.watch import GaitWatcher, WalkWindows
from gateway.gait.watch_decision import calibrate_walk_rule, window_rule_walk_rates
from gateway.testing.walker_stream import (
    STREAM_FPS,
    attribute_flags,
    first_cycle_ends,
    join_performers,
    stretched,
)
from tools.report import data_absent, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]
DATA = shared_data_dir() / "amass-cmu"
DEFAULT_INDEX = DATA / "walk" / "walk_index.csv"
DEFAULT_NAMED = DATA / "named"
NON_WALKING = ("17_10", "60_01", "85_12", "85_14")
#: Playback rates of the non-walking clips: more distinct material from the same recordings.
RATES = (0.8, 0.9, 1.0, 1.1, 1.25, 0.85, 0.95, 1.05, 1.15, 1.2)
#: A streamed walk longer than this is cut (its first seconds): a walker crossing a view.
MAX_WALK_S = 12.0
#: Goal: each walker flagged within this long after its first full cycle.
GOAL_AFTER_CYCLE_S = 5.0
#: The watcher's decisions compared: each window alone, or evidence carried over the walk.
DECISIONS = ("window", "walk")
BLOCK = 3  # frames per push: 0.1 s resolution of the emission time


def watch(watcher: GaitWatcher, channels: np.ndarray) -> list[tuple[float, str, float, bool]]:
    """Stream ``channels`` through ``watcher``; ``(emitted, subject, cycle time, low
    confidence)`` per flag, ``emitted`` the stream time of the block's last frame."""
    out = []
    for a in range(0, len(channels), BLOCK):
        block = channels[a:a + BLOCK]
        for e in watcher.push(block, a / watcher.fps):
            out.append(((a + len(block) - 1) / watcher.fps, e.subject, e.time, e.low_confidence))
    return out


def watch_stream(stream, gallery, model, rule):
    """A new watcher (the daemon's, at :data:`STREAM_FPS`) over ``stream``: the watcher, its
    flags (:func:`watch`), the CPU seconds they took, and the flags attributed to the
    stream's performers, with those that fell in no walk (``attribute_flags``)."""
    watcher = GaitWatcher(stream.motion.skeleton, STREAM_FPS, gallery, model=model,
                          walk_rule=rule)
    start = time.process_time()
    flags = watch(watcher, stream.motion.channels)
    cpu = time.process_time() - start
    performers, stray = attribute_flags(stream, [(e, s, t) for e, s, t, _ in flags])
    return watcher, flags, cpu, performers, stray


def prepare(index: Path, samples: int, seed: int, progress: bool):
    """The walking set split for the benchmark: per subject with two usable trials or more,
    one streamed trial (drawn by ``seed``) and the others enrolled; the model calibrated on
    everything but the streamed trials."""
    rows = read_index(index)
    templates, motions = [], {}
    for k, row in enumerate(rows):
        if not row.path.name.endswith("_poses.bvh"):  # one skeleton: the AMASS refits
            continue
        motion = read_motion(row.path)
        if abs(motion.fps - STREAM_FPS) > 0.01:
            continue
        try:
            templates.append(motion_template(motion, samples, row.subject, row.trial))
        except Exception as exc:  # noqa: BLE001 - a trial without a cycle of each foot
            print(f"  {row.trial}: skipped: {exc}", file=sys.stderr)
            continue
        motions[row.trial] = motion
        if progress:
            print(f"\r  reading trials {k + 1}/{len(rows)}", end="", file=sys.stderr)
    if progress:
        print(file=sys.stderr)
    rng = np.random.default_rng(seed)
    by_subject: dict[str, list] = {}
    for t in templates:
        by_subject.setdefault(t.subject, []).append(t)
    streamed = {}
    for subject, own in sorted(by_subject.items()):
        if len(own) >= 2:
            streamed[subject] = own[int(rng.integers(len(own)))].trial
    held = set(streamed.values())
    gallery = [t for t in templates if t.subject in streamed and t.trial not in held]
    background = [t for t in templates if t.trial not in held]
    model, _ = calibrate(background, DEFAULT_FEATURES)
    scores = calibrate_live(model, background, index_windows(background, samples))
    walk = calibrate_walk_rule(scores)
    rules = {"window": None, "walk": walk.rule}
    calibration = {"window": window_rule_walk_rates(scores, model.live_threshold),
                   "walk": walk.spans[walk.rule.span],
                   "walk_spans": list(walk.spans.values()),
                   "impostor_walks": walk.impostors, "genuine_walks": walk.genuine}
    return motions, streamed, gallery, model, background, rules, calibration, scores


def walk_clip(motion):
    """The streamed stretch of a trial: its first :data:`MAX_WALK_S`."""
    if motion.duration > MAX_WALK_S:
        motion = motion.slice(0, int(MAX_WALK_S * motion.fps))
    return motion


def sequence_stream(k, seed, args, motions, streamed, up):
    rng = np.random.default_rng(seed * 1000 + k)
    subjects = list(rng.permutation(sorted(streamed)))[:args.walkers]
    clips = [(walk_clip(motions[streamed[s]]), "walk", s, streamed[s]) for s in subjects]
    return join_performers(clips, up, rng)


def run_sequence(k, seed, stream, gallery, model, rule, decision):
    first_cycle = first_cycle_ends(stream)
    _, _, cpu, performers, stray = watch_stream(stream, gallery, model, rule)
    walkers = []
    for p, end in zip(performers, first_cycle, strict=True):
        p.first_cycle_end = end
        walkers.append({
            "subject": p.part.subject, "trial": p.part.trial,
            "start_s": round(p.part.start, 2), "walk_s": round(p.part.end - p.part.start, 2),
            "flags": len(p.subjects), "flagged": p.subjects,
            "once": p.flagged_once, "right": p.right,
            "delay_s": None if p.delay_s is None else round(p.delay_s, 2),
            "after_cycle_s": None if p.delay_after_cycle_s is None
            else round(p.delay_after_cycle_s, 2)})
    return {"split": seed, "sequence": k, "decision": decision,
            "seconds": round(stream.motion.duration, 1),
            "cpu_s": round(cpu, 2),
            "walkers": walkers, "false_flags": [{"at_s": round(e, 2), "subject": s, "in": kind}
                                                for e, s, kind in stray]}


def run_non_walking(args, gallery, model, up, rule=None):
    named = {n: read_motion(args.named / f"{n}_poses.bvh") for n in NON_WALKING}
    rng = np.random.default_rng(args.seed)
    clips, total = [], 0.0
    for rate in RATES:
        for n in NON_WALKING:
            if total >= 60 * args.nonwalk_min:
                break
            clip = stretched(named[n], rate)
            clips.append((clip, "clip", n, f"{n}x{rate:g}"))
            total += clip.duration
    stream = join_performers(clips, up, rng)
    watcher, flags, cpu, performers, stray = watch_stream(stream, gallery, model, rule)
    per_clip: dict[str, int] = dict.fromkeys(NON_WALKING, 0)
    for p in performers:
        per_clip[p.part.subject] += len(p.subjects)
    return {"seconds": round(stream.motion.duration, 1),
            "clip_seconds": round(total, 1), "clips": len(clips),
            "cpu_s": round(cpu, 2), "analyses": watcher.analyses,
            "refused_not_walking": watcher.refused, "scored": watcher.scored,
            "flags": len(flags), "flags_per_clip": per_clip,
            "flags_in_stand_or_turn": len(stray),
            "flagged": [{"at_s": round(e, 2), "subject": s} for e, s, _, _ in flags]}


def diagnose(motion, subject, trial, gallery, model, scores, samples) -> dict:
    """Why a walker was not flagged in time: see the module docstring."""
    cutter = WalkWindows(motion.skeleton, motion.fps, samples, min_feet=1, segment=True)
    own, first, others = [], 0, {}
    for probe in cutter.push(motion.channels):
        ranking = rank_subjects_llr(probe, gallery, model, None, live=True)
        own.append(next((m.evidence for m in ranking if m.subject == subject), None))
        if ranking[0].subject == subject:
            first += 1
        else:
            others[ranking[0].subject] = others.get(ranking[0].subject, 0) + 1
    whole = rank_subjects_llr(motion_template(motion, samples, subject, trial), gallery, model)
    enrolled = [t.tempo[0] for t in gallery if t.subject == subject and t.tempo is not None]
    template = motion_template(motion, samples, subject, trial)
    seen = [e for e in own if e is not None]
    best = max(seen) if seen else None
    return {
        "trial": trial, "subject": subject, "windows": len(own),
        "own_evidence": [None if e is None else round(e, 2) for e in own],
        "best_window": None if best is None else round(best, 2),
        "live_threshold": round(model.live_threshold, 2),
        "own_first": first, "others_first": others,
        "whole_walk_top": whole[0].subject,
        "whole_walk_own": round(next(m.evidence for m in whole if m.subject == subject), 2),
        "clip_threshold": round(model.threshold, 2),
        "log_speed": None if template.tempo is None else round(float(template.tempo[0]), 2),
        "enrolled_log_speed": [round(float(v), 2) for v in enrolled],
        "impostor_walks_at_best": None if best is None else
        round(window_rule_walk_rates(scores, best)["impostor_walk_fmr"], 3)}


def summarise(runs: list[dict]) -> dict:
    walkers = [w for r in runs for w in r["walkers"]]
    return {
        "walkers": len(walkers), "once": sum(w["once"] for w in walkers),
        "right": sum(w["right"] for w in walkers),
        "within_goal": sum(w["once"] and w["after_cycle_s"] is not None
                           and w["after_cycle_s"] <= GOAL_AFTER_CYCLE_S for w in walkers),
        "missed": sum(w["flags"] == 0 for w in walkers),
        "repeated": sum(w["flags"] > 1 for w in walkers),
        "wrong": sum(w["flags"] > 0 and not w["right"] for w in walkers),
        "false_flags": sum(len(r["false_flags"]) for r in runs),
        "delays_s": [w["delay_s"] for w in walkers if w["delay_s"] is not None],
        "after_cycle_s": [w["after_cycle_s"] for w in walkers if w["after_cycle_s"] is not None],
    }


def print_table(result: dict) -> None:
    print(f"live gait watcher: {len(result['splits'])} splits x {result['sequences']} "
          f"sequences of {result['walkers']} walkers")
    for sp in result["splits"]:
        print(f"  split {sp['seed']}: gallery of {sp['gallery_templates']} templates "
              f"({sp['gallery_subjects']} subjects), model on {sp['background_templates']} "
              f"background trials, live threshold {sp['live_threshold']:.2f} nats")
        c = sp["calibration"]
        print(f"    background walks ({c['impostor_walks']} impostor, {c['genuine_walks']} "
              f"genuine, leave-one-subject-out), per decision:")
        for name, row in [("window", c["window"])] + [
                (f"walk span {r['span']}" + (" (chosen)" if r["span"] == c["walk"]["span"]
                                             else ""), r) for r in c["walk_spans"]]:
            print(f"      {name:<20} threshold {row['threshold']:6.2f}: impostor walks "
                  f"flagged {100 * row['impostor_walk_fmr']:4.1f} %; genuine right "
                  f"{row['right']}, wrong {row['wrong']}, never {row['never']}")
    for decision in result["decisions"]:
        runs = [r for r in result["runs"] if r["decision"] == decision]
        print(f"  decision {decision}:")
        print(f"  {'split':>5} {'seq':>3} {'walker':>7} {'trial':>7} {'start':>6} {'walk':>5} "
              f"{'flags':>5} {'right':>5} {'delay':>6} {'after cycle':>11}  flagged")
        for seq in runs:
            for w in seq["walkers"]:
                d = "-" if w["delay_s"] is None else f"{w['delay_s']:.1f}"
                c = "-" if w["after_cycle_s"] is None else f"{w['after_cycle_s']:.1f}"
                print(f"  {seq['split']:>5} {seq['sequence']:>3} {w['subject']:>7} "
                      f"{w['trial']:>7} {w['start_s']:6.1f} {w['walk_s']:5.1f} {w['flags']:>5} "
                      f"{'yes' if w['right'] else 'no':>5} {d:>6} {c:>11}  "
                      f"{','.join(w['flagged'])}")
            for f in seq["false_flags"]:
                print(f"  {seq['split']:>5} {seq['sequence']:>3} false flag {f['subject']} at "
                      f"{f['at_s']:.1f} s (in a {f['in']})")
        s = result["summary"][decision]
        print(f"  walkers {s['walkers']}: flagged once {s['once']}, right subject {s['right']}, "
              f"wrong {s['wrong']}, within {GOAL_AFTER_CYCLE_S:g} s of a full cycle "
              f"{s['within_goal']}; never flagged {s['missed']}; flagged more than once "
              f"{s['repeated']}; false flags on stands/turns {s['false_flags']}")
        if s["delays_s"]:
            after = s["after_cycle_s"]
            print(f"  delay from walk start: median {np.median(s['delays_s']):.1f} s, max "
                  f"{max(s['delays_s']):.1f} s; after the first full cycle: median "
                  f"{np.median(after):.1f} s, 90th percentile {np.percentile(after, 90):.1f} "
                  f"s, max {max(after):.1f} s")
        n = result["non_walking"].get(decision)
        if n:
            print(f"  non-walking: {n['seconds'] / 60:.1f} min ({n['clips']} clips of "
                  f"{', '.join(NON_WALKING)} at {len(RATES)} playback rates, stands and turns), "
                  f"{n['analyses']} windows analysed, {n['refused_not_walking']} probes refused "
                  f"as not walking, {n['scored']} scored: {n['flags']} flags "
                  f"({', '.join(f'{k} {v}' for k, v in n['flags_per_clip'].items())}; "
                  f"{n['flags_in_stand_or_turn']} in stands/turns)")
    if result["diagnosis"]:
        print("  not flagged within the goal by the window decision (each once per split):")
        for d in result["diagnosis"]:
            ev = ", ".join("-" if e is None else f"{e:.0f}" for e in d["own_evidence"])
            others = ", ".join(f"{k} x{v}" for k, v in d["others_first"].items()) or "none"
            print(f"    split {d['split']} {d['trial']:>7}: {d['windows']} windows, own ratio "
                  f"[{ev}] (best {d['best_window']}, live threshold {d['live_threshold']}); "
                  f"own subject first in {d['own_first']}, others first: {others}; whole walk "
                  f"as a clip {d['whole_walk_own']} (top {d['whole_walk_top']}, clip "
                  f"threshold {d['clip_threshold']}); log speed {d['log_speed']} vs enrolled "
                  f"{d['enrolled_log_speed']}; a threshold at its best window flags "
                  f"{100 * (d['impostor_walks_at_best'] or 0):.0f} % of impostor walks")
    print(f"  CPU {result['cpu_s']:.1f} s (watcher {result['watcher_cpu_s']:.1f} s for "
          f"{result['stream_s'] / 60:.1f} min of stream), load average "
          f"{result['load_before'][0]:.2f} -> {result['load_after'][0]:.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", type=Path, default=DEFAULT_INDEX)
    parser.add_argument("--named", type=Path, default=DEFAULT_NAMED)
    parser.add_argument("--splits", type=int, default=2,
                        help="streamed/enrolled splits of the walking set (each calibrated)")
    parser.add_argument("--sequences", type=int, default=3, help="sequences per split")
    parser.add_argument("--walkers", type=int, default=6)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--samples", type=int, default=106)
    parser.add_argument("--nonwalk-min", type=float, default=10.0)
    parser.add_argument("--decisions", nargs="+", choices=DECISIONS, default=list(DECISIONS))
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    args = parser.parse_args(argv)
    if not args.index.is_file():
        return data_absent(args.index)
    load_before = os.getloadavg()
    start = time.process_time()
    runs, splits, diagnosis = [], [], []
    for split in range(args.splits):
        seed = args.seed + split
        motions, streamed, gallery, model, background, rules, calibration, scores = prepare(
            args.index, args.samples, seed, not args.json)
        up = motion_kinematics(next(iter(motions.values()))).up
        streams = [sequence_stream(k, seed, args, motions, streamed, up)
                   for k in range(args.sequences)]
        for decision in args.decisions:
            runs.extend(run_sequence(k, seed, stream, gallery, model, rules[decision], decision)
                        for k, stream in enumerate(streams))
        late = sorted({(w["subject"], w["trial"]) for r in runs
                       if r["split"] == seed and r["decision"] == args.decisions[0]
                       for w in r["walkers"] if not (w["once"] and w["right"]
                                                     and w["after_cycle_s"] is not None
                                                     and w["after_cycle_s"]
                                                     <= GOAL_AFTER_CYCLE_S)})
        for subject, trial in late:
            row = diagnose(walk_clip(motions[trial]), subject, trial, gallery, model, scores,
                           args.samples)
            diagnosis.append({"split": seed, **row})
        splits.append({"seed": seed, "streamed_trials": streamed,
                       "gallery_templates": len(gallery),
                       "gallery_subjects": len({t.subject for t in gallery}),
                       "background_templates": len(background),
                       "live_threshold": model.live_threshold,
                       "walk_rule": {"span": rules["walk"].span,
                                     "threshold": rules["walk"].threshold},
                       "calibration": calibration})
    non_walking = {d: run_non_walking(args, gallery, model, up, rules[d])
                   for d in args.decisions} if args.nonwalk_min > 0 else {}
    result = {
        "tool": "bench_gait_live", "index": str(args.index), "seed": args.seed,
        "sequences": args.sequences, "walkers": args.walkers, "features": DEFAULT_FEATURES,
        "decisions": args.decisions, "splits": splits,
        "runs": runs, "non_walking": non_walking,
        "summary": {d: summarise([r for r in runs if r["decision"] == d])
                    for d in args.decisions},
        "diagnosis": diagnosis,
        "cpu_s": time.process_time() - start,
        "watcher_cpu_s": sum(r["cpu_s"] for r in runs) +
        sum(n["cpu_s"] for n in non_walking.values()),
        "stream_s": sum(r["seconds"] for r in runs) +
        sum(n["seconds"] for n in non_walking.values()),
        "load_before": load_before, "load_after": os.getloadavg(),
        "machine": platform.machine(), "python": platform.python_version(),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_gait_live.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
