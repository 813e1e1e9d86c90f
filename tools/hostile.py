"""Hostile peers against real processes: every structure-aware class of tools/fuzz_decoder.py
sent to a ``mocap-gateway decode`` process on loopback while a ``mocap-gateway run`` process
streams the bundled clip into it.

Once without an attack (the baseline; ``--no-baseline``: the RMSE of the clip decoded in-process
from the same encoder, i.e. its quantisation error, stands in), then once per class
(``--together``: once, the classes' episodes interleaved): the decoder and the gateway start,
the real stream gets going, the class's datagrams (fresh random stream ids, CRC-valid, see
``fuzz_decoder.Episodes``) go to the decoder at ``--rate`` per second for ``--seconds`` (at
most ``--count``), then the gateway stops (END_OF_STREAM) and the decoder is stopped with
SIGTERM.  Per class: survived (the decoder never exited, exit status 0 at SIGTERM, no internal
error, the real stream's file ended by its END), peak RSS (``/proc/<pid>/status`` VmHWM),
the slowest service step (its ``STATUS=``), the longest gap between watchdog pings
(``WATCHDOG_USEC`` = 2 s, so a ping is due every second), the bytes the decoder wrote to its
output directory, and the real stream's RMSE against the clip in the baseline and under the
attack, over the stream frames every run decoded (so runs of different lengths compare the
same frames).  The decoder's ``[sessions] quota_mb`` is ``--quota-mb`` (2 MB): the bytes
written are checked against it (``within_quota``).  Goals: all survived, RSS ≤ 256 MB, step
≤ 1 s, no watchdog missed, bytes within the quota, RMSE within 10 % of the baseline's.

``--auth``: both processes with ``[auth]`` (a generated key file, mode 0600, named by both
configs); the forged datagrams are unsealed, so the envelope refuses them before the codec
and the goal is the real stream's RMSE exactly (bit for bit) the baseline's.

``--line-rate``: no pacing.  ``--senders`` processes (at ``nice`` :data:`SENDER_NICE`: on
one box the attacker shares the decoder's CPU), each with a pool of the class's datagrams
built beforehand, send as fast as the kernel takes them for ``--seconds``, each class alone
and then all of them mixed (``--together``: mixed only).  Reported besides: datagrams/s and
MB/s achieved, the decoder's CPU seconds during the attack, the decoder socket's kernel drops
(``/proc/net/udp``) and the namespace's ``RcvbufErrors``/``InErrors`` (``/proc/net/snmp``),
and with ``--auth`` the datagrams the decoder refused.  The kernel drops the real stream's
datagrams too, so its RMSE (over its own file) is reported, not a goal.

    .venv/bin/python -m tools.hostile [--classes ...] [--rate 2000] [--seconds 5] [--auth]
                                      [--quota-mb 2] [--line-rate [--senders 2]]
                                      [--receive-buffer-bytes N] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import re
import shutil
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np

from gateway import auth
from gateway.stream.transport import udp_sockets
from gateway.testing.harness import (
    Daemon,
    check_outputs,
    decoder_toml,
    free_udp_port,
    gateway_toml,
    udp_counters,
    wait_for,
)
from tools import flood, fuzz_decoder

#: The goals of issue 16.
RSS_LIMIT_MB = 256.0
STEP_LIMIT_S = 1.0
RMSE_TOLERANCE = 0.10
#: The decoder's session-file quota in these runs (MB of 10^6 bytes): small, so it is felt.
QUOTA_MB = 2.0
#: The decoder's watchdog in these runs: a ping every WATCHDOG_S / 2.
WATCHDOG_S = 2.0
#: How long a process may take to start (Python and numpy on a loaded 2-core box).
START_S = 60.0
#: The real stream's id (the attack's are random, never this one).
REAL_STREAM_ID = 0x600DF00D
#: Line rate (``--line-rate``): sender processes, and each one's pool of attack datagrams,
#: bounded in count and bytes (an oversized datagram is up to 64 KiB), sent round and round.
LINE_SENDERS = 2
#: The senders' niceness: on a real network the attacker's CPU is not the decoder's; on one
#: loopback box they share it, and at equal priority the scheduler, not the decoder, would be
#: measured.  The senders still send as fast as the kernel lets them when the decoder waits.
SENDER_NICE = 10
POOL_DATAGRAMS = 20_000
POOL_BYTES = 8 << 20


def _udp_socket(port: int) -> list[str] | None:
    """The ``/proc/net/udp`` (or ``udp6``) line of the UDP socket bound to ``port``, split."""
    for fields in udp_sockets():
        if int(fields[1].rsplit(":", 1)[1], 16) == port:
            return fields
    return None


def socket_drops(port: int) -> int | None:
    """Datagrams the kernel dropped for the UDP socket bound to ``port`` (its receive buffer
    full), its ``drops`` column; None when no such socket."""
    fields = _udp_socket(port)
    return int(fields[-1]) if fields else None


def socket_queue_bytes(port: int) -> int | None:
    """Bytes waiting in the receive queue of the UDP socket bound to ``port`` (its
    ``rx_queue``); None when no such socket."""
    fields = _udp_socket(port)
    return int(fields[4].split(":")[1], 16) if fields else None


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (``/proc/<pid>/stat``)."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def attack_pool(kinds: tuple[str, ...], seed: int) -> list[bytes]:
    """One sender's datagrams for a line-rate run: episodes of ``kinds`` in turn, at most
    :data:`POOL_DATAGRAMS` and :data:`POOL_BYTES`."""
    episodes = fuzz_decoder.Episodes(seed)
    rng = random.Random(seed)
    out: list[bytes] = []
    size = 0
    while len(out) < POOL_DATAGRAMS and size < POOL_BYTES:
        sid = rng.getrandbits(32) | 1
        if sid == REAL_STREAM_ID:
            continue
        for d in episodes.make(kinds[len(out) % len(kinds)], sid):
            out.append(d)
            size += len(d)
    return out


def blast(port: int, pool: list[bytes], seconds: float, ready, start, results) -> None:
    """A sender process: releases ``ready``, waits for ``start``, then sends ``pool`` round
    and round to ``127.0.0.1:port`` as fast as it can for ``seconds``; puts ``(datagrams,
    bytes, errors, seconds)`` on ``results``."""
    os.nice(SENDER_NICE)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    send, address, n = sock.sendto, ("127.0.0.1", port), len(pool)
    sent = size = errors = i = 0
    ready.release()
    start.wait()
    began = time.monotonic()
    end = began + seconds
    while time.monotonic() < end:
        for _ in range(64):  # the clock read every 64 sends
            d = pool[i]
            i = i + 1 if i + 1 < n else 0
            try:
                send(d, address)
            except OSError:
                errors += 1  # EMSGSIZE, ENOBUFS: the attacker's loss
                continue
            sent += 1
            size += len(d)
    results.put((sent, size, errors, time.monotonic() - began))
    sock.close()


def slowest_step_s(decoder: Daemon) -> float:
    found = [float(m) for s in decoder.notify.lines("STATUS=")
             for m in re.findall(r"slowest step ([0-9.]+) s", s)]
    return max(found, default=float("nan"))


def attack_datagrams(kinds: tuple[str, ...], count: int, seed: int) -> list[bytes]:
    """``count`` datagrams of the classes ``kinds``, episode after episode (in turn), each a
    fresh stream id."""
    if not kinds or count <= 0:
        return []
    episodes = fuzz_decoder.Episodes(seed)
    rng = random.Random(seed)
    out: list[bytes] = []
    while len(out) < count:
        sid = rng.getrandbits(32) | 1
        if sid != REAL_STREAM_ID:
            out += episodes.make(kinds[len(out) % len(kinds)], sid)
    return out[:count]


def reference_rmse_cm() -> float:
    """The real stream's RMSE with nothing lost: the clip through the gateway's encoder
    (``harness.gateway_toml``'s stream settings) and a decoder, in-process."""
    from gateway.formats import read_bvh
    from gateway.metrics import rmse
    from gateway.skeleton.model import guess_unit_cm
    from gateway.stream import StreamParams
    from gateway.stream.decoder import StreamDecoder
    from gateway.stream.encoder import StreamEncoder

    motion = read_bvh(flood.CLIP)
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(header_interval_s=0.5),
                            REAL_STREAM_ID)
    decoder = StreamDecoder()
    for d in [d for row in motion.channels for d in encoder.push(row)] + encoder.flush():
        decoder.feed(d)
    frames = decoder.finish()
    decoded = motion.with_channels(np.stack([c for _, c in frames]))
    return rmse(motion, decoded, unit_cm=guess_unit_cm(motion.skeleton)[0])


