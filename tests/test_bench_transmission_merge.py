"""tools/bench_transmission --merge: runs of different methods tabulated together, and a run
that is not one (or went through other traces) refused in one line."""

import json

import pytest

from tools import bench_transmission as bt


def _stats(rmse: float) -> dict:
    return {"rmse_cm": rmse, "bytes_per_frame": 700.0, "loss_rate": 0.4, "mean_burst": 12.0}


def _run(path, methods: dict, seeds=(0, 1)) -> None:
    rows = [{"clip": "85_14", "loss": 0.4, "burst": 12.0, "seed": s,
             **{n: _stats(v[s]) for n, v in methods.items()}} for s in seeds]
    path.write_text(json.dumps({"meta": {}, "per_seed": rows}))


def test_two_runs_merge_seed_by_seed(tmp_path):
    _run(tmp_path / "a.json", {"ildpc": [5.0, 6.0], "v2@full": [1.0, 3.0]})
    _run(tmp_path / "b.json", {"ildpc": [5.0, 6.0], "v3@full": [0.5, 3.5]})
    rows = bt.merge_runs([tmp_path / "a.json", tmp_path / "b.json"])
    assert len(rows) == 2
    assert {"ildpc", "v2@full", "v3@full"} <= set(rows[0])
    s = bt.summarise(rows)
    assert s["methods"]["v3@full"]["rmse_cm"]["mean"] == pytest.approx(2.0)
    assert s["below"] == {"full": "1/2"}  # seed 0 below, seed 1 above


def test_a_method_on_fewer_seeds_is_summarised_over_its_own(tmp_path):
    _run(tmp_path / "a.json", {"ildpc": [5.0, 6.0, 7.0], "v2@full": [1.0, 3.0, 2.0]},
         seeds=(0, 1, 2))
    _run(tmp_path / "b.json", {"ildpc": [5.0], "repetition@full": [4.0]}, seeds=(0,))
    s = bt.summarise(bt.merge_runs([tmp_path / "a.json", tmp_path / "b.json"]))
    assert s["seeds"] == 3
    assert s["methods"]["repetition@full"]["seeds"] == 1
    assert s["methods"]["repetition@full"]["minus_ildpc"]["mean"] == pytest.approx(-1.0)
    assert s["methods"]["v2@full"]["rmse_cm"]["mean"] == pytest.approx(2.0)
    md = bt.markdown([{"clip": "85_14", "loss": 0.4, "burst": 12.0, **s}],
                     {"seeds": 3, "max_frames": None})
    assert "4.000 ± 0.000 (1)" in md  # the cell says it has one seed


def test_a_method_in_two_runs_must_agree(tmp_path):
    _run(tmp_path / "a.json", {"ildpc": [5.0, 6.0]})
    _run(tmp_path / "b.json", {"ildpc": [5.0, 6.25]})  # another trace on seed 1
    with pytest.raises(bt.RunError, match=r"b\.json: per_seed\[1\] ildpc\.rmse_cm = 6\.25"):
        bt.merge_runs([tmp_path / "a.json", tmp_path / "b.json"])


def test_runs_with_no_method_in_common_are_refused(tmp_path):
    _run(tmp_path / "a.json", {"v3@full": [1.0, 2.0]})
    _run(tmp_path / "b.json", {"repetition@full": [4.0, 5.0]})
    with pytest.raises(bt.RunError, match="no method in common"):
        bt.merge_runs([tmp_path / "a.json", tmp_path / "b.json"])


@pytest.mark.parametrize("text, field", [
    ("not json", "per_seed: not a benchmark run"),
    ('{"per_seed": {"a": 1}}', "per_seed: not a benchmark run"),
    ('{"per_seed": [{"clip": "85_14", "loss": 0.4}]}', r"per_seed\[0\]: not a row"),
    ('{"per_seed": [{"clip": "x", "loss": 0.4, "burst": 12, "seed": 0, "v2@full": 3}]}',
     r"per_seed\[0\]: not a row"),
    ('{"per_seed": []}', "per_seed: no rows"),
])
def test_a_file_that_is_not_a_run_is_one_line(tmp_path, text, field):
    path = tmp_path / "run.json"
    path.write_text(text)
    with pytest.raises(bt.RunError, match=field):
        bt.merge_runs([path])


def test_an_oversized_run_is_refused_unread(tmp_path, monkeypatch):
    _run(tmp_path / "a.json", {"ildpc": [5.0, 6.0]})
    monkeypatch.setattr(bt, "MAX_RUN_BYTES", 64)
    with pytest.raises(bt.RunError, match="limit is 64 bytes"):
        bt.merge_runs([tmp_path / "a.json"])


def test_the_command_exits_2_with_one_line(tmp_path, monkeypatch, capsys):
    (tmp_path / "bad.json").write_text("[]")
    monkeypatch.setattr("sys.argv", ["bench_transmission", "--merge", str(tmp_path / "bad.json"),
                                     "--out", str(tmp_path / "out")])
    assert bt.main() == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0]
