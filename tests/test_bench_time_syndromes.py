"""tools/bench_time_syndromes: its entropy and window arithmetic against known answers, the
finite-length search against the Slepian–Wolf converse, and its reading of the real decoders
against the source clip."""

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import norm

from gateway.formats import read_bvh
from gateway.stream.channel import loss_trace
from gateway.stream.compact import MARK_INTERPOLATED, MARK_RECEIVED, MARK_REPAIRED
from gateway.stream.groupcode import to_gray
from gateway.stream.params import StreamParams
from gateway.stream.simulate import trace_length
from tools import bench_time_syndromes as ts


def test_binary_entropy_known_answers():
    h = ts.binary_entropy([0.0, 0.11, 0.5, 0.89, 1.0])
    assert h[1] == pytest.approx(0.4999, abs=2e-4)  # the textbook H(0.11) ≈ ½ bit
    assert h[3] == pytest.approx(h[1])
    assert h[[0, 2, 4]] == pytest.approx([0.0, 1.0, 0.0])
    assert ts.sw_bits([0.11, 0.11, 0.5, 0.0]) == pytest.approx(2.0, abs=1e-3)


def _discrete_gaussian_entropy(sigma: float) -> float:
    k = np.arange(-int(12 * sigma) - 3, int(12 * sigma) + 4)
    p = norm.cdf((k + 0.5) / sigma) - norm.cdf((k - 0.5) / sigma)
    p = p[p > 0]
    return float(-(p * np.log2(p)).sum())


def test_max_entropy_bound_is_tight_for_wide_gaussians_and_a_bound_otherwise():
    # Independent: the entropy of a Gaussian discretised to integers, summed bin by bin.
    assert ts.max_entropy_bits(30.0**2) == pytest.approx(_discrete_gaussian_entropy(30.0),
                                                         abs=0.01)
    for sigma in (0.3, 0.7, 2.0):
        assert ts.max_entropy_bits(sigma**2) >= _discrete_gaussian_entropy(sigma)
    # Uniform over 8 integers: 3 bits, variance (8² − 1)/12.
    assert 3.0 <= ts.max_entropy_bits((64 - 1) / 12) <= 3.3


def test_bit_planes_and_gray_codes():
    assert to_gray(np.arange(8)).tolist() == [0, 1, 3, 2, 6, 7, 5, 4]
    errs = ts.plane_errors(np.array([0b1010, 0xFFFF]), np.array([0b1000, 0x0000]))
    assert errs.tolist() == [1, 2] + [1] * 14
    # 0 and 0xFFFF are neighbours across the wrap: Gray codes differ in the top bit only.
    assert ts.plane_errors(to_gray([0xFFFF]), to_gray([0])).tolist() == [0] * 15 + [1]


def test_windows_gaps_and_cover():
    mask = np.zeros((7, 2), dtype=bool)
    mask[[1, 2, 3, 6], 0] = True
    mask[4, 1] = True
    assert ts.window_counts(mask, 3).tolist() == [[2, 0], [1, 1], [1, 0]]
    assert ts.gap_runs(mask)[:, 0].tolist() == [False, False, True, True, False, False, False]
    counts = np.array([[2], [0], [4]])
    need = counts * 5.0
    delivered = np.array([1.0, 1.0, 0.5])
    # Bits per keyframe each window needs: 2·5/10 = 1, none, 4·5/(10·0.5) = 4.
    assert ts.cover_rate(need, counts, delivered, 10, 0.0, 0.3) == pytest.approx(1.0)
    assert ts.cover_rate(need, counts, delivered, 10, 0.0, 0.5) == pytest.approx(4.0)
    assert ts.cover_rate(need, counts, delivered, 10, 1.0, 0.3) == pytest.approx(2.0)
    assert ts.corrected_windows(need, delivered, 2.0, 10, 0.0)[:, 0].tolist() == [
        True, True, False]
    trace = np.zeros(100, dtype=bool)
    trace[10:15] = True  # slot 2 of slots 2..3 (window 0's successor), 5 datagrams each
    assert ts.window_delivery(trace, 4, 2, 5).tolist() == [0.5, 1.0]
    # Spread over the next two windows (slots 2..5, then 4..7): 5 of 20 lost, then none.
    assert ts.window_delivery(trace, 4, 2, 5, span=2).tolist() == [0.75, 1.0]


