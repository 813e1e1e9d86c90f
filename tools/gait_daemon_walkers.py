"""The gateway daemon's own path on walkers in turn: a joined stream (five AMASS CMU walks and
a boxing clip, stands and turns between them) written as a BVH, replayed by ``mocap-gateway
run`` (replay source, ``[gait]`` on) against a gallery enrolled (``gait enroll``) from the
walkers' OTHER trials and calibrated (``gait calibrate``) on every trial but the streamed
ones; the match-event datagrams are received on loopback and laid against the stream's parts.

    .venv/bin/python -m tools.gait_daemon_walkers [--out out/gait_daemon] [--speed 4] [--json]

Prints one line per event and per performer; exits 1 unless each walker got exactly one
event of its own subject and the boxing clip, the stands and the turns none.
"""

from __future__ import annotations

import argparse
import csv
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from gateway.formats import read_motion, write_bvh
from gateway.gait.angles import motion_kinematics
from gateway.testing.walker_stream import attribute_flags, join_performers
from tools.report import data_absent, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]
DATA = shared_data_dir() / "amass-cmu"
STREAMED = {"35": "35_01", "39": "39_01", "07": "07_05", "91": "91_31", "136": "136_21"}
#: enrolled with all their trials: subjects who do not walk by
DISTRACTORS = ("02", "12", "15", "114", "120")
MAX_WALK_FRAMES = 360  # 12 s at 30 fps
MAX_EVENT_BYTES = 65536


def cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "gateway", *args], check=True,
                   stdout=subprocess.DEVNULL)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "gait_daemon")
    parser.add_argument("--speed", type=float, default=4.0, help="replay pacing factor")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    index = DATA / "walk" / "walk_index.csv"
    if not index.is_file():
        return data_absent(index)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with open(index, newline="", encoding="utf-8") as handle:
        rows = [r for r in csv.DictReader(handle) if r["path"].endswith("_poses.bvh")]
    clips = []
    for subject, trial in STREAMED.items():
        motion = read_motion(DATA / "walk" / next(r["path"] for r in rows if r["trial"] == trial))
        clips.append((motion.slice(0, MAX_WALK_FRAMES), "walk", subject, trial))
    clips.insert(2, (read_motion(DATA / "named" / "17_10_poses.bvh"), "clip", "17_10", "boxing"))
    stream = join_performers(clips, motion_kinematics(clips[0][0]).up,
                             np.random.default_rng(args.seed))
    write_bvh(stream.motion, out / "stream.bvh")

    gallery = out / "gallery"
    if not (gallery / "population.gait-model.json").is_file():
        for subject in (*STREAMED, *DISTRACTORS):
            trials = [str(DATA / "walk" / r["path"]) for r in rows
                      if r["subject"] == subject and r["trial"] != STREAMED.get(subject)]
            cli("gait", "enroll", "--gallery", str(gallery), "--subject", subject, *trials)
        with open(out / "background.csv", "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["subject", "trial", "path"])
            for r in rows:
                if r["trial"] not in STREAMED.values():
                    writer.writerow([r["subject"], r["trial"], str(DATA / "walk" / r["path"])])
        cli("gait", "calibrate", "--gallery", str(gallery), "--index", str(out / "background.csv"))

    events = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    events.bind(("127.0.0.1", 0))
    events.settimeout(0.2)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the stream's datagrams
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    (out / "gateway.toml").write_text(
        f'[source]\nkind = "replay"\nspeed = {args.speed}\n'
        f'[source.replay]\npath = "{out / "stream.bvh"}"\n'
        f'[network]\ndestination = "127.0.0.1:{sink.getsockname()[1]}"\n'
        f'[gait]\nenabled = true\ngallery = "{gallery}"\n'
        f'events_to = "127.0.0.1:{events.getsockname()[1]}"\n', encoding="utf-8")
    start = time.monotonic()
    # the gateway's journal goes to a file: reading a pipe only at the end could fill it
    with open(out / "gateway.log", "w", encoding="utf-8") as log:
        daemon = subprocess.Popen([sys.executable, "-m", "gateway", "run", "--config",
                                   str(out / "gateway.toml")], stderr=log)
        got = []
        limit = start + 10 * stream.motion.duration / args.speed + 120
        while time.monotonic() < limit:
            done = daemon.poll() is not None
            try:
                got.append(json.loads(events.recv(MAX_EVENT_BYTES)))
            except (TimeoutError, ValueError):
                if done:
                    break
            try:
                while True:
                    sink.recv(MAX_EVENT_BYTES)
            except BlockingIOError:
                pass
        if daemon.poll() is None:
            daemon.terminate()
            daemon.wait(10)
    events.close()
    sink.close()
    walkers, stray = attribute_flags(stream, [(e["time"], e["subject"], e["time"]) for e in got])
    ok = daemon.returncode == 0 and not stray and all(
        w.subjects == ([w.part.subject] if w.part.kind == "walk" else []) for w in walkers)
    result = {"exit": daemon.returncode, "stream_s": round(stream.motion.duration, 1),
              "events": got, "stray": stray, "ok": ok,
              "performers": [{"kind": w.part.kind, "trial": w.part.trial,
                              "start_s": round(w.part.start, 1), "end_s": round(w.part.end, 1),
                              "flagged": w.subjects} for w in walkers]}
    (out / "gait_daemon_walkers.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0 if ok else 1
    print(f"mocap-gateway run: exit {daemon.returncode}, {stream.motion.duration:.1f} s stream "
          f"at speed {args.speed:g}, {len(got)} match events")
    for e in got:
        print(f"  event {e['subject']:>4} at {e['time']:6.2f} s, {e['score_kind']} "
              f"{e['score']:.1f}{' (low confidence)' if e['low_confidence'] else ''}")
    for p in result["performers"]:
        print(f"  {p['kind']:<5} {p['trial']:<7} {p['start_s']:6.1f}-{p['end_s']:6.1f} s: "
              f"flagged {','.join(p['flagged']) or 'never'}")
    print(f"  events on stands/turns: {len(stray)}; {'OK' if ok else 'NOT OK'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
