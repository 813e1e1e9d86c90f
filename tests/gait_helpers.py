"""Synthetic walker populations built from real gait templates, for population-model tests."""

from __future__ import annotations

import numpy as np

from gateway.gait.match import GaitTemplate


def synthetic_walkers(bases: list[GaitTemplate], subjects: int = 8, trials: int = 3,
                      seed: int = 3) -> list[GaitTemplate]:
    """Walkers made from real templates: each subject a fixed offset from one of ``bases``
    (between-subject spread), each trial that plus smaller noise (within-subject spread); the
    tempo (log speed, log stride) likewise, around a plain walk when a base carries none."""
    rng = np.random.default_rng(seed)
    out = []
    for s in range(subjects):
        base = bases[s % len(bases)]
        dyn = base.dynamics + rng.normal(0, 4.0, base.dynamics.shape)
        post = base.posture + rng.normal(0, 3.0, base.posture.shape)
        pace = (base.tempo if base.tempo is not None else np.log([1.8, 1.1])) + \
            rng.normal(0, 0.15, 2)
        for k in range(trials):
            out.append(GaitTemplate(f"s{s}", f"s{s}_{k}",
                                    dyn + rng.normal(0, 1.0, dyn.shape),
                                    post + rng.normal(0, 0.6, post.shape), base.cycles,
                                    tempo=pace + rng.normal(0, 0.03, 2)))
    return out


def synthetic_windows(walkers: list[GaitTemplate], per_trial: int = 4, seed: int = 5
                      ) -> list[GaitTemplate]:
    """Live windows of synthetic trials: each a noisier sample of its trial (two strides
    instead of the whole walk), labelled with the trial's subject and trial."""
    rng = np.random.default_rng(seed)
    out = []
    for t in walkers:
        pace = t.tempo if t.tempo is not None else np.log([1.8, 1.1])
        for k in range(per_trial):
            window = GaitTemplate(t.subject, t.trial,
                                  t.dynamics + rng.normal(0, 1.5, t.dynamics.shape),
                                  t.posture + rng.normal(0, 0.9, t.posture.shape), t.cycles,
                                  tempo=pace + rng.normal(0, 0.05, 2))
            window.meta["time"] = 1.0 + k
            out.append(window)
    return out