def one_run(work: Path, kinds: tuple[str, ...], rate: float, seconds: float, count: int,
            seed: int, key_file: str | None = None, quota_mb: float = QUOTA_MB,
            senders: int = 0, receive_buffer_bytes: int | None = None) -> dict:
    """``senders`` > 0: line rate, that many :func:`blast` processes for ``seconds``
    (``rate`` and ``count`` unused).  ``receive_buffer_bytes``: the decoder's
    ``[network] receive_buffer_bytes`` (default: the config's default)."""
    work = work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    out = work / "decoded"
    # an earlier run's files would count against this one's quota (and be read as its own)
    shutil.rmtree(out, ignore_errors=True)
    port = free_udp_port()
    (work / "decoder.toml").write_text(
        decoder_toml(port, out, idle=2.0, max_streams=64, key_file=key_file)
        .replace("[sessions]\n", f"[sessions]\nquota_mb = {quota_mb}\n", 1)
        .replace("[network]\n", "[network]\n" + (
            f"receive_buffer_bytes = {receive_buffer_bytes}\n" if receive_buffer_bytes else ""),
            1))
    (work / "gateway.toml").write_text(gateway_toml(port, stream=f"stream_id = {REAL_STREAM_ID}",
                                                    key_file=key_file))
    attack = [] if senders else attack_datagrams(kinds, min(count, int(rate * seconds)), seed)
    # built before the processes start, so the real stream runs no longer than the attack needs
    pools = [attack_pool(kinds, seed * 1000 + k) for k in range(senders)] if kinds else []
    watchdog = {"WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))}
    cpu0 = os.times()
    decoder = Daemon("decode", work / "decoder.toml", work / "decoder.log",
                     env=watchdog).ready(START_S)
    gateway = None
    peak_kb = 0
    sent = 0
    exited_early = None
    try:
        gateway = Daemon("run", work / "gateway.toml", work / "gateway.log").ready(START_S)
        wait_for(lambda: max(decoder.status_numbers(r": frames (\d+)"), default=0) > 30,
                 START_S, "the real stream")
        kernel0, drops0 = udp_counters(), socket_drops(port)
        decoder_cpu0 = cpu_s(decoder.pid)
        if senders and kinds:
            sent, sent_bytes, attack_s, exited_early, peak_kb = line_rate_attack(
                decoder, port, pools, seconds)
        else:
            sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            began = time.monotonic()
            next_sample = began
            while (now := time.monotonic()) < began + seconds:
                due = min(len(attack), int((now - began) * rate))
                while sent < due:
                    try:
                        sender.sendto(attack[sent], ("127.0.0.1", port))
                    except OSError:
                        pass  # EMSGSIZE and the like: the attacker's loss
                    sent += 1
                if now >= next_sample:
                    if decoder.proc.poll() is not None:
                        exited_early = decoder.proc.returncode
                        break
                    peak_kb = max(peak_kb, decoder.memory_kb()[1])
                    next_sample = now + 0.1
                time.sleep(0.002)
            attack_s = time.monotonic() - began
            sender.close()
            sent_bytes = sum(len(d) for d in attack[:sent])
        kernel1, drops1 = udp_counters(), socket_drops(port)
        decoder_cpu_s = cpu_s(decoder.pid) - decoder_cpu0
        # what the attack left queued is read before the real stream's last second and END
        # (else the END, too, finds the queue full)
        drained_at = time.monotonic()
        while (time.monotonic() < drained_at + 30 and decoder.proc.poll() is None
               and (socket_queue_bytes(port) or 0) > 0):
            time.sleep(0.05)
        drain_s = time.monotonic() - drained_at
        time.sleep(0.5)  # a real second of stream after the attack before it ends
        if decoder.proc.poll() is None:
            peak_kb = max(peak_kb, decoder.memory_kb()[1])
        gateway.stop()
        gateway = None
        try:
            wait_for(lambda: real_file(check_outputs(out)) is not None, 20,
                     "the real stream's file")
        except TimeoutError:
            pass
        # kept aside as the decoder wrote it: the forged sessions closed after it may push
        # the session files over the quota, which prunes the oldest finished one, this one
        kept = keep_real_file(check_outputs(out), work)
        if decoder.proc.poll() is None:
            peak_kb = max(peak_kb, decoder.memory_kb()[1])
        step = slowest_step_s(decoder)
        internal = max(decoder.status_numbers(r"internal errors (\d+)"), default=0)
        refused = max(decoder.status_numbers(r"refused (\d+) unauthenticated"), default=0)
        pings = decoder.notify.times("WATCHDOG=1")
        status = decoder.stop(signal.SIGTERM, timeout=60) if exited_early is None \
            else exited_early
    finally:
        for d in (gateway, decoder):
            if d is not None:
                d.close()
    cpu1 = os.times()
    gaps = [b - a for a, b in zip(pings, pings[1:], strict=False)]
    outputs = check_outputs(out)
    real = real_file(outputs) or kept
    rmse_cm = (flood.decoded_rmse_cm(Path(real["path"]), 0, real["first_frame"])[0]
               if real else float("nan"))
    written = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) if out.exists() else 0
    name = ("baseline" if not kinds else "+".join(kinds) if len(kinds) < 3 else "all classes")
    kernel = {k: kernel1[k] - kernel0[k] for k in ("InDatagrams", "InErrors", "RcvbufErrors")}
    return {"class": name, "sent": sent, "rate": sent / attack_s if attack_s
            else 0.0, "seconds": attack_s, "sent_bytes": sent_bytes,
            "mb_per_s": sent_bytes / attack_s / 1e6 if attack_s else 0.0, "senders": senders,
            "decoder_cpu_s": decoder_cpu_s, "drain_s": drain_s,
            "socket_drops": (drops1 - drops0 if drops0 is not None and drops1 is not None
                             else None), "kernel": kernel, "refused": refused,
            "exit_status": status, "exited_early": exited_early,
            "internal_errors": internal, "peak_rss_mb": peak_kb / 1024,
            "slowest_step_s": step, "watchdog_max_gap_s": max(gaps, default=float("nan")),
            "watchdog_missed": any(g > WATCHDOG_S for g in gaps) or len(pings) < 2,
            "bytes_written": written, "quota_mb": quota_mb,
            "within_quota": written <= quota_mb * 1e6, "files": len(outputs["files"]),
            "corrupt": len(outputs["corrupt"]), "real_frames": real["frames"] if real else 0,
            "real_rmse_cm": rmse_cm, "real_counters": real["counters"] if real else None,
            "real_path": real["path"] if real else None,
            "real_first_frame": real["first_frame"] if real else 0,
            "children_cpu_s": (cpu1.children_user + cpu1.children_system
                               - cpu0.children_user - cpu0.children_system)}


