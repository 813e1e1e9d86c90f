"""Every clip method's output, byte for byte: the sha256 of the clip files ``compress`` makes
from the committed fixtures for each method and kind of target.  Refactoring the compressor
must leave them all unchanged; a deliberate change of the coder updates them in its commit."""

from __future__ import annotations

import hashlib

import pytest

from gateway.compress.codec import compress, decompress
from gateway.formats import read_bvh

OUTPUTS = [
    ("cmu_60_01_short.bvh", "fixed", {"tolerance_cm": 0.1},
     "b278114ccec1347b2b1416b1a937feca118dc20b2eeb53641b44d747148096e5"),
    ("cmu_60_01_short.bvh", "fixed", {"ratio": 20.0},
     "c0f12c89fb715c5ecd96c912180dc3846a87ffef2829938f829fdc15011d740d"),
    ("cmu_60_01_short.bvh", "optimized", {"ratio": 20.0},
     "65d8ce3099b1455fe8b4d78b49c4c51b97a71ad76f175dbe31ada74dbd1e68f4"),
    ("cmu_60_01_short.bvh", "optimized", {"max_error_cm": 1.0},
     "d8eb88d76ca1028081a2464d64df9ce893af1d37ab1b0b01468f1a5a95277890"),
    ("cmu_60_01_short.bvh", "rd", {"ratio": 20.0},
     "5b4972abe282d777c25a7562f04d79f9fa9309250b1e218b6b1327c0ca74b7d2"),
    # rd at an error bound: its balanced passes search the refitted budget
    ("cmu_60_01_short.bvh", "rd", {"max_error_cm": 0.5},
     "201c9a172aa9bbe5897c70566bfba24678771bdc9fd7e815c402f9737c50771f"),
    ("cmu_60_01_short.bvh", "predictive", {"max_error_cm": 0.2},
     "369e514d1881db6db0c2ca922ff29aad7ac7c2db9f4e9ff0b2f11160c1658ab1"),
    ("cmu_60_01_short.bvh", "predictive", {"ratio": 8.0},
     "ebe7350342f402ce524cfd6aef1a3a453f4503017293d4a7e8fcebdf70a3dedf"),
    ("12_03_short.bvh", "rd", {"ratio": 30.0},
     "72aaf133ae00def061651e3b392428332fa663d2ccc7a78e6f8673ae314a9f78"),
]


@pytest.mark.parametrize("clip, method, target, digest", OUTPUTS)
def test_each_method_makes_the_committed_clip(fixtures, clip, method, target, digest):
    result = compress(read_bvh(fixtures / clip), method=method, **target)
    assert hashlib.sha256(result.data).hexdigest() == digest
    assert decompress(result.data).frames == read_bvh(fixtures / clip).frames


def test_the_cases_cover_every_method_of_the_dispatch_table():
    from gateway.compress.codec import METHODS, RUNS

    assert tuple(RUNS) == METHODS
    assert {method for _, method, _, _ in OUTPUTS} == set(METHODS)
