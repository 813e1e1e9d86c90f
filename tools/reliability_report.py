"""Reliability report: fuzzing, flood and fault scenarios in one table.

Runs ``fuzz_decoder`` (plain, through the authenticated envelope, and its structure-aware
classes into fresh decoders), ``flood`` (without and with ``[auth]``), ``hostile`` (every
class against a real decoder process beside a real stream; then all of them together with
``[auth]``; then each class and all together at line rate, and all together at line rate
with ``[auth]``) and every ``faults`` scenario,
then prints one table against the goals: 0 crashes, bounded memory and step time, 0 corrupt
files, frames lost only while a process is down.

    .venv/bin/python -m tools.reliability_report [--fuzz-count 1000000] [--flood-seconds 6]
                      [--class-count 1000000] [--hostile-seconds 5] [--line-rate-seconds 3]
                      [--json] [--out out]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

from gateway import auth
from tools import faults, flood, fuzz_decoder, hostile

TOOLS = Path(__file__).resolve().parent


def collect(fuzz_count: int, flood_seconds: float, out: Path, scenarios: list[str],
            class_count: int = 1_000_000, hostile_seconds: float = 5.0,
            line_rate_seconds: float = 3.0) -> dict:
    fuzzing = [fuzz_decoder.fuzz(fuzz_count),
               fuzz_decoder.fuzz(fuzz_count, key=auth.generate_key())]
    structure = fuzz_decoder.fuzz_classes(fuzz_decoder.CLASSES, class_count)
    floods = [flood.flood(out / "report-flood", seconds=flood_seconds),
              flood.flood(out / "report-flood-auth", seconds=flood_seconds, authenticated=True)]
    attacks = hostile.hostile(out / "report-hostile", fuzz_decoder.CLASSES, rate=2000.0,
                              seconds=hostile_seconds, count=100_000)
    sealed = hostile.hostile(out / "report-hostile-auth", fuzz_decoder.CLASSES, rate=2000.0,
                             seconds=hostile_seconds, count=100_000, together=True,
                             authenticated=True)
    rushed = hostile.hostile(out / "report-hostile-line-rate", fuzz_decoder.CLASSES, rate=0.0,
                             seconds=line_rate_seconds, count=0, senders=hostile.LINE_SENDERS,
                             mixed=True)
    rushed_sealed = hostile.hostile(out / "report-hostile-line-rate-auth", fuzz_decoder.CLASSES,
                                    rate=0.0, seconds=line_rate_seconds, count=0,
                                    together=True, authenticated=True,
                                    senders=hostile.LINE_SENDERS)
    rows = faults.run(scenarios, out / "report-faults")
    return {"fuzz": fuzzing, "fuzz_structure": structure, "flood": floods,
            "hostile": attacks, "hostile_auth": sealed, "hostile_line_rate": rushed,
            "hostile_line_rate_auth": rushed_sealed, "faults": rows,
            "machine": f"{platform.machine()} {os.cpu_count()} cpu, "
                       f"Python {platform.python_version()}"}


def table(report: dict) -> list[tuple[str, str, str]]:
    """``(check, measured, verdict)`` rows."""
    rows = []
    for f in report["fuzz"]:
        where = "decoder behind auth.Opener" if f["authenticated"] else "decoder"
        rows.append((f"fuzz: {where}",
                     f"{f['datagrams']:,} datagrams at {f['rate']:,.0f}/s, {f['crashes']} "
                     f"crashes, {f['unaccounted']} unaccounted, peak RSS {f['peak_rss_mb']:.0f} MB",
                     "met" if f["crashes"] == 0 and f["unaccounted"] == 0 else "MISSED"))
    structure = report.get("fuzz_structure")  # reports from before issue 16 have none
    for r in (structure or {}).get("classes", []):
        rows.append((f"fuzz class: {r['class']}",
                     f"{r['datagrams']:,} datagrams into {r['decoders']:,} fresh decoders at "
                     f"{r['rate']:,.0f}/s, {r['escaped'] + r['internal']} crashes, "
                     f"{r['unaccounted']} unaccounted, peak RSS {r['peak_rss_mb']:.0f} MB, "
                     f"slowest step {r['slowest_step_s']:.3f} s",
                     "met" if r["escaped"] + r["internal"] == 0 and r["unaccounted"] == 0
                     else "MISSED"))
    for attacks in (report.get("hostile"), report.get("hostile_auth")):
        if not attacks:
            continue
        base = attacks["baseline"]
        sealed = " [auth]" if attacks.get("authenticated") else ""
        # reports from before the quota and the common frame window have neither
        within = {True: ", within quota", False: ", OVER QUOTA", None: ""}
        for r in attacks["classes"]:
            before = (base or {}).get("real_rmse_window_cm",
                                      (base or {}).get("real_rmse_cm",
                                                       attacks["reference_rmse_cm"]))
            rows.append((f"hostile{sealed}: {r['class']}",
                         f"{r['sent']:,} at {r['rate']:,.0f}/s, survived "
                         f"{'yes' if r['survived'] else 'NO'}, peak RSS {r['peak_rss_mb']:.0f} "
                         f"MB, slowest step {r['slowest_step_s']:.2f} s, watchdog gap "
                         f"{r['watchdog_max_gap_s']:.2f} s, wrote {r['bytes_written']:,} B"
                         f"{within[r.get('within_quota')]}, real RMSE "
                         f"{r.get('real_rmse_window_cm', r['real_rmse_cm']):.6g} cm (before "
                         f"{before:.6g})",
                         "met" if r["met"] else "MISSED"))
    for attacks in (report.get("hostile_line_rate"), report.get("hostile_line_rate_auth")):
        if not attacks:
            continue
        sealed = " [auth]" if attacks.get("authenticated") else ""
        base = attacks["baseline"]
        before = (base or {}).get("real_rmse_cm", attacks["reference_rmse_cm"])
        for r in attacks["classes"]:
            drops = r["socket_drops"]
            dropped = (f"{drops:,} ({100 * drops / r['sent']:.0f} %)"
                       if drops is not None and r["sent"] else "unknown")
            refused = f", {r['refused']:,} refused by the receive screen" if sealed else ""
            rows.append((f"hostile at line rate{sealed}: {r['class']}",
                         f"{r['sent']:,} at {r['rate']:,.0f} datagrams/s, {r['mb_per_s']:.1f} "
                         f"MB/s from {r['senders']} processes (decoder CPU "
                         f"{r['decoder_cpu_s']:.1f} s); kernel dropped {dropped}"
                         f"{refused}; survived {'yes' if r['survived'] else 'NO'}, peak RSS "
                         f"{r['peak_rss_mb']:.0f} MB, slowest step {r['slowest_step_s']:.2f} s, "
                         f"watchdog gap {r['watchdog_max_gap_s']:.2f} s, real RMSE "
                         f"{r['real_rmse_cm']:.4g} cm (before {before:.4g}, the kernel "
                         f"drops its datagrams too)",
                         "met" if r["met"] else "MISSED"))
    for f in report["flood"]:
        r = f["flood"]
        base = f["baseline"]
        # over the frames all its runs decoded (reports from before it: the whole file)
        error, before = (x.get("real_rmse_window_cm", x["real_rmse_cm"]) for x in (r, base))
        rows.append((f"flood {'with' if f['authenticated'] else 'without'} [auth]",
                     f"{r['flood_rate']:,.0f}/s ({r['flood_rate'] / r['nominal_rate']:.1f}x "
                     f"nominal {r['nominal_rate']:.0f}/s), table {r['peak_streams']}/"
                     f"{r['max_streams']}, peak RSS {r['peak_rss_mb']:.0f} MB (baseline "
                     f"{base['peak_rss_mb']:.0f}), RMSE {error:.6g} cm "
                     f"(baseline {before:.6g})",
                     "met" if f["table_bounded"] and f["rmse_unchanged"] else "MISSED"))
        late = f.get("late_start")
        if late:
            flooded = late.get("joined_during_flood", True)  # reports from before it: assumed
            rows.append((f"  stream starting mid-flood{' [auth]' if f['authenticated'] else ''}",
                         f"joined at frame {late['real_first_frame']}"
                         f"{'' if flooded else ' after the flood'}"
                         f", {late['real_frames']} "
                         f"frames, RMSE {late['real_rmse_cm']:.2g} cm, {late['evicted']} "
                         f"headerless sessions evicted, table {late['peak_streams']}/"
                         f"{late['max_streams']}",
                         "met" if late["real_frames"] and late["real_rmse_cm"] < 0.1 and flooded
                         else "MISSED"))
    for s in report["faults"]:
        if s["ok"] is None:
            rows.append((f"fault: {s['scenario']}", s["notes"], "not run"))
            continue
        lost = "-" if s["frames_lost"] is None else s["frames_lost"]
        what = s.get("lost_what", "frames")
        files = "clips" if "clips_dropped" in s else "files"
        dropped = (f", clips dropped {s['clips_dropped']}" if s.get("clips_dropped") is not None
                   else "")
        rows.append((f"fault: {s['scenario']}",
                     f"down {s['down_s']} s, {what} lost {lost}, {files} {s['files']}, corrupt "
                     f"{s['corrupt']}{dropped}; {s['notes']}", "met" if s["ok"] else "MISSED"))
    return rows


def print_table(report: dict) -> None:
    rows = table(report)
    width = max(len(r[0]) for r in rows)
    print(f"{'check':<{width}}  {'verdict':<8} measured")
    for check, measured, verdict in rows:
        print(f"{check:<{width}}  {verdict:<8} {measured}")
    print(f"machine: {report['machine']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fuzz-count", type=int, default=1_000_000)
    ap.add_argument("--flood-seconds", type=float, default=6.0)
    ap.add_argument("--class-count", type=int, default=1_000_000,
                    help="datagrams per structure-aware fuzz class")
    ap.add_argument("--hostile-seconds", type=float, default=5.0,
                    help="attack length per class against the decoder process")
    ap.add_argument("--line-rate-seconds", type=float, default=3.0,
                    help="attack length per class at line rate (hostile --line-rate)")
    ap.add_argument("--scenarios", nargs="+", choices=list(faults.SCENARIOS),
                    default=list(faults.SCENARIOS))
    ap.add_argument("--from-json", type=Path, help="print the table of an earlier run's JSON")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", default="out")
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if args.from_json:
        report = json.loads(args.from_json.read_text())
    else:
        report = collect(args.fuzz_count, args.flood_seconds, out, args.scenarios,
                         args.class_count, args.hostile_seconds, args.line_rate_seconds)
    report["table"] = table(report)
    if not args.from_json:
        (out / "reliability_report.json").write_text(json.dumps(report, indent=1) + "\n")
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print_table(report)
    return 0 if all(v != "MISSED" for _, _, v in report["table"]) else 1


if __name__ == "__main__":
    sys.exit(main())