def real_file(outputs: dict) -> dict | None:
    """The real stream's session file among ``check_outputs``' files, ended by its END."""
    return next((f for f in outputs["files"] if f["stream_id"] == f"{REAL_STREAM_ID:08x}"
                 and f["closed"] == "end of stream"), None)


def keep_real_file(outputs: dict, work: Path) -> dict | None:
    """A copy of the real stream's file in ``work`` (its entry, pointing at the copy)."""
    real = real_file(outputs)
    if real is None:
        return None
    copy = work / "real-stream.bvh"
    try:
        copy.write_bytes(Path(real["path"]).read_bytes())
    except FileNotFoundError:
        return None  # pruned already
    return {**real, "path": str(copy)}


def line_rate_attack(decoder: Daemon, port: int, pools: list[list[bytes]],
                     seconds: float) -> tuple[int, int, float, int | None, int]:
    """A :func:`blast` process per pool against the decoder at once, its peak RSS sampled
    every 0.1 s meanwhile: ``(datagrams, bytes, seconds, exit status if it exited, peak kB)``."""
    import multiprocessing

    context = multiprocessing.get_context("fork")  # the pools go to the children as they are
    ready, start, results = context.Semaphore(0), context.Event(), context.Queue()
    senders = len(pools)
    procs = [context.Process(target=blast, args=(port, pool, seconds, ready, start, results),
                             daemon=True) for pool in pools]
    for p in procs:
        p.start()
    peak_kb, exited = 0, None
    gathered: list[tuple] = []
    try:
        for _ in procs:  # each has built its pool
            ready.acquire(timeout=START_S)
        start.set()
        end = time.monotonic() + seconds + START_S
        while len(gathered) < senders and time.monotonic() < end:
            if exited is None and decoder.proc.poll() is not None:
                exited = decoder.proc.returncode
            if exited is None:
                peak_kb = max(peak_kb, decoder.memory_kb()[1])
            try:
                gathered.append(results.get(timeout=0.1))
            except Exception:  # noqa: BLE001 - queue.Empty: the senders are still sending
                pass
    finally:
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
                p.join()
    sent = sum(g[0] for g in gathered)
    return (sent, sum(g[1] for g in gathered), max((g[3] for g in gathered), default=0.0),
            exited, peak_kb)


