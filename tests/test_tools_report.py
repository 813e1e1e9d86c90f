"""What the transmission benchmarks share (tools/report.py): their seeds run in order, in
one process or in workers, with the same results."""

from __future__ import annotations

import os

from tools.report import run_seeds


def seed_square(task: tuple) -> dict:
    """A module-level task (a worker process must be able to import it)."""
    (seed,) = task
    return {"seed": seed, "square": seed * seed, "pid": os.getpid()}


def test_seeds_come_back_in_task_order_in_one_process_or_in_workers():
    tasks = [(k,) for k in range(7)]
    here = run_seeds(seed_square, tasks, jobs=1)
    assert [r["square"] for r in here] == [0, 1, 4, 9, 16, 25, 36]
    assert {r["pid"] for r in here} == {os.getpid()}
    pooled = run_seeds(seed_square, tasks, jobs=2, chunksize=3)
    assert [r["square"] for r in pooled] == [r["square"] for r in here]
    assert os.getpid() not in {r["pid"] for r in pooled}  # each ran in a worker