def test_classify_reads_v2_marks_and_v3_intervals():
    marks = np.array([[MARK_RECEIVED, MARK_REPAIRED, MARK_INTERPOLATED]])
    helped, floor = ts.classify(marks, None, None)
    assert helped.tolist() == [[False, False, True]] and floor.tolist() == [[False, True, False]]
    marks = np.array([[MARK_REPAIRED] * 3 + [MARK_INTERPOLATED]])
    widths = np.array([[16, 8, 1, 0]])
    helped, floor = ts.classify(marks, widths, np.array([3, 3, 3, 3]))
    assert helped.tolist() == [[True, False, False, True]]
    assert floor.tolist() == [[False, True, False, False]]


def test_finite_length_bp_needs_at_least_the_slepian_wolf_rate():
    """Blocks of 8 keyframes × 16 planes, 4 of them with their 3 low planes unknown (p = ½):
    Σ h = 12 bits; by the Slepian–Wolf converse no code gets them right from fewer rows
    (BP may guess right now and then: at least 90 % of it)."""
    rates = np.array([0.5, 0.5, 0.5] + [0.0] * 13)
    g = ts.finite_length_gap(rates, 4, 8, trials=16, seed=3)
    assert g["sum_h"] == pytest.approx(12.0, rel=1e-6)
    assert g["block_bits"] == 128
    assert g["rows"] >= 0.9 * g["sum_h"]
    assert g["failed"] <= 0.25 and np.isfinite(g["gap"])
    assert ts.finite_length_gap(rates, 0, 8, trials=16)["rows"] == 0.0


@pytest.fixture(scope="module")
def motion():
    return read_bvh(Path(__file__).parent / "fixtures" / "cmu_60_01_short.bvh").slice(0, 120)


def _errors(motion, name, params, loss):
    trace = loss_trace("thesis", trace_length(motion.frames), loss, 12.0, 0)
    out, (helped, decoded, true) = ts._measure(name, motion, params, trace, 0)
    q = ts._quantiser(motion, params)
    return out, helped, np.abs(np.rint((true - decoded) / q.step))


def test_v2_without_loss_needs_no_help(motion):
    out, helped, err = _errors(motion, "v2@full", StreamParams(method="v2", budget=40_000.0),
                               0.0)
    assert out["helped"] == 0 and out["floor"] == 0
    assert err.max() == 0  # its 16-bit copies: the source clip's codes exactly
    assert out["oracle_rmse_cm"] == pytest.approx(out["rmse_cm"])


def test_v3_intervals_hold_the_source_codes(motion):
    """Through 60 % loss: every keyframe the probe says sits in a fine cell is within one of
    the source clip's code, those needing help are the others, and the oracle is not worse."""
    params = StreamParams(method="v3", budget=20_000.0)
    out, helped, err = _errors(motion, "v3@full", params, 0.6)
    assert 0 < out["helped"] < helped.size
    fine_cell = 1 << int(ts._ProbedLayeredDecoder.fine.max())
    assert err[~helped].max() < fine_cell
    assert err[helped].max() >= fine_cell  # interpolated ones miss by more somewhere
    assert out["oracle_rmse_cm"] <= out["rmse_cm"]
    assert out["floor_rmse_cm"] <= out["oracle_rmse_cm"] + 1e-9
    windows = -(-motion.frames // params.interleave_window)
    assert sum(out["window_counts"]) == motion.channels.shape[1] * windows


def test_v3_intervals_read_after_two_pieces_hold_the_source_codes(motion):
    """At a budget deep enough for fine layers to leave a keyframe the two ends of its
    interval: every keyframe a copy reached has the source clip's code inside the interval
    the probe read, and those left two pieces count as needing help (their span)."""
    params = StreamParams(method="v3", budget=40_000.0)
    trace = loss_trace("thesis", trace_length(motion.frames), 0.6, 12.0, 0)
    out, (helped, _, _) = ts._measure("v3@full", motion, params, trace, 0)
    probe = ts._ProbedLayeredDecoder
    q = ts._quantiser(motion, params)
    codes = q.codes(motion.channels)
    starts = np.array([probe.starts[f] for f in range(motion.frames)])
    widths = np.array([probe.widths[f] for f in range(motion.frames)])
    two = np.array([probe.two[f] for f in range(motion.frames)])
    reached = starts >= 0
    assert reached.mean() > 0.3
    offset = (codes - starts) % (1 << q.bits)
    assert (offset[reached] < widths[reached]).all()
    assert two.any() and out["two_pieces"] == int(two.sum())
    assert helped[two].all() and out["two_pieces_helped"] == out["two_pieces"]