def hostile(work: Path, classes: tuple[str, ...], rate: float, seconds: float, count: int,
            seed: int = 0, baseline: bool = True, together: bool = False,
            authenticated: bool = False, quota_mb: float = QUOTA_MB, senders: int = 0,
            mixed: bool = False, receive_buffer_bytes: int | None = None) -> dict:
    """With ``authenticated`` both processes seal with one generated key, and the real
    stream's RMSE must equal the baseline's exactly (a baseline run is then needed).

    ``senders`` > 0: at line rate (see :func:`line_rate_attack`); the kernel then drops
    datagrams of the real stream too, so its RMSE is reported but not a goal.  ``mixed``:
    each class alone and then all of them together."""
    load0 = os.getloadavg()[0]
    reference = reference_rmse_cm()
    work = work.resolve()
    key_file = None
    if authenticated:
        work.mkdir(parents=True, exist_ok=True)
        key_file = str(work / "link.key")
        if not os.path.exists(key_file):
            auth.write_key_file(key_file, auth.generate_key())
    base_row = (one_run(work / "baseline", (), rate, seconds, 0, seed, key_file, quota_mb,
                        senders, receive_buffer_bytes) if baseline else None)
    groups = ([classes] if together else [(kind,) for kind in classes]
              + ([classes] if mixed and len(classes) > 1 else []))
    rows = [one_run(work / "-".join(g), g, rate, seconds, count, seed + i, key_file, quota_mb,
                    senders, receive_buffer_bytes) for i, g in enumerate(groups)]
    every = ([base_row] if base_row else []) + rows
    decoded = [r for r in every if r["real_path"]]
    # the stream frames every run decoded: the same frames, so the same error if nothing
    # the attack sent reached the real stream
    lo = max((r["real_first_frame"] for r in decoded), default=0)
    hi = min((r["real_first_frame"] + r["real_frames"] for r in decoded), default=0)
    for r in every:
        r["real_window"] = [lo, hi]
        r["real_rmse_window_cm"] = (
            flood.window_rmse_cm(r["real_path"], r["real_first_frame"], lo, hi)
            if r["real_path"] else float("nan"))
    base = base_row["real_rmse_window_cm"] if base_row else reference
    for r in every:
        if authenticated:
            r["rmse_within"] = bool(base_row is not None and r["real_rmse_window_cm"] == base)
        else:
            r["rmse_within"] = bool(abs(r["real_rmse_window_cm"] - base)
                                    <= RMSE_TOLERANCE * base + 1e-9)
        r["survived"] = bool(r["exited_early"] is None and r["exit_status"] == 0
                             and r["internal_errors"] == 0 and r["real_frames"] > 0
                             and r["corrupt"] == 0)
        r["met"] = bool(r["survived"] and r["peak_rss_mb"] <= RSS_LIMIT_MB
                        and r["slowest_step_s"] <= STEP_LIMIT_S and not r["watchdog_missed"]
                        and r["within_quota"] and (senders or r["rmse_within"]))
    return {"baseline": base_row, "reference_rmse_cm": reference, "classes": rows,
            "authenticated": authenticated, "all_met": all(r["met"] for r in rows),
            "line_rate": senders > 0, "senders": senders,
            "receive_buffer_bytes": receive_buffer_bytes,
            "goals": {"rss_mb": RSS_LIMIT_MB, "step_s": STEP_LIMIT_S,
                      "rmse_tolerance": 0.0 if authenticated else RMSE_TOLERANCE,
                      "watchdog_s": WATCHDOG_S, "quota_mb": quota_mb},
            "load_average": [load0, os.getloadavg()[0]],
            "machine": f"{platform.machine()} {os.cpu_count()} cpu, "
                       f"Python {platform.python_version()}"}


