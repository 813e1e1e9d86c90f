"""Fleet mode's costs: the decoder service on 1 and 2 worker processes, and [mqtt]'s share.

``--workers``: pre-encodes ``--streams`` streams of the bundled clip (30 fps, looped to
``--seconds``, DATA datagrams dropped by a Gilbert trace at ``--loss``), sends them from one UDP
socket per stream to a ``mocap-gateway decode`` process at ``--speed`` times real time, waits
for every session to close, and reads each process's CPU seconds (``/proc/PID/stat``) just
before stopping it.  W > 1 workers run each way of ``--steering``: ``steered`` (the decoder
binds a SO_REUSEPORT group, one socket per worker) and ``dispatched`` (one socket passed as
socket activation passes it, read by the service process), and as a reference ``separate``:
W independent one-process decoders on W ports, stream k sent to k % W's (no sharing at all,
only the two cores' contention).  The table gives the service process's CPU and each
worker's, and the speed-up over one process two ways: by total CPU (``W·cpu₁ / cpu_W``, what
W free cores would give) and by the busiest worker (``cpu₁ / max worker``).

``--mqtt``: a gateway process replaying the clip for ``--seconds`` with and without ``[mqtt]``
at its default rates against a local mosquitto, and the decoder the same; CPU seconds of each.

    .venv/bin/python -m tools.bench_fleet --workers 1 2 [--loss 0.3 0.6]
        [--steering steered dispatched separate] [--method v3] [--mqtt] [--json]

``--method``: the streams' wire format (default: the default method, ``DEFAULT_METHOD``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from gateway.formats import read_bvh
from gateway.skeleton.model import Motion
from gateway.skeleton.resample import resample
from gateway.stream.channel import loss_trace
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import COMPACT_METHODS, DEFAULT_METHOD, StreamParams
from gateway.stream.relay import is_data
from gateway.testing.harness import ROOT, Notify, gateway_toml, replay_source, wait_for

CLIP = ROOT / "firmware-config" / "clips" / "cmu_60_01_short.bvh"
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """utime + stime of one process, seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def children(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def per_frame_datagrams(motion: Motion, stream_id: int, loss: float, seed: int,
                        method: str = DEFAULT_METHOD) -> list[list[bytes]]:
    """The stream's datagrams grouped by the frame that produced them, after loss."""
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(method=method), stream_id,
                            seed=seed)
    groups = [encoder.push(row) for row in motion.channels] + [encoder.flush()]
    total = sum(map(len, groups))
    trace = loss_trace("gilbert", total, loss, 12.0, seed) if loss > 0 else None
    out, k = [], 0
    for group in groups:
        kept = []
        for d in group:
            if trace is not None and is_data(d):
                k += 1
                if trace[k - 1]:
                    continue
            kept.append(d)
        out.append(kept)
    return out


def decoder_config(directory: Path, port: int, workers: int, streams: int, extra: str = ""):
    path = directory / "decoder.toml"
    path.write_text(f"""
[network]
listen = "127.0.0.1:{port}"
workers = {workers}
receive_buffer_bytes = 8388608
[sessions]
output_dir = "{directory / 'decoded'}"
idle_timeout_s = 2.0
max_streams = {max(streams, 1)}
[log]
status_interval_s = 0.5
{extra}
""")
    return path


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: socket activation as systemd does it: the passed socket becomes fd 3, LISTEN_PID the
#: exec'd process
ACTIVATE = ("import os, sys; fd = int(sys.argv[1]); os.dup2(fd, 3); os.close(fd); "
            "os.environ['LISTEN_PID'] = str(os.getpid()); "
            "os.execv(sys.executable, [sys.executable] + sys.argv[2:])")


