"""What the benchmarks share (tools/report.py): where the shared data is, and what a tool says
when it is absent; the transmission benchmarks' seeds run in order, in one process or in
workers, with the same results."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from tools.report import SHARED_DATA_ENV, run_seeds, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]
#: Every tool that reads the shared data (found by what it calls, so a new one is held too).
DATA_TOOLS = sorted(p.stem for p in (ROOT / "tools").glob("*.py")
                    if p.stem != "report" and "shared_data_dir()" in p.read_text())

# Runs each tool named on the command line as ``python -m tools.<name> --out OUT`` would, in
# one interpreter (one import of numpy and the package for all of them), and prints
# {tool: [exit status, stdout, stderr]}.  A tool another imported (bench_time_syndromes reads
# bench_transmission's clips) is dropped from sys.modules first: runpy warns otherwise.
RUN_TOOLS = """
import contextlib, io, json, runpy, sys
out, results = sys.argv[1], {}
for tool in sys.argv[2:]:
    sys.modules.pop("tools." + tool, None)
    stdout, stderr = io.StringIO(), io.StringIO()
    sys.argv = [tool, "--out", out]
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            runpy.run_module("tools." + tool, run_name="__main__", alter_sys=True)
            status = 0
        except SystemExit as exc:
            status = exc.code
    results[tool] = [status, stdout.getvalue(), stderr.getvalue()]
print(json.dumps(results))
"""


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


def test_shared_data_is_the_environment_s_folder_else_the_one_beside_the_checkout(
        monkeypatch, tmp_path):
    monkeypatch.setenv(SHARED_DATA_ENV, str(tmp_path))
    assert shared_data_dir() == tmp_path
    monkeypatch.delenv(SHARED_DATA_ENV)
    assert shared_data_dir() == ROOT.parent / "shared" / "data"


def test_only_tools_report_spells_out_where_the_shared_data_is():
    sources = [*(ROOT / "tools").glob("*.py"), *(ROOT / "tests").glob("*.py")]
    spelled = [p.name for p in sources if p.name not in ("report.py", Path(__file__).name)
               and ('"shared" / "data"' in p.read_text() or
                    f'environ.get("{SHARED_DATA_ENV}"' in p.read_text())]
    assert spelled == []
    assert len(DATA_TOOLS) >= 13  # the benchmarks and tables of December


def test_a_tool_reads_the_shared_data_the_environment_names(tmp_path, fixtures):
    data = tmp_path / "data"
    (data / "leap" / "decoded").mkdir(parents=True)
    # 50 frames of one right hand (tests/fixtures/README.md); ../shared/data holds 8 recordings
    shutil.copy(fixtures / "leap_pinch57_v2_short.json", data / "leap" / "decoded")
    run = subprocess.run(
        [sys.executable, "-m", "tools.bench_hand_fit", "--json", "--out", str(tmp_path / "out")],
        cwd=ROOT, env={**os.environ, SHARED_DATA_ENV: str(data)}, capture_output=True,
        text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    rows = json.loads(run.stdout)["recordings"]
    assert [(r["recording"], r["frames"]) for r in rows] == [("leap_pinch57_v2_short.json", 50)]


def test_every_data_tool_says_in_one_line_that_the_shared_data_is_absent(tmp_path):
    absent = tmp_path / "no-shared-data"
    run = subprocess.run(
        [sys.executable, "-c", RUN_TOOLS, str(tmp_path / "out"), *DATA_TOOLS],
        cwd=ROOT, env={**os.environ, SHARED_DATA_ENV: str(absent)}, capture_output=True,
        text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    results = json.loads(run.stdout)
    assert sorted(results) == DATA_TOOLS
    for tool, (status, stdout, stderr) in results.items():
        assert (status, stdout) == (2, ""), f"{tool}: {status} {stdout!r} {stderr!r}"
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and str(absent) in lines[0], f"{tool}: {stderr!r}"
    assert not (tmp_path / "out").exists()  # nothing written

