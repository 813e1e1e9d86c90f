"""Gait through the link and on short walks: decoded v2 streams, one-cycle probes, placement.

Each walking trial is streamed through the real v2 encoder, a burst-loss trace (the thesis
model, the trial's own seed, the same for every loss rate) and the real decoder
(``gateway.stream.simulate``), then measured like any recording; or cut to one full cycle of
one foot (the cycle that closes first, 0.2 s either side for the strike detector), as a
walker crossing the view in about two seconds.  The placement rows put the gait watcher
before the link (the gateway's clean skeleton) and after it (the decoder's output) and
measure what each costs and sends.  Used by ``python -m tools.table_4 --loss`` /
``--one-cycle`` / ``--placement``.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from gateway.errors import GatewayError
from gateway.formats import read_motion
from gateway.gait import GaitError
from gateway.gait.angles import motion_kinematics
from gateway.gait.cycles import kinematic_cycles
from gateway.gait.match import GaitTemplate, motion_template, rank_subjects
from gateway.gait.trust import guessed_frames, guessed_runs, trusted_frames
from gateway.gait.watch import GaitWatcher, window_templates
from gateway.skeleton.model import Motion
from gateway.stream.compact import MARK_INTERPOLATED
from gateway.stream.params import StreamParams
from gateway.stream.simulate import simulate

#: The link the issue asks about: the thesis' burst-loss model, mean burst 12 datagrams.
LOSS_BURST = 12.0
#: Either side of a cut cycle's heel strikes: the strike detector needs a swing before the
#: opening strike and a stance after the closing one.
CUT_MARGIN_S = 0.2


def decoded_motion(motion: Motion, loss: float, seed: int, burst: float = LOSS_BURST
                   ) -> tuple[Motion, dict]:
    """``motion`` as the decoder outputs it after a v2 stream (the default preset) through
    ``loss`` burst loss; with the run's statistics (``rmse_cm``, measured ``loss_rate``) and
    ``guessed_frames``, the runs the session summary lists (:mod:`gateway.gait.trust`)."""
    result = simulate(motion, StreamParams.preset("default"), loss=loss, burst=burst, seed=seed)
    runs = guessed_runs(guessed_frames(result.marks == MARK_INTERPOLATED))
    return result.decoded, {**result.stats, "guessed_frames": runs}


def decoded_templates(rows, samples: int, loss: float, seed: int = 0, masked: bool = False
                      ) -> tuple[list[GaitTemplate], list[tuple[str, str, str]], list[dict]]:
    """Probe templates of the index ``rows`` decoded through the link at ``loss`` (seed + row
    number), built as ``gait match`` builds a clip's (one full cycle of one foot is enough:
    a low-confidence probe; those with a cycle of each foot could be enrolled); with
    ``masked``, as ``gait match`` builds them with the session summary beside the clip (no
    cycle across the frames the decoder guessed); the trials refused (trial, subject,
    reason); per trial the decoded error, the loss it met and the frames guessed."""
    probes, runs = decoded_probes(rows, samples, loss, seed)
    out, skipped = probes["masked" if masked else "decoded"]
    return out, skipped, runs


def decoded_probes(rows, samples: int, loss: float, seed: int = 0) -> tuple[dict, list[dict]]:
    """:func:`decoded_templates` both ways from one decoding of each trial: ``{"decoded":
    (probes, refused), "masked": (probes, refused)}`` and the per-trial runs."""
    probes: dict[str, tuple[list, list]] = {"decoded": ([], []), "masked": ([], [])}
    runs = []
    for k, row in enumerate(rows):
        try:
            motion = read_motion(row.path)
            decoded, stats = decoded_motion(motion, loss, seed + k)
        except GatewayError as exc:
            for _, skipped in probes.values():
                skipped.append((row.trial, row.subject, str(exc)))
            continue
        trusted = trusted_frames(stats["guessed_frames"], decoded.frames)
        runs.append({"trial": row.trial, "rmse_cm": stats["rmse_cm"],
                     "loss_rate": stats["loss_rate"], "mean_burst": stats["mean_burst"],
                     "guessed": int((~trusted).sum()), "frames": decoded.frames})
        for kind, mask in (("decoded", None), ("masked", trusted)):
            out, skipped = probes[kind]
            try:
                out.append(motion_template(decoded, samples, row.subject, row.trial,
                                           min_feet=1, trusted=mask))
            except GatewayError as exc:
                skipped.append((row.trial, row.subject, str(exc)))
    return probes, runs


def clip_probes(rows, samples: int) -> tuple[list[GaitTemplate], list[tuple[str, str, str]]]:
    """Probe templates of the index ``rows`` as recorded, built as ``gait match`` builds a
    clip's (the lossless reference of :func:`decoded_templates`), and the trials refused."""
    out, refused = [], []
    for row in rows:
        try:
            out.append(motion_template(read_motion(row.path), samples, row.subject, row.trial,
                                       min_feet=1))
        except GatewayError as exc:
            refused.append((row.trial, row.subject, str(exc)))
    return out, refused


def enrollable(templates: list[GaitTemplate]) -> list[GaitTemplate]:
    """The templates ``gait enroll`` would take: a full cycle of each foot."""
    return [t for t in templates if not t.meta.get("low_confidence")]


def first_cycle_clip(motion: Motion) -> tuple[Motion, str]:
    """The recording cut to its first full cycle of one foot (the cycle that closes first,
    :data:`CUT_MARGIN_S` either side) and that foot; :class:`GatewayError` without one."""
    cycles = kinematic_cycles(motion_kinematics(motion))
    if not cycles:
        raise GatewayError(f"{motion.source}: no full gait cycle to cut")
    return cycle_clip(motion, min(cycles, key=lambda c: c.end))


