"""Cold start and footprint of the gateway service: ``mocap-gateway run`` on a replayed clip.

Each run starts the service as the board would (a fresh interpreter, a notify socket playing
systemd's part, UDP to a loopback sink) and measures: seconds from spawn to ``READY=1``, the
resident set at READY and its peak, the CPU seconds start-up took, and the share of one core a
30 fps stream then costs in steady state (CPU seconds over wall seconds of a window that starts
``--settle`` s after READY).  Configurations: ``lean`` (replay source, no [clips] and no
[gait]) and ``full`` (the same with clips and gait watching on).

    python -m tools.bench_cold_start            # best of 5, 10 s windows
    python -m tools.bench_cold_start --json out.json --runs 3 --window 5

The box is shared: the load average before and after is printed with the table.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from gateway.daemon.notify_listener import NotifyListener
from gateway.testing.harness import gateway_toml, replay_source

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT / "firmware-config" / "clips" / "cmu_60_01_short.bvh"
WALKS = {"12": ROOT / "tests" / "fixtures" / "12_03.bvh",
         "02": ROOT / "tests" / "fixtures" / "02_02_daz.bvh"}
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
CONFIGS = ("lean", "full")


class Sink:
    """A loopback UDP socket that drains and counts the gateway's datagrams."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.datagrams = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                self.sock.recv(65536)
                self.datagrams += 1
            except (TimeoutError, OSError):
                continue

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


def enrol_gallery(directory: Path) -> None:
    """Two walkers enrolled from the fixtures' CMU walks (what ``gait enroll`` writes)."""
    from gateway.formats import read_bvh
    from gateway.gait.gallery import Gallery
    from gateway.gait.match import motion_template

    for subject, path in WALKS.items():
        Gallery(directory).enroll(subject, [motion_template(read_bvh(path), 106, subject,
                                                            path.stem)])


def gateway_config(kind: str, port: int, work: Path) -> str:
    """The measured gateway: the demo clip replayed to ``port`` with the services' defaults;
    ``full`` adds the clip store and the gait matcher."""
    extra = "" if kind != "full" else f"""
[clips]
enabled = true
directory = "{work / 'clips'}"
[gait]
enabled = true
gallery = "{work / 'gallery'}"
"""
    return gateway_toml(port, source=replay_source(None, fps=30.0, reconnect_min_s=None,
                                                   path=CLIP),
                        header_interval_s=None, status_interval_s=None, extra=extra)


def command() -> list[str]:
    script = Path(sys.executable).with_name("mocap-gateway")
    return [str(script)] if script.exists() else [sys.executable, "-m", "gateway"]


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process (its threads included)."""
    with open(f"/proc/{pid}/stat") as handle:
        fields = handle.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def memory_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM: the peak resident set) in MB (10^6 bytes)."""
    values = {}
    with open(f"/proc/{pid}/status") as handle:
        for line in handle:
            name, _, value = line.partition(":")
            if name in ("VmRSS", "VmHWM"):
                values[name] = int(value.split()[0]) * 1024 / 1e6
    return values["VmRSS"], values["VmHWM"]