def table(result: dict) -> list[tuple]:
    rows = []
    for r in ([result["baseline"]] if result["baseline"] else []) + result["classes"]:
        rows.append((r["class"], r["sent"], r["rate"], "yes" if r["survived"] else "NO",
                     r["peak_rss_mb"], r["slowest_step_s"], r["watchdog_max_gap_s"],
                     r["bytes_written"], "yes" if r["within_quota"] else "NO",
                     r["real_rmse_window_cm"], "met" if r["met"] else "MISSED"))
    return rows


def print_table(result: dict) -> None:
    print(f"{'class':<16}{'sent':>7}{'per s':>7}{'survived':>10}{'RSS MB':>8}{'step s':>8}"
          f"{'wd gap s':>9}{'written':>10}{'quota':>7}{'RMSE cm':>13}  verdict")
    for name, sent, rate, alive, rss, step, gap, written, quota, rmse_cm, verdict \
            in table(result):
        print(f"{name:<16}{sent:>7}{rate:>7.0f}{alive:>10}{rss:>8.0f}{step:>8.3f}{gap:>9.2f}"
              f"{written:>10}{quota:>7}{rmse_cm:>13.6g}  {verdict}")
    load = result["load_average"]
    lo, hi = (result["baseline"] or result["classes"][0])["real_window"]
    within = ("exactly" if result["authenticated"]
              else f"within {RMSE_TOLERANCE:.0%} of")
    print(f"goals: RSS <= {RSS_LIMIT_MB:.0f} MB, step <= {STEP_LIMIT_S} s, watchdog ping gap "
          f"<= {WATCHDOG_S} s, written <= {result['goals']['quota_mb']:g} MB, RMSE (stream "
          f"frames {lo}-{hi}) {within} the baseline's; "
          f"{'with' if result['authenticated'] else 'without'} [auth]; load "
          f"{load[0]:.2f} -> {load[1]:.2f}; lossless RMSE {result['reference_rmse_cm']:.3g} cm; "
          f"{result['machine']}")