def run_workers(motion: Motion, streams: int, loss: float, workers: int, speed: float,
                steering: str = "steered", method: str = DEFAULT_METHOD) -> dict:
    feeds = [per_frame_datagrams(motion, 5000 + s, loss, s, method) for s in range(streams)]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # "separate": W single-process decoders, each its own port, stream k sent to k % W's
        # (what steering gives each worker, with nothing at all shared)
        count = workers if steering == "separate" and workers > 1 else 1
        decoders, ports, notifies, outs = [], [], [], []
        for n in range(count):
            home = tmp / f"decoder{n}"
            home.mkdir()
            notify = Notify(home, "decoder")
            env = {**os.environ, "NOTIFY_SOCKET": str(notify.path), "PYTHONUNBUFFERED": "1"}
            log = open(home / "decoder.log", "wb")
            command = [sys.executable, "-m", "gateway", "decode", "--config"]
            processes = 1 if count > 1 else workers
            if steering == "dispatched" and workers > 1:
                passed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                passed.bind(("127.0.0.1", 0))
                port = passed.getsockname()[1]
                config = decoder_config(home, port, processes, streams)
                decoder = subprocess.Popen([sys.executable, "-c", ACTIVATE,
                                            str(passed.fileno()), *command[1:], str(config)],
                                           env={**env, "LISTEN_FDS": "1"}, cwd=ROOT, stdout=log,
                                           stderr=subprocess.STDOUT, pass_fds=(passed.fileno(),))
                passed.close()
            else:
                port = free_port()
                config = decoder_config(home, port, processes, streams)
                decoder = subprocess.Popen([*command, str(config)], env=env, cwd=ROOT,
                                           stdout=log, stderr=subprocess.STDOUT)
            decoders.append(decoder)
            ports.append(port)
            notifies.append(notify)
            outs.append(home / "decoded")
        senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in feeds]
        try:
            wait_for(lambda: all(any(s.startswith("READY=1") for s in n.lines())
                                 for n in notifies), 30, "the decoders' READY=1")
            time.sleep(0.5)
            pids = [d.pid for d in decoders] + [c for d in decoders for c in children(d.pid)]
            before = {p: cpu_s(p) for p in pids}
            period = 1.0 / (motion.fps * speed)
            began = time.monotonic()
            for k in range(max(map(len, feeds))):
                for s, (sock, feed) in enumerate(zip(senders, feeds, strict=True)):
                    for d in feed[k] if k < len(feed) else ():
                        sock.sendto(d, ("127.0.0.1", ports[s % count]))
                due = began + (k + 1) * period
                if due > time.monotonic():
                    time.sleep(due - time.monotonic())
            wait_for(lambda: sum(len(list(out.glob("stream-*.json"))) for out in outs)
                     >= streams, 120, "every session closed")
            cpu = {p: cpu_s(p) - before[p] for p in pids}
        finally:
            for decoder in decoders:
                decoder.terminate()
                decoder.wait(30)
            for s in senders:
                s.close()
            for notify in notifies:
                notify.close()
        summaries = [json.loads(p.read_text()) for out in outs for p in out.glob("stream-*.json")]
    frames = sum(s["frames"] for s in summaries)
    expected = motion.frames * streams
    total = sum(cpu.values())
    us = total / max(frames, 1) * 1e6
    row = {"method": method, "workers": workers, "steering": steering if workers > 1 else "",
           "streams": streams, "loss": loss, "speed": speed,
           "frames_expected": expected, "frames_decoded": frames, "cpu_s": round(total, 3),
           "us_per_frame": round(us, 1),
           "streams_30fps_per_core": round(1e6 / (us * 30.0), 1) if us else None}
    if count > 1:
        row["dispatcher_cpu_s"] = 0.0
        row["worker_cpu_s"] = [round(cpu[d.pid], 3) for d in decoders]
    elif workers > 1:
        row["dispatcher_cpu_s"] = round(cpu[decoders[0].pid], 3)
        row["worker_cpu_s"] = [round(cpu[p], 3) for p in pids[1:]]
    return row