def cycle_clip(motion: Motion, cycle) -> tuple[Motion, str]:
    a = max(int((cycle.start - CUT_MARGIN_S) * motion.fps), 0)
    b = min(int(np.ceil((cycle.end + CUT_MARGIN_S) * motion.fps)) + 1, motion.frames)
    return dataclasses.replace(motion, channels=motion.channels[a:b].copy()), cycle.side


def one_cycle_probes(rows, samples: int, every: bool = False
                     ) -> tuple[list[GaitTemplate], list[tuple[str, str, str]]]:
    """One-cycle probes of the index ``rows`` (the first cycle to close, or with ``every``
    each full cycle of either foot), built as ``gait match`` builds a short clip's
    (``min_feet=1``); the cuts the short-walk path refuses (trial, subject, reason)."""
    out, refused = [], []
    for row in rows:
        try:
            motion = read_motion(row.path)
            if every:
                cuts = [cycle_clip(motion, c)
                        for c in kinematic_cycles(motion_kinematics(motion))]
            else:
                cuts = [first_cycle_clip(motion)]
        except GatewayError as exc:
            refused.append((row.trial, row.subject, str(exc)))
            continue
        for clip, _ in cuts:
            try:
                out.append(motion_template(clip, samples, row.subject, row.trial, min_feet=1))
            except GatewayError as exc:
                refused.append((row.trial, row.subject, str(exc)))
    return out, refused


def rank1_with_refusals(probes: list[GaitTemplate], refused: list[tuple[str, str, str]],
                        gallery: list[GaitTemplate], features: str = "fused",
                        per_trial: bool = False) -> dict:
    """Leave-one-trial-out rank-1 of ``probes`` against ``gallery`` (each probe's own trial
    left out, ranked as ``gait match`` ranks), over the probes whose subject has another trial
    there; a refused cut of such a trial, or a comparison the matcher refuses, is a miss.
    With ``per_trial`` each trial weighs the same however many probes it gave."""
    hits, trials, one_foot = [], [], 0
    for probe in probes:
        others = [t for t in gallery if t.trial != probe.trial]
        if not any(t.subject == probe.subject for t in others):
            continue
        try:
            best = rank_subjects(probe, others, features=features)[0].subject
        except GaitError:  # refused (posture across skeleton families): a miss
            best = ""
        hits.append(best == probe.subject)
        trials.append(probe.trial)
        one_foot += bool(probe.meta.get("low_confidence"))
    missed = [t for t, subject, _ in refused
              if any(g.subject == subject and g.trial != t for g in gallery)]
    hits.extend([False] * len(missed))
    trials.extend(missed)
    h = np.asarray(hits, dtype=float)
    if per_trial and len(h):
        names = np.asarray(trials)
        rate = float(np.mean([h[names == t].mean() for t in sorted(set(trials))]))
    else:
        rate = float(h.mean()) if len(h) else float("nan")
    return {"rank1": rate, "probes": len(hits), "trials": len(set(trials)),
            "refused": len(missed), "low_confidence": one_foot}


def window_rank1(motions: list[tuple[Motion, str, str]], gallery: list[GaitTemplate],
                 samples: int) -> dict:
    """The live watcher's view: every analysis window (two strides of each foot) of each
    stream identified against ``gallery`` with the stream's trial left out; rank-1 with each
    trial weighing the same, and CPU seconds per stream second of cutting and matching."""
    per_trial, cpu, stream_s = [], 0.0, 0.0
    for motion, subject, trial in motions:
        others = [t for t in gallery if t.trial != trial]
        if not any(t.subject == subject for t in others):
            continue
        started = time.process_time()
        windows = window_templates(motion, samples, subject, trial)
        hits = [rank_subjects(w, others)[0].subject == subject for w in windows]
        cpu += time.process_time() - started
        stream_s += motion.frames / motion.fps
        if hits:
            per_trial.append(float(np.mean(hits)))
    return {"rank1": float(np.mean(per_trial)) if per_trial else float("nan"),
            "streams": len(per_trial), "cpu_s_per_stream_s": cpu / max(stream_s, 1e-9)}


def watcher_cpu(motion: Motion, gallery: list[GaitTemplate]) -> float:
    """CPU seconds the daemon's watcher (:class:`GaitWatcher`, fed frame by frame as the live
    loop feeds it) spends on ``motion``."""
    watcher = GaitWatcher(motion.skeleton, motion.fps, gallery)
    started = time.process_time()
    for frame in motion.channels:
        watcher.push(frame)
    return time.process_time() - started


def sealed_sizes(records: list[dict], stream: list[bytes]) -> dict:
    """Bytes on the wire under ``[auth]`` (encrypted, the default): each match event record
    sealed as the gateway's event sender seals it (purpose ``events``), and the stream's
    datagrams sealed (purpose ``stream``)."""
    from gateway import auth
    from gateway.stream.authlink import LinkSealer

    key = auth.generate_key(1)
    events = LinkSealer(key, purpose="events")
    link = LinkSealer(key, purpose="stream")
    event_bytes = [len(events.seal([json.dumps(r).encode()])[0]) for r in records]
    stream_bytes = [len(d) for d in link.seal(stream)]
    return {"event_bytes": event_bytes, "stream_datagrams": len(stream_bytes),
            "stream_bytes": int(np.sum(stream_bytes)), "overhead_bytes": auth.OVERHEAD}