def one_run(kind: str, work: Path, settle: float, window: float,
            ready_timeout: float = 30.0) -> dict:
    sink = Sink()
    config = work / f"{kind}.toml"
    config.write_text(gateway_config(kind, sink.port, work))
    notify_path = Path(tempfile.mkdtemp(prefix="bcs", dir="/tmp")) / "notify.sock"
    notify = NotifyListener(notify_path)
    env = {k: v for k, v in os.environ.items()
           if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "LISTEN_FDS", "LISTEN_PID")}
    env.update(NOTIFY_SOCKET=str(notify_path), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    log = open(work / f"{kind}.log", "ab")
    started = time.monotonic()
    proc = subprocess.Popen([*command(), "run", "--config", str(config)], env=env,
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        while not notify.times("READY=1"):
            if proc.poll() is not None or time.monotonic() - started > ready_timeout:
                raise RuntimeError(f"no READY=1 from the {kind} gateway: "
                                   f"{(work / f'{kind}.log').read_text()[-600:]}")
            time.sleep(0.002)
        ready_s = notify.times("READY=1")[0] - started
        rss_ready, _ = memory_mb(proc.pid)
        cpu_ready = cpu_seconds(proc.pid)
        time.sleep(settle)
        cpu0, wall0, sent0 = cpu_seconds(proc.pid), time.monotonic(), sink.datagrams
        time.sleep(window)
        cpu1, wall1, sent1 = cpu_seconds(proc.pid), time.monotonic(), sink.datagrams
        rss_end, rss_peak = memory_mb(proc.pid)
        total_wall = wall1 - started
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        notify.close()
        notify_path.unlink(missing_ok=True)
        notify_path.parent.rmdir()
        sink.close()
    return {"ready_s": ready_s, "rss_ready_mb": rss_ready, "rss_end_mb": rss_end,
            "rss_peak_mb": rss_peak, "startup_cpu_s": cpu_ready,
            "steady_cpu_s": cpu1 - cpu0, "steady_wall_s": wall1 - wall0,
            "steady_core_share": (cpu1 - cpu0) / (wall1 - wall0),
            "overall_core_share": cpu1 / (total_wall or 1.0),
            "datagrams_per_s": (sent1 - sent0) / (wall1 - wall0)}


def summarise(runs: list[dict]) -> dict:
    best = min(runs, key=lambda r: r["ready_s"])
    return {
        "runs": len(runs),
        "ready_s_best": best["ready_s"],
        "ready_s_median": statistics.median(r["ready_s"] for r in runs),
        "rss_ready_mb_max": max(r["rss_ready_mb"] for r in runs),
        "rss_peak_mb_max": max(r["rss_peak_mb"] for r in runs),
        "startup_cpu_s_best": min(r["startup_cpu_s"] for r in runs),
        "steady_core_share_best": min(r["steady_core_share"] for r in runs),
        "steady_core_share_median": statistics.median(r["steady_core_share"] for r in runs),
        "overall_core_share_median": statistics.median(r["overall_core_share"] for r in runs),
        "datagrams_per_s": statistics.median(r["datagrams_per_s"] for r in runs),
        "cpu_s_total": sum(r["startup_cpu_s"] + r["steady_cpu_s"] for r in runs),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="runs per configuration (best of)")
    ap.add_argument("--window", type=float, default=10.0,
                    help="steady-state window, seconds of streaming")
    ap.add_argument("--settle", type=float, default=2.0,
                    help="seconds after READY before the window opens")
    ap.add_argument("--configs", nargs="+", choices=CONFIGS, default=list(CONFIGS))
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    load_before = os.getloadavg()
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="bench-cold-") as tmp:
        work = Path(tmp)
        if "full" in args.configs:
            enrol_gallery(work / "gallery")
        for kind in args.configs:
            runs = [one_run(kind, work, args.settle, args.window) for _ in range(args.runs)]
            results[kind] = {"summary": summarise(runs), "runs": runs}
    load_after = os.getloadavg()
    print(f"mocap-gateway run, replay at 30 fps; best of {args.runs} runs, "
          f"{args.window:g} s windows {args.settle:g} s after READY")
    header = (f"{'config':<6} {'READY s':>8} {'median':>7} {'RSS MB':>7} {'peak MB':>8} "
              f"{'start CPU s':>11} {'steady core':>11} {'median':>7} {'dgram/s':>8}")
    print(header)
    print("-" * len(header))
    for kind, result in results.items():
        s = result["summary"]
        print(f"{kind:<6} {s['ready_s_best']:>8.3f} {s['ready_s_median']:>7.3f} "
              f"{s['rss_ready_mb_max']:>7.1f} {s['rss_peak_mb_max']:>8.1f} "
              f"{s['startup_cpu_s_best']:>11.2f} {100 * s['steady_core_share_best']:>10.1f}% "
              f"{100 * s['steady_core_share_median']:>6.1f}% {s['datagrams_per_s']:>8.1f}")
    print(f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f}; "
          f"CPU s measured {sum(r['summary']['cpu_s_total'] for r in results.values()):.1f}")
    if args.json:
        args.json.write_text(json.dumps({
            "runs": args.runs, "window_s": args.window, "settle_s": args.settle,
            "load_average_before": load_before, "load_average_after": load_after,
            "configs": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
