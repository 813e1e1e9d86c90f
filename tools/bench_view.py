"""The live view's cost to the decoder, measured on a real decoder process (``mocap-gateway
decode``) receiving 8 streams at 30 fps through a Gilbert loss process:

1. CPU per decoded frame (the decoder process's user + system time, all threads, from
   ``/proc/<pid>/stat``; the view's own thread, ``live-view``, from ``/proc/<pid>/task``)
   with ``[view]`` off, with it on and 2 WebSocket clients reading everything (the server's
   cost alone), and with 2 headless Chromium pages watching — the goal is ≤ 10 % more.  The
   runs alternate, off / on / off / on … ending with off, and each on run is compared with the
   mean of the off runs either side of it (the baseline drifts with the box's load): the
   table gives every pair's rise, the summary their median and range.  Chromium's software
   WebGL competes for the 2 cores: when the decoder is starved its socket drops datagrams (the
   table shows datagrams in/sent) and fewer datagrams cost less, so only runs with every
   datagram in compare like with like;
2. the view's cost in the decoder's own thread, timed call by call (``--parts hooks``): the
   same datagrams fed to an in-process decoder with ``[view]`` on, its ``datagram`` and
   ``frames`` hooks timed with the thread's CPU clock (less at the mercy of the box's load than
   the whole process's CPU; with the view thread's share from 1. it estimates the rise from
   its parts);
3. a browser that stops reading (a WebSocket client that never reads while asking for the
   largest recorded session again and again): the decoder's resident memory while it lasts
   and whether it is dropped — the goal is ≤ 8 MB and dropped;
4. page load to the first rendered skeleton (navigation start → the first frame drawn after
   the first pose), in Chromium on loopback, with the streams live — the goal is ≤ 1 s; the
   page's own marks (performance.now(), from navigation start) say where the time went: the
   module evaluated, the WebSocket open, the first skeleton message handled, the first pose
   received, the first frame drawn with it.  The first load has an empty cache, the others
   revalidate (304) and reuse the compiled script.

The box is shared: CPU seconds and the load average before and after are in the table; the
last lines say PASS or FAIL for each goal.

    .venv/bin/python tools/bench_view.py [--seconds 20] [--streams 8] [--repeats 3]
                                         [--viewers python,chromium]
                                         [--parts cpu,hooks,stalled,page] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from view_rig import CLIP, LiveRig, headless_browser, wait_for  # noqa: E402

from gateway.formats import read_bvh  # noqa: E402
from gateway.skeleton.resample import resample  # noqa: E402
from gateway.stream.encoder import StreamEncoder  # noqa: E402
from gateway.stream.params import StreamParams  # noqa: E402
from gateway.stream.relay import TraceLoss  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
PAGE = os.sysconf("SC_PAGE_SIZE")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def thread_cpu_seconds(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) of each of the process's threads, summed by thread name."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            head, rest = (task / "stat").read_text().rsplit(")", 1)
        except OSError:
            continue  # ended meanwhile
        fields = rest.split()
        name = head.split("(", 1)[1]
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / TICK
    return out


def rss_bytes(pid: int) -> int:
    return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE


def renice_tree(root: int, niceness: int = 19) -> int:
    """Lower the priority of ``root`` and all its descendants (the browsers: on 2 cores their
    software WebGL would otherwise starve the decoder, whose socket then drops datagrams, and
    that would be measured instead of the view's cost).  Returns how many were reniced."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    todo, done = [root], 0
    while todo:
        pid = todo.pop()
        try:
            os.setpriority(os.PRIO_PROCESS, pid, niceness)
            done += 1
        except OSError:
            pass
        todo.extend(children.get(pid, []))
    return done


def browsers_niced(drivers: list) -> None:
    for driver in drivers:
        renice_tree(driver.service.process.pid)


def encoded_streams(streams: int, seconds: float, fps: float = 30.0, first_id: int = 0xBE000000
                    ) -> list[list[list[bytes]]]:
    """Per stream, per frame: the datagrams the gateway would send (the clip looped)."""
    motion = resample(read_bvh(CLIP), fps)
    frames = int(seconds * fps)
    out = []
    for k in range(streams):
        encoder = StreamEncoder(motion.skeleton, fps, StreamParams(), first_id + k)
        per_frame = [encoder.push(motion.channels[(n + 7 * k) % motion.frames])
                     for n in range(frames)]
        per_frame[-1] = per_frame[-1] + encoder.flush()
        out.append(per_frame)
    return out


class Sender:
    """Sends the pre-encoded streams at their frame rate to the decoder, each through its own
    seeded Gilbert loss (the lossy relay, inline)."""

    def __init__(self, port: int, streams: list, loss: float, burst: float, fps: float = 30.0):
        self.port, self.streams, self.fps = port, streams, fps
        self.losses = [TraceLoss("gilbert", loss, burst, 11 + k) for k in range(len(streams))]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.done = threading.Event()

    def run(self) -> None:
        start = time.monotonic()
        for n in range(len(self.streams[0])):
            delay = start + n / self.fps - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for stream, loss in zip(self.streams, self.losses, strict=True):
                for datagram in stream[n]:
                    if not loss.drop():
                        self.sock.sendto(datagram, ("127.0.0.1", self.port))
        self.done.set()


def protocol_client(port: int, stop: threading.Event, counts: list, k: int) -> None:
    """A viewer without a browser: reads every message of the WebSocket (the server's cost
    alone, without Chromium's software WebGL competing for the 2 cores)."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{port}/ws", max_size=None) as ws:
        while not stop.is_set():
            try:
                message = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return  # the decoder stopped at the end of the run
            if isinstance(message, bytes):
                counts[k] += pose_records(message)


def pose_records(message: bytes) -> int:
    """How many poses a ``poses`` message holds (README "Protocol": 4-byte padded records)."""
    at = count = 0
    while at + 20 <= len(message) and message[at] == 1:
        joints, channels = struct.unpack_from("<H", message, at + 2)[0], \
            struct.unpack_from("<H", message, at + 16)[0]
        at += 20 + 4 * channels + joints + (-joints % 4)
        count += 1
    return count


def decode_run(streams: list, view: bool, browsers: int, loss: float, burst: float,
               work: Path, clients: str = "chromium") -> dict:
    """One run: CPU seconds of the decoder over the streams, frames it decoded."""
    with LiveRig(work, streams=0, view=view, idle_timeout_s=1.0) as rig:
        drivers = []
        stop, counts = threading.Event(), [0] * browsers
        try:
            for b in range(browsers if clients == "python" else 0):
                threading.Thread(target=protocol_client, args=(rig.view_port, stop, counts, b),
                                 daemon=True).start()
            for b in range(browsers if clients == "chromium" else 0):
                driver = headless_browser(work / f"profile{b}")
                drivers.append(driver)
                driver.get(rig.url)
            if drivers:
                wait_for(lambda: all(d.execute_script(
                    "return document.getElementById('connection').dataset.state") == "open"
                    for d in drivers), 20, "the pages connected")
                browsers_niced(drivers)
            load_before = os.getloadavg()[0]
            sender = Sender(rig.decoder_port, streams, loss, burst)
            threads0 = thread_cpu_seconds(rig.decoder.pid)
            cpu0 = cpu_seconds(rig.decoder.pid)
            began = time.monotonic()
            thread = threading.Thread(target=sender.run, daemon=True)
            thread.start()
            thread.join()
            wait_for(lambda: len(rig.summaries()) >= len(streams), 30, "every session closed")
            cpu = cpu_seconds(rig.decoder.pid) - cpu0
            threads1 = thread_cpu_seconds(rig.decoder.pid)
            wall = time.monotonic() - began
            poses = [d.execute_script("return window.liveview.poses") for d in drivers] or counts
        finally:
            stop.set()
            for driver in drivers:
                driver.quit()
        summaries = rig.summaries()
        frames = sum(s["frames"] for s in summaries)
        lost = sum(s["counters"].get("lost", 0) for s in summaries)
        datagrams = sum(s["counters"].get("datagrams", 0) for s in summaries)
        sent = sum(loss.total - loss.dropped for loss in sender.losses)
        view_s = threads1.get("live-view", 0.0) - threads0.get("live-view", 0.0)
        return {"view": view, "browsers": browsers, "clients": clients if browsers else "",
                "cpu_s": round(cpu, 3), "view_thread_cpu_s": round(view_s, 3),
                "view_thread_us_per_frame": round(1e6 * view_s / max(frames, 1), 1),
                "datagrams": datagrams, "datagrams_sent": sent,
                "cpu_us_per_datagram": round(1e6 * cpu / max(datagrams, 1), 1),
                "wall_s": round(wall, 2), "frames": frames,
                "cpu_us_per_frame": round(1e6 * cpu / max(frames, 1), 1),
                "keyframes_lost": lost, "poses_drawn_per_browser": poses,
                "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2)}


def hammer(port: int, name: str, seconds: float, read: bool) -> dict:
    """A WebSocket client asking for session ``name`` every 0.15 s for ``seconds``; one that
    reads everything (``read``), or one that never reads (a stalled browser, 4 KB receive
    buffer).  Returns how many it asked and when (if) the decoder dropped it."""
    client = socket.socket()
    if not read:
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    client.connect(("127.0.0.1", port))
    client.sendall(b"GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n"
                   b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                   b"Sec-WebSocket-Version: 13\r\n\r\n")
    client.recv(12)
    stop = threading.Event()
    if read:
        def drain() -> None:
            client.settimeout(0.2)
            while not stop.is_set():
                try:
                    if not client.recv(1 << 20):
                        return
                except TimeoutError:
                    continue
                except OSError:
                    return
        threading.Thread(target=drain, daemon=True).start()
    began, asked, dropped_after = time.monotonic(), 0, None
    while time.monotonic() - began < seconds:
        payload = json.dumps({"type": "play", "file": name, "id": asked}).encode()
        try:
            client.sendall(bytes([0x81, 0x80 | len(payload)]) + b"\0\0\0\0" + payload)
            asked += 1
        except OSError:
            dropped_after = round(time.monotonic() - began, 2)
            break
        time.sleep(0.15)
    stop.set()
    client.close()
    return {"asked": asked, "dropped_after_s": dropped_after}


def stalled_run(streams: list, loss: float, burst: float, work: Path, hold_s: float) -> dict:
    """The decoder's resident memory while 8 streams play and a client asks for the largest
    session again and again: first one that reads (the memory any viewer's requests cost),
    then one that never reads (what buffering for it costs, on top)."""
    with LiveRig(work, streams=0, view=True, idle_timeout_s=1.0) as rig:
        thread = threading.Thread(target=Sender(rig.decoder_port, streams, loss, burst).run,
                                  daemon=True)
        thread.start()
        thread.join()  # the sessions written: something big to ask for
        wait_for(lambda: len(rig.summaries()) >= len(streams), 30, "every session closed")
        biggest = max(rig.decoded.glob("stream-*.bvh"), key=lambda p: p.stat().st_size)
        live = threading.Thread(target=Sender(rig.decoder_port, encoded_streams(
            len(streams), 3 * hold_s + 12, first_id=0xBF000000), loss, burst).run, daemon=True)
        live.start()  # live streams meanwhile: poses for the clients too
        time.sleep(6.0)  # the new sessions joined and decoding
        pid = rig.decoder.pid
        peaks = {}
        for phase, read in (("reading", True), ("stalled", False)):
            base = rss_bytes(pid)
            outcome: dict = {}
            worker = threading.Thread(target=lambda r=read, o=outcome: o.update(hammer(
                rig.view_port, biggest.name, hold_s, r)), daemon=True)
            worker.start()
            peak = base
            while worker.is_alive():
                peak = max(peak, rss_bytes(pid))
                time.sleep(0.05)
            time.sleep(1.0)
            peaks[phase] = {"rss_base_mb": round(base / 1e6, 2),
                            "rss_peak_mb": round(peak / 1e6, 2),
                            "rss_rise_mb": round((peak - base) / 1e6, 2), **outcome}
        log = (work / "decoder.log").read_text()
    return {"session_bvh_bytes": biggest.stat().st_size if biggest.exists() else 0, **peaks,
            "stalled_cost_mb": round(peaks["stalled"]["rss_peak_mb"]
                                     - peaks["reading"]["rss_peak_mb"], 2),
            "decoder_log_errors": log.count(" ERROR ")}


def hooks_run(streams: list, loss: float, burst: float, work: Path) -> dict:
    """CPU (the thread's clock) of the view's hooks in the decoder's thread, per decoded frame,
    and of that thread's whole feed, the streams fed as fast as it takes them."""
    from gateway.config import parse_decoder_config
    from gateway.daemon.decoder import DecoderService
    from gateway.daemon.systemd import Notifier

    clock = time.thread_time_ns
    config = parse_decoder_config({"network": {"listen": "127.0.0.1:0"},
                                   "sessions": {"output_dir": str(work)},
                                   "view": {"enabled": True, "listen": "127.0.0.1:0"}})
    service = DecoderService(config, Notifier(""))
    spent = {"datagram": [0, 0], "frames": [0, 0], "timer": [0, 0]}

    def timed(name: str, hook):
        box = spent[name]

        def call(*args):
            began = clock()
            hook(*args)
            box[0] += clock() - began
            box[1] += 1
        return call

    outputs = service.outputs
    outputs.datagram = timed("datagram", outputs.datagram)
    outputs.frames = timed("frames", outputs.frames)
    timer = timed("timer", lambda *args: None)  # the timing's own cost, taken off below
    losses = [TraceLoss("gilbert", loss, burst, 11 + k) for k in range(len(streams))]
    try:
        start, began = time.monotonic(), clock()
        for n in range(len(streams[0])):
            now = start + n / 30.0
            for stream, drop in zip(streams, losses, strict=True):
                for datagram in stream[n]:
                    if not drop.drop():
                        service.feed(datagram, now=now, peer=("127.0.0.1", 5000))
                        timer(datagram)
            service.service_sessions(now)
        total = clock() - began - spent["timer"][0]
    finally:
        outputs.close()
        service.receiver.close()
    frames = sum(len(s) for s in streams)
    overhead = spent["timer"][0] / max(spent["timer"][1], 1)
    out = {"frames": frames, "thread_us_per_frame": round(total / frames / 1e3, 1)}
    for name in ("datagram", "frames"):
        ns, calls = spent[name]
        out[f"{name}_calls"] = calls
        out[f"{name}_us_per_frame"] = round((ns - calls * overhead) / frames / 1e3, 2)
    view = out["datagram_us_per_frame"] + out["frames_us_per_frame"]
    out["hooks_share"] = round(view / (out["thread_us_per_frame"] - view), 4)
    return out


PAGE_MARKS = ("moduleDoneAt", "socketOpenAt", "firstSkeletonAt", "firstPoseAt", "firstRenderAt")


def page_load_runs(streams: list, loss: float, burst: float, work: Path, runs: int) -> dict:
    with LiveRig(work, streams=0, view=True, idle_timeout_s=1.0) as rig:
        thread = threading.Thread(target=Sender(rig.decoder_port, streams, loss, burst).run,
                                  daemon=True)
        thread.start()
        time.sleep(4.0)  # streams joined and decoding
        times, marks = [], []
        load_before = os.getloadavg()[0]
        driver = headless_browser(work / "profile")
        try:
            for _ in range(runs):
                driver.get("about:blank")
                driver.get(rig.url)
                first = wait_for(lambda: driver.execute_script(
                    "return window.liveview && window.liveview.firstRenderAt"), 30,
                    "the first skeleton drawn")
                times.append(first / 1000.0)  # ms since navigation start
                seen = driver.execute_script(
                    "const l = window.liveview, n = performance.getEntriesByType('navigation')"
                    "[0]; return Object.assign({responseEnd: n.responseEnd}, l);")
                marks.append({k: round(seen[k] / 1000.0, 3) for k in ("responseEnd",)
                              + PAGE_MARKS if seen.get(k) is not None})
        finally:
            driver.quit()
    return {"runs": runs, "first_skeleton_s": [round(t, 3) for t in times],
            "median_s": round(statistics.median(times), 3), "max_s": round(max(times), 3),
            "cold_s": round(times[0], 3), "marks_s": marks,
            "median_marks_s": {k: round(statistics.median(m[k] for m in marks if k in m), 3)
                               for k in ("responseEnd",) + PAGE_MARKS
                               if any(k in m for m in marks)},
            "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--streams", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=20.0, help="streamed per CPU run")
    parser.add_argument("--repeats", type=int, default=3,
                        help="CPU runs with each kind of viewer, each between two view-off runs")
    parser.add_argument("--viewers", default="python,chromium",
                        help="the viewers of the view-on CPU runs: python, chromium")
    parser.add_argument("--loss", type=float, default=0.2)
    parser.add_argument("--burst", type=float, default=6.0)
    parser.add_argument("--parts", default="cpu,hooks,stalled,page",
                        help="which measurements: cpu, hooks, stalled, page (comma separated)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    parts = set(args.parts.split(","))
    if not parts <= {"cpu", "hooks", "stalled", "page"}:
        parser.error(f"--parts {args.parts!r}: choose from cpu, hooks, stalled, page")
    viewers = args.viewers.split(",")
    if not viewers or not set(viewers) <= {"python", "chromium"}:
        parser.error(f"--viewers {args.viewers!r}: choose from python, chromium")
    streams = encoded_streams(args.streams, args.seconds)
    result: dict = {"streams": args.streams, "seconds": args.seconds, "loss": args.loss,
                    "burst": args.burst, "cpu_runs": []}
    with tempfile.TemporaryDirectory(prefix="bench-view-") as tmp:
        tmp = Path(tmp)
        # off, on, off, on, …, off: every on run has an off run just before and after it
        plan = [kind for _ in range(args.repeats if "cpu" in parts else 0) for kind in viewers]
        for n, kind in enumerate(plan):
            result["cpu_runs"].append(decode_run(streams, False, 0, args.loss, args.burst,
                                                 tmp / f"cpu{n}off"))
            result["cpu_runs"].append(decode_run(streams, True, 2, args.loss, args.burst,
                                                 tmp / f"cpu{n}{kind}", kind))
        if plan:
            result["cpu_runs"].append(decode_run(streams, False, 0, args.loss, args.burst,
                                                 tmp / "cpulast"))
        if "hooks" in parts:
            load_before = os.getloadavg()[0]
            runs = [hooks_run(streams, args.loss, args.burst, tmp / f"hooks{k}")
                    for k in range(3)]
            result["hooks"] = {"runs": runs, "hooks_share_median": statistics.median(
                r["hooks_share"] for r in runs), "load_before": round(load_before, 2),
                "load_after": round(os.getloadavg()[0], 2)}
        if "stalled" in parts:
            result["stalled"] = stalled_run(streams, args.loss, args.burst, tmp / "stalled",
                                            hold_s=8.0)
        if "page" in parts:  # streams long enough to outlast 5 loads on a busy box
            try:
                result["page_load"] = page_load_runs(encoded_streams(args.streams, 150.0),
                                                     args.loss, args.burst, tmp / "page", 5)
            except AssertionError as exc:  # the other parts' figures are still reported
                result["page_load_error"] = str(exc)
    rises(result)
    result["goals"] = goals(result)
    if args.json:
        print(json.dumps(result))
        return 0
    print_table(args, result)
    return 0


def rises(result: dict) -> None:
    """Each on run's CPU per frame over the mean of the off runs either side of it; per kind
    of viewer the median and range of those, of the runs with every datagram in (a starved
    decoder's socket drops some, and fewer datagrams cost less, which would flatter the
    view), and the view thread's share."""
    runs = result["cpu_runs"]
    for k, run in enumerate(runs):
        if run["view"]:
            base = statistics.mean((runs[k - 1]["cpu_us_per_frame"],
                                    runs[k + 1]["cpu_us_per_frame"]))
            run["rise"] = round(run["cpu_us_per_frame"] / base - 1, 4)
            run["view_thread_share"] = round(run["view_thread_us_per_frame"] / base, 4)
    for kind in ("python", "chromium"):
        on = [r for r in runs if r["clients"] == kind]
        if not on:
            continue
        complete = [r for r in on if r["datagrams"] == r["datagrams_sent"]]
        judged = [r["rise"] for r in complete] or [r["rise"] for r in on]
        result[f"cpu_rise_{kind}"] = {
            "median": round(statistics.median(judged), 4), "min": min(judged),
            "max": max(judged), "runs": len(on), "complete_runs": len(complete),
            "view_thread_share_median": round(statistics.median(
                r["view_thread_share"] for r in on), 4)}


def goals(result: dict) -> dict:
    """Each goal measured: the figure, the bound and whether it holds (None: not measured)."""
    out = {}
    for kind in ("python", "chromium"):
        if f"cpu_rise_{kind}" in result:
            rise = result[f"cpu_rise_{kind}"]["median"]
            out[f"cpu_per_frame_rise_{kind}"] = {"value": rise, "bound": 0.10,
                                                 "pass": rise <= 0.10}
    if "stalled" in result:
        s = result["stalled"]
        out["stalled_client_mb"] = {"value": s["stalled_cost_mb"], "bound": 8.0,
                                    "pass": s["stalled_cost_mb"] <= 8.0
                                    and s["stalled"]["dropped_after_s"] is not None}
    if "page_load" in result:
        median = result["page_load"]["median_s"]
        out["first_skeleton_s"] = {"value": median, "bound": 1.0, "pass": median <= 1.0}
    return out


def print_table(args, result: dict) -> None:
    runs = result["cpu_runs"]
    print(f"{args.streams} streams × {args.seconds:g} s at 30 fps, Gilbert loss {args.loss:g} "
          f"burst {args.burst:g}; decoder process CPU (user+sys, all threads)")
    print(f"{'view':<6}{'viewers':<12}{'frames':>7}{'datagrams in/sent':>19}{'CPU s':>7}"
          f"{'µs/frame':>9}{'rise':>8}{'view thr':>9}{'poses':>11}{'load':>12}")
    for r in runs:
        viewers = f"2 {r['clients']}" if r["browsers"] else "–"
        poses = "/".join(str(p) for p in r["poses_drawn_per_browser"]) or "–"
        rise = f"{100 * r['rise']:+.1f}%" if "rise" in r else "–"
        thread = f"{r['view_thread_us_per_frame']:.1f}" if r["view"] else "–"
        print(f"{'on' if r['view'] else 'off':<6}{viewers:<12}{r['frames']:>7}"
              f"{r['datagrams']:>10}/{r['datagrams_sent']:<8}{r['cpu_s']:>7.2f}"
              f"{r['cpu_us_per_frame']:>9.1f}{rise:>8}{thread:>9}{poses:>11}"
              f"{r['load_before']:>6.1f}→{r['load_after']:<5.1f}")
    for kind in ("python", "chromium"):
        if f"cpu_rise_{kind}" not in result:
            continue
        c = result[f"cpu_rise_{kind}"]
        print(f"CPU per decoded frame, view + 2 {kind} viewers over the off runs beside: "
              f"median {100 * c['median']:+.1f} % (range {100 * c['min']:+.1f} … "
              f"{100 * c['max']:+.1f} %) of {c['complete_runs'] or c['runs']} runs "
              f"({c['complete_runs']}/{c['runs']} with every datagram in); the view thread "
              f"{100 * c['view_thread_share_median']:.1f} % (median); goal ≤ +10 %")
    if "hooks" in result:
        h = result["hooks"]
        for r in h["runs"]:
            print(f"decoder thread, in process: {r['thread_us_per_frame']} µs a frame, of it the "
                  f"view's hooks datagram {r['datagram_us_per_frame']} + frames "
                  f"{r['frames_us_per_frame']} µs ({100 * r['hooks_share']:.1f} % over the "
                  "rest)")
        print(f"view's hooks in the decoder thread: median {100 * h['hooks_share_median']:.1f} %"
              f" (load {h['load_before']:.1f}→{h['load_after']:.1f})")
        for kind in ("python", "chromium"):
            if f"cpu_rise_{kind}" in result:
                share = result[f"cpu_rise_{kind}"]["view_thread_share_median"]
                print(f"rise from its parts, 2 {kind} viewers: view thread "
                      f"{100 * share:.1f} % + hooks {100 * h['hooks_share_median']:.1f} % = "
                      f"{100 * (share + h['hooks_share_median']):+.1f} %")
    if "stalled" in result:
        s = result["stalled"]
        for phase in ("reading", "stalled"):
            p = s[phase]
            print(f"{phase} client: asked {p['asked']} plays of a {s['session_bvh_bytes']} B "
                  f"session; decoder RSS {p['rss_base_mb']} → peak {p['rss_peak_mb']} MB "
                  f"(+{p['rss_rise_mb']}); dropped after {p['dropped_after_s']} s")
        print(f"a stalled browser's cost over a reading one: {s['stalled_cost_mb']:+.2f} MB "
              "peak RSS (goal ≤ 8 MB, and dropped)")
    if "page_load" in result:
        p = result["page_load"]
        print(f"page load → first skeleton: median {p['median_s']} s, max {p['max_s']} s, "
              f"first (cold cache) {p['cold_s']} s over {p['runs']} loads (goal ≤ 1 s); "
              f"load {p['load_before']:.1f}→{p['load_after']:.1f}")
        names = {"responseEnd": "page received", "moduleDoneAt": "script run",
                 "socketOpenAt": "socket open", "firstSkeletonAt": "skeleton handled",
                 "firstPoseAt": "first pose", "firstRenderAt": "first drawn"}
        print("  median marks since navigation start: " + ", ".join(
            f"{names[k]} {v:.3f} s" for k, v in p["median_marks_s"].items()))
    if "page_load_error" in result:
        print(f"page load: not measured: {result['page_load_error']}")
    labels = {"cpu_per_frame_rise_python": ("CPU per decoded frame, 2 python viewers (median)",
                                            "{:+.1%}", "+{:.0%}"),
              "cpu_per_frame_rise_chromium": ("CPU per decoded frame, 2 Chromium pages (median)",
                                              "{:+.1%}", "+{:.0%}"),
              "stalled_client_mb": ("a stalled browser's memory", "{:+.2f} MB", "{:g} MB"),
              "first_skeleton_s": ("page load → first skeleton (median)", "{:.3f} s",
                                   "{:g} s")}
    for key, goal in result["goals"].items():
        label, value, bound = labels[key]
        print(f"GOAL {label}: {value.format(goal['value'])} (≤ {bound.format(goal['bound'])})"
              f" {'PASS' if goal['pass'] else 'FAIL'}")


if __name__ == "__main__":
    raise SystemExit(main())
