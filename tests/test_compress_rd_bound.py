"""``rd`` at an error bound does about as well as its own size search (on 17_10
``--max-mean-error 0.5`` once gave 21.75:1 while ``--ratio 30`` landed at 0.47 cm): its balanced
passes refit their choice and search the budget whose refitted file meets the bound."""

from __future__ import annotations

from pathlib import Path

from gateway.compress.codec import compress, decompress
from gateway.formats import read_motion
from gateway.metrics import rmse
from gateway.skeleton.model import guess_unit_cm

FIXTURES = Path(__file__).parent / "fixtures"


def test_rd_at_a_bound_leaves_its_size_search_under_5_percent_of_ratio():
    motion = read_motion(FIXTURES / "10_01_makehuman19.bvh")
    bound = 0.5
    result = compress(motion, max_error_cm=bound, method="rd")
    # the reference: the size search 5 % beyond the bound search's ratio misses the bound
    beyond = compress(motion, ratio=1.05 * result.ratio, method="rd")
    assert beyond.rmse_cm > bound
    # and the unrefitted, unbalanced allocation (fixed curves, one τ) is far behind
    assert result.ratio > 1.2 * compress(motion, max_error_cm=bound, method="fixed").ratio
    # the bound holds on the file itself, decoded and measured by gateway.metrics
    unit_cm = guess_unit_cm(motion.skeleton)[0]
    assert rmse(motion, decompress(result.data), unit_cm=unit_cm) <= bound * 1.001


def test_rd_at_a_bound_meets_it_when_the_plain_choice_misses(monkeypatch):
    from gateway.compress.rdtable import RDTabulation

    def coarsest(self, table, max_rmse_cm, progress=None):
        return table.pick(table.choice_at(1e30))  # far beyond any bound

    monkeypatch.setattr(RDTabulation, "rd_for_error", coarsest)
    motion = read_motion(FIXTURES / "cmu_60_01_short.bvh").slice(0, 120)
    result = compress(motion, max_error_cm=0.5, method="rd")
    unit_cm = guess_unit_cm(motion.skeleton)[0]
    assert rmse(motion, decompress(result.data), unit_cm=unit_cm) <= 0.5 * 1.001