def run_mqtt(seconds: float) -> list[dict]:
    """CPU seconds of a gateway and a decoder process for ``seconds`` of the clip, with and
    without [mqtt] (defaults) against a local mosquitto."""
    mosquitto = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    if not Path(mosquitto).exists():
        raise SystemExit("--mqtt needs mosquitto (apt-get install mosquitto)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        broker_port = free_port(socket.SOCK_STREAM)
        (tmp / "m.conf").write_text(f"listener {broker_port} 127.0.0.1\nallow_anonymous true\n"
                                    "persistence false\n")
        broker = subprocess.Popen([mosquitto, "-c", str(tmp / "m.conf")],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            time.sleep(0.5)
            for mqtt in (False, True):
                section = (f'[mqtt]\nenabled = true\nurl = "mqtt://127.0.0.1:{broker_port}"\n'
                           if mqtt else "")
                port = free_port()
                dconfig = decoder_config(tmp, port, 1, 1, section)
                gconfig = tmp / "gateway.toml"
                gconfig.write_text(gateway_toml(
                    port, source=replay_source(None, fps=30.0, reconnect_min_s=None, path=CLIP),
                    header_interval_s=None, status_interval_s=None, extra=section))
                procs = {name: subprocess.Popen(
                    [sys.executable, "-m", "gateway", cmd, "--config", str(cfg)], cwd=ROOT,
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    for name, cmd, cfg in (("decoder", "decode", dconfig),
                                           ("gateway", "run", gconfig))}
                time.sleep(5.0)  # start-up (imports, the clip's resampling) is not measured
                before = {n: cpu_s(p.pid) for n, p in procs.items()}
                time.sleep(seconds)
                after = {n: cpu_s(p.pid) for n, p in procs.items()}
                for p in procs.values():
                    p.terminate()
                    p.wait(30)
                for name in procs:
                    rows.append({"daemon": name, "mqtt": mqtt, "seconds": seconds,
                                 "cpu_s": round(after[name] - before[name], 3)})
        finally:
            broker.terminate()
            broker.wait(10)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--streams", type=int, default=8)
    parser.add_argument("--loss", type=float, nargs="+", default=[0.3, 0.6])
    parser.add_argument("--steering", nargs="+", choices=("steered", "dispatched", "separate"),
                        default=["steered", "dispatched", "separate"],
                        help="how W > 1 workers get their datagrams; separate: W independent "
                             "one-process decoders on W ports, the reference (default: all)")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--speed", type=float, default=2.0,
                        help="sending rate over real time (default 2)")
    parser.add_argument("--method", choices=COMPACT_METHODS, default=DEFAULT_METHOD,
                        help=f"the streams' wire format (default {DEFAULT_METHOD})")
    parser.add_argument("--mqtt", action="store_true")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    args = parser.parse_args()
    clip = resample(read_bvh(CLIP), 30.0)
    laps = int(args.seconds * 30 / clip.frames) + 1
    motion = Motion(clip.skeleton, np.concatenate([clip.channels] * laps), clip.frame_time,
                    clip.unit_cm)
    report = {"method": args.method, "load_before": round(os.getloadavg()[0], 2),
              "workers": [], "mqtt": []}
    for loss in args.loss:
        for w in args.workers:
            for steering in args.steering if w > 1 else ["steered"]:
                report["workers"].append(run_workers(motion, args.streams, loss, w, args.speed,
                                                     steering, args.method))
    if args.mqtt:
        report["mqtt"] = run_mqtt(args.seconds)
    report["load_after"] = round(os.getloadavg()[0], 2)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_fleet.json").write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{args.method} streams; load average {report['load_before']} → "
          f"{report['load_after']} (2 cores, shared)")
    one = {r["loss"]: r for r in report["workers"] if r["workers"] == 1}
    print(f"{'workers':>7} {'steering':>10} {'loss':>5} {'frames':>13} {'CPU s':>7} "
          f"{'µs/frame':>9} {'streams/core':>12} {'service':>10} {'workers CPU s':>16} "
          f"{'×(total)':>8} {'×(busiest)':>10}")
    for r in report["workers"]:
        base = one.get(r["loss"])
        total = busiest = ""
        if base and r["workers"] > 1:
            total = f"{r['workers'] * base['cpu_s'] / r['cpu_s']:.2f}"
            busiest = f"{base['cpu_s'] / max(r['worker_cpu_s']):.2f}"
        print(f"{r['workers']:>7} {r['steering']:>10} {r['loss']:>5.2f} "
              f"{r['frames_decoded']:>6}/{r['frames_expected']:<6} {r['cpu_s']:>7.2f} "
              f"{r['us_per_frame']:>9.0f} {r['streams_30fps_per_core'] or 0:>12.1f} "
              f"{r.get('dispatcher_cpu_s', ''):>10} "
              f"{' '.join(map(str, r.get('worker_cpu_s', []))):>16} {total:>8} {busiest:>10}")
    for loss, base in one.items():
        for r in report["workers"]:
            if r["loss"] == loss and r["workers"] == 2:
                print(f"{loss:.0%} loss: {base['streams_30fps_per_core']} 30-fps streams per "
                      f"core on one worker; 2 workers {r['steering']} decode "
                      f"{base['cpu_s'] / max(r['worker_cpu_s']):.2f}× the streams of one "
                      f"(busiest worker; goal ≥ 1.8), {2 * base['cpu_s'] / r['cpu_s']:.2f}× "
                      f"by total CPU")
    for r in report["mqtt"]:
        print(f"{r['daemon']:>8} mqtt={'on ' if r['mqtt'] else 'off'} {r['seconds']:.0f} s: "
              f"{r['cpu_s']:.2f} CPU s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