def line_rate_table(result: dict) -> list[tuple]:
    rows = []
    for r in ([result["baseline"]] if result["baseline"] else []) + result["classes"]:
        sent = r["sent"] or 0
        drops = r["socket_drops"]
        rows.append((r["class"], sent, r["rate"], r["mb_per_s"], r["decoder_cpu_s"],
                     float("nan") if drops is None or not sent else 100.0 * drops / sent,
                     r["kernel"]["RcvbufErrors"], r["refused"],
                     "yes" if r["survived"] else "NO", r["peak_rss_mb"], r["slowest_step_s"],
                     r["watchdog_max_gap_s"], r["real_rmse_cm"],
                     "met" if r["met"] else "MISSED"))
    return rows


def print_line_rate_table(result: dict) -> None:
    print(f"{'class':<16}{'sent':>9}{'per s':>8}{'MB/s':>7}{'dec CPU':>8}{'drop %':>7}"
          f"{'RcvbufErr':>10}{'refused':>9}{'survived':>9}{'RSS MB':>7}{'step s':>7}"
          f"{'wd gap':>7}{'RMSE cm':>10}  verdict")
    for (name, sent, rate, mb, cpu, drop, rcvbuf, refused, alive, rss, step, gap, rmse_cm,
         verdict) in line_rate_table(result):
        print(f"{name:<16}{sent:>9}{rate:>8.0f}{mb:>7.1f}{cpu:>8.2f}{drop:>7.1f}{rcvbuf:>10}"
              f"{refused:>9}{alive:>9}{rss:>7.0f}{step:>7.3f}{gap:>7.2f}{rmse_cm:>10.4g}  "
              f"{verdict}")
    load = result["load_average"]
    print(f"line rate: {result['senders']} sender processes (nice {SENDER_NICE}) each as fast "
          f"as it can; dec CPU = the decoder's CPU seconds during the attack; drop % = "
          f"the decoder socket's kernel drops (/proc/net/udp, the real stream's included) per "
          f"attack datagram sent (RcvbufErr: "
          f"/proc/net/snmp, every socket); goals: RSS <= {RSS_LIMIT_MB:.0f} MB, step <= "
          f"{STEP_LIMIT_S} s, watchdog ping gap <= {WATCHDOG_S} s, written <= "
          f"{result['goals']['quota_mb']:g} MB (the RMSE of the real stream's file ended by "
          f"its END, whose datagrams the kernel drops too, is reported); "
          f"{'with' if result['authenticated'] else 'without'} [auth]; load {load[0]:.2f} -> "
          f"{load[1]:.2f}; children CPU "
          f"{sum(r['children_cpu_s'] for r in result['classes']):.1f} s; {result['machine']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--classes", nargs="+", choices=fuzz_decoder.CLASSES,
                    default=list(fuzz_decoder.CLASSES))
    ap.add_argument("--rate", type=float, default=2000.0, help="attack datagrams per second")
    ap.add_argument("--seconds", type=float, default=5.0, help="attack length per class")
    ap.add_argument("--count", type=int, default=100_000, help="attack datagrams at most")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-baseline", action="store_true",
                    help="compare with the in-process lossless RMSE instead of a baseline run")
    ap.add_argument("--together", action="store_true", help="all classes in one run")
    ap.add_argument("--auth", action="store_true",
                    help="both processes with [auth] (a generated key); RMSE must be exact")
    ap.add_argument("--quota-mb", type=float, default=QUOTA_MB,
                    help="the decoder's [sessions] quota_mb")
    ap.add_argument("--line-rate", action="store_true",
                    help="as fast as --senders processes can send, each class and then all "
                         "of them together, for --seconds each")
    ap.add_argument("--senders", type=int, default=LINE_SENDERS,
                    help="sender processes at line rate")
    ap.add_argument("--receive-buffer-bytes", type=int,
                    help="the decoder's [network] receive_buffer_bytes (SO_RCVBUF)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", default="out")
    args = ap.parse_args(argv)
    if args.line_rate and not 1 <= args.senders <= 16:
        ap.error("--senders must be 1..16")
    if args.auth and args.no_baseline:
        ap.error("--auth compares with a baseline run: drop --no-baseline")
    out = Path(args.out)
    name = ("hostile-line-rate" if args.line_rate else "hostile") + ("-auth" if args.auth
                                                                     else "")
    result = hostile(out / name, tuple(args.classes), args.rate, args.seconds, args.count,
                     args.seed, baseline=not args.no_baseline, together=args.together,
                     authenticated=args.auth, quota_mb=args.quota_mb,
                     senders=args.senders if args.line_rate else 0,
                     mixed=args.line_rate and not args.together,
                     receive_buffer_bytes=args.receive_buffer_bytes)
    result["command"] = " ".join(["python -m tools.hostile", *(argv or sys.argv[1:])])
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    if args.json:
        print(json.dumps(result, indent=1))
    elif args.line_rate:
        print_line_rate_table(result)
    else:
        print_table(result)
    return 0 if result["all_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
