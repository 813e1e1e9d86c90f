"""tools/hostile.py briefly: every structure-aware hostile class against a real decoder process
on loopback while a real gateway streams into it (the classes interleaved in one run)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def hostile():
    from tools import hostile

    return hostile


def test_a_decoder_process_survives_every_hostile_class_within_its_bounds(hostile, tmp_path):
    result = hostile.hostile(tmp_path, hostile.fuzz_decoder.CLASSES, rate=800.0, seconds=1.5,
                             count=2000, baseline=False, together=True)
    (row,) = result["classes"]
    # forged headers, disordered parts, unjoined ENDs, oversized datagrams and many ids sent
    assert row["sent"] >= 1000
    # never exited (exit 0 at SIGTERM), no internal error, no corrupt file, real file ended
    assert row["survived"], row
    assert row["peak_rss_mb"] <= hostile.RSS_LIMIT_MB
    # a liveness bound, not a speed figure: the step the STATUS shows is far inside the
    # watchdog (the tool's table reports it against the 1 s goal; 11 s before the bounds)
    assert row["slowest_step_s"] < hostile.WATCHDOG_S
    # the real stream decoded beside it, against its own lossless decoding (0.0103 cm): what
    # a loaded machine's socket drops is repaired or interpolated, not lost
    assert row["real_frames"] > 60
    assert row["real_rmse_cm"] < 3 * result["reference_rmse_cm"]
    # the reliability report carries it as its hostile table
    from tools import reliability_report

    rows = reliability_report.table({"fuzz": [], "flood": [], "faults": [], "hostile": result})
    assert [r[0] for r in rows] == ["hostile: all classes"]
    assert "survived yes" in rows[0][1] and rows[0][2] in ("met", "MISSED")


def test_with_auth_the_forged_classes_never_reach_the_real_stream(hostile, tmp_path):
    result = hostile.hostile(tmp_path, hostile.fuzz_decoder.CLASSES, rate=800.0, seconds=1.0,
                             count=1000, together=True, authenticated=True, quota_mb=2.0)
    key = tmp_path / "link.key"
    assert key.stat().st_mode & 0o777 == 0o600
    base, (row,) = result["baseline"], result["classes"]
    assert row["sent"] >= 500
    for r in (base, row):
        assert r["survived"], r
        assert r["peak_rss_mb"] <= hostile.RSS_LIMIT_MB
        # session files under the decoder's [sessions] quota_mb (2 MB here)
        assert 0 < r["bytes_written"] <= 2e6 and r["within_quota"]
    # every forged datagram refused by the envelope before the codec: the real stream's
    # decoded frames, over the frames both runs hold, give bit for bit the baseline's error,
    # which is the encoder's quantisation error decoded in-process (0.0103 cm)
    lo, hi = row["real_window"]
    assert hi - lo > 60
    assert row["real_rmse_window_cm"] == base["real_rmse_window_cm"]
    assert row["rmse_within"]
    assert base["real_rmse_window_cm"] < 1.1 * result["reference_rmse_cm"]
    # the reliability report carries it as its [auth] hostile table
    from tools import reliability_report

    rows = reliability_report.table({"fuzz": [], "flood": [], "faults": [],
                                     "hostile_auth": result})
    assert [r[0] for r in rows] == ["hostile [auth]: all classes"]
    assert "within quota" in rows[0][1]


def test_the_kernel_drop_counters_count_exactly_what_a_full_socket_lost(hostile):
    import socket

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the kernel's minimum or so
    sink.bind(("127.0.0.1", 0))
    port = sink.getsockname()[1]
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    before, drops0 = hostile.udp_counters(), hostile.socket_drops(port)
    try:
        for _ in range(300):
            sender.sendto(bytes(1000), ("127.0.0.1", port))
        sink.setblocking(False)
        read = 0
        while True:
            try:
                sink.recv(2000)
            except BlockingIOError:
                break
            read += 1
        drops = hostile.socket_drops(port) - drops0
    finally:
        sender.close()
        sink.close()
    after = hostile.udp_counters()
    # every datagram sent was either read or dropped by this socket's full buffer
    assert 0 < read < 300 and drops == 300 - read
    # the namespace's RcvbufErrors saw at least those (other programs' drops count too)
    assert after["RcvbufErrors"] - before["RcvbufErrors"] >= drops


def test_at_line_rate_a_decoder_process_stays_within_its_bounds(hostile, tmp_path):
    # one run, the classes mixed (the tool runs each alone too: --line-rate)
    result = hostile.hostile(tmp_path, hostile.fuzz_decoder.CLASSES, rate=0.0, seconds=1.0,
                             count=0, baseline=False, senders=2, together=True)
    rows = result["classes"]
    assert [r["class"] for r in rows] == ["all classes"]
    for row in rows:
        # two processes sending as fast as they can: measured, not paced
        assert row["senders"] == 2 and row["sent"] > 1000 and row["seconds"] >= 0.9
        assert row["mb_per_s"] == pytest.approx(row["sent_bytes"] / row["seconds"] / 1e6)
        assert row["socket_drops"] is not None and 0 <= row["socket_drops"] <= row["sent"]
        assert row["survived"], {k: row[k] for k in (
            "exited_early", "exit_status", "internal_errors", "real_frames", "corrupt", "files")}
        assert row["peak_rss_mb"] <= hostile.RSS_LIMIT_MB
        assert row["slowest_step_s"] < hostile.WATCHDOG_S  # liveness, not a speed figure
        assert row["real_frames"] > 0  # the real stream, lossy as it may be, decoded
    assert result["line_rate"]
    # the reliability report carries it as its line-rate table
    from tools import reliability_report

    table = reliability_report.table({"fuzz": [], "flood": [], "faults": [],
                                      "hostile_line_rate": result})
    assert [r[0] for r in table] == [f"hostile at line rate: {r['class']}" for r in rows]
    assert all("datagrams/s" in r[1] and "MB/s" in r[1] for r in table)
