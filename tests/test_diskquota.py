"""The one quota both the decoder's session files and the clip store keep: live reservations
and finished units under a byte budget, the oldest finished unit deleted first."""

from __future__ import annotations

import threading

from gateway.diskquota import DirectoryQuota


def _quota(quota_bytes: int):
    deleted: list[str] = []
    return DirectoryQuota(quota_bytes, deleted.append), deleted


def test_a_reservation_prunes_the_oldest_finished_units_first():
    quota, deleted = _quota(1000)
    # given out of order: the order key, not the insertion, says which is oldest
    quota.set_finished([(3.0, "c", 300), (1.0, "a", 300), (2.0, "b", 300)])
    assert quota.used_bytes == 900 and quota.finished_keys == ["a", "b", "c"]
    writer = object()
    assert quota.reserve(writer, 100)  # 1000: fits exactly, nothing pruned
    assert deleted == [] and quota.used_bytes == 1000
    assert quota.reserve(writer, 350)  # needs 350 more: a and b go (300 would not do)
    assert deleted == ["a", "b"] and quota.pruned == 2 and quota.pruned_bytes == 600
    assert quota.used_bytes == 300 + 450 and quota.finished_keys == ["c"]


def test_live_writers_alone_over_the_quota_are_refused_and_keep_what_they_had():
    quota, deleted = _quota(1000)
    quota.set_finished([(1.0, "old", 200)])
    one, two = object(), object()
    assert quota.reserve(one, 600)
    assert not quota.reserve(two, 500)  # even with "old" pruned: 600 + 500 > 1000
    assert deleted == ["old"] and quota.used_bytes == 600
    assert quota.room(two, 500) == 400  # what two could still write
    quota.release(one)
    assert quota.used_bytes == 0 and quota.reserve(two, 500)


def test_a_finished_unit_replaces_the_newest_of_the_same_key():
    quota, _ = _quota(10_000)
    quota.finish_unit("s1", 100, 1.0)
    quota.finish_unit("s2", 100, 2.0)
    quota.finish_unit("s2", 250, 3.0)  # the session's next segment: one unit, new total
    assert quota.finished_keys == ["s1", "s2"] and quota.used_bytes == 350


def test_a_lower_quota_holds_from_the_next_reservation():
    quota, deleted = _quota(1000)
    quota.set_finished([(1.0, "a", 400), (2.0, "b", 400)])
    quota.quota_bytes = 500  # a reload
    assert quota.reserve(object(), 10)
    assert deleted == ["a"] and quota.used_bytes == 410


def test_concurrent_writers_never_pass_the_quota():
    quota, _ = _quota(5000)
    granted = []
    lock = threading.Lock()

    def writer():
        me = object()
        for _ in range(200):
            if quota.reserve(me, 7):
                with lock:
                    granted.append(7)

    threads = [threading.Thread(target=writer) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sum(granted) == quota.used_bytes <= 5000
    assert len(granted) == 5000 // 7  # as many as fit were granted: 714 of 800 asks
