"""The one harness of the tests and the tools: run the two services as real processes on
loopback, play systemd's side of sd_notify, read their memory, and check the files they leave.

Paths are those of a source checkout (the tests' fixtures, the working directory of the
processes), where the package is installed editable."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gateway.daemon.notify_listener import NotifyListener as _SharedListener

ROOT = Path(__file__).resolve().parents[2]

CLIP = ROOT / "tests" / "fixtures" / "cmu_60_01_short.bvh"


class NotifyListener(_SharedListener):
    """The package's notify listener plus a wait that raises on timeout."""

    def wait(self, line: str, timeout: float = 10.0) -> None:
        wait_for(lambda: line in self.lines(), timeout, f"{line!r} from {self.address}")


class Notify(NotifyListener):
    """systemd's side of sd_notify on a socket in a private temporary directory."""

    def __init__(self, directory: Path, name: str) -> None:
        self.path = Path(tempfile.mkdtemp(prefix="ntf", dir="/tmp")) / f"{name}.sock"
        super().__init__(self.path)

    def close(self) -> None:
        super().close()
        self.path.unlink(missing_ok=True)
        if self.path.parent.exists():
            self.path.parent.rmdir()


# How long the daemon tests wait before calling a process stuck, as a multiple of what a PC
# needs: an emulated board (qemu-user, tools/board_emulated.sh sets 10) starts Python with numpy
# and scipy ten or more times slower.  It lengthens the waits only, never what is asserted.
TIME_SCALE = max(1.0, float(os.environ.get("MOCAP_TEST_TIME_SCALE", "1")))


def wait_for(predicate, timeout: float, what: str) -> None:
    timeout *= TIME_SCALE
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.02)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def udp_counters() -> dict[str, int]:
    """The kernel's UDP counters (``/proc/net/snmp``, this network namespace's, so other
    programs' drops count too): ``InDatagrams``, ``InErrors``, ``RcvbufErrors``, ..."""
    with open("/proc/net/snmp") as handle:
        names, values = [line.split()[1:] for line in handle if line.startswith("Udp:")][:2]
    return {n: int(v) for n, v in zip(names, values, strict=True)}


def udp_receive_errors() -> int:
    """The kernel's count of UDP datagrams it dropped on receive (a full socket buffer or a
    bad checksum), 0 where ``/proc/net/snmp`` is missing."""
    try:
        counters = udp_counters()
    except (OSError, ValueError):
        return 0
    return counters.get("RcvbufErrors", 0) + counters.get("InCsumErrors", 0)


def daemon_env(notify: NotifyListener | None, watchdog_usec: int | None = 200_000,
               **extra: str) -> dict:
    """The environment of a daemon under test: ours less the service manager's variables,
    with ``notify``'s socket and a watchdog interval."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "LISTEN_FDS",
                        "LISTEN_PID", "JOURNAL_STREAM")}
    if notify is not None:
        env["NOTIFY_SOCKET"] = notify.address
    if watchdog_usec:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def start(args: list[str], env: dict, log: Path, **kwargs) -> subprocess.Popen:
    """``mocap-gateway ARGS`` as a process with stdout and stderr to ``log``."""
    handle = open(log, "wb")
    return subprocess.Popen([sys.executable, "-m", "gateway", *args], env=env, cwd=ROOT,
                            stdout=handle, stderr=subprocess.STDOUT, **kwargs)


def clips_section(directory: Path, segment_s: float = 1.0) -> str:
    """``[clips]`` on, short segments, the one-pass coder on the streaming interpreter."""
    return (f'[clips]\nenabled = true\ndirectory = "{directory}"\nsegment_s = {segment_s}\n'
            f'worker = "thread"\n')


def auth_section(key_file: str | None) -> str:
    return f'[auth]\nkey_file = "{key_file}"\n' if key_file else ""


def decoder_toml(port: int, out: Path, idle: float = 2.0, max_streams: int = 64,
                 key_file: str | None = None, network: str = "", extra: str = "") -> str:
    """A decoder listening on loopback ``port``, its sessions under ``out``, STATUS every
    0.1 s; ``network``: more ``[network]`` keys, ``extra``: more tables."""
    return f"""
[network]
listen = "127.0.0.1:{port}"
{network}
[sessions]
output_dir = "{out}"
idle_timeout_s = {idle}
max_streams = {max_streams}
[log]
status_interval_s = 0.1
report_interval_s = 30.0
{auth_section(key_file)}
{extra}"""


def replay_source(speed: float | None = 1.0, loop: bool = True, fps: float | None = None,
                  reconnect_min_s: float | None = 0.1, path: Path = CLIP) -> str:
    """The ``[source]`` table's body for a replay of ``path`` (a None setting is left at the
    service's default)."""
    text = 'kind = "replay"\n'
    if speed is not None:
        text += f"speed = {speed}\n"
    if reconnect_min_s is not None:
        text += f"reconnect_min_s = {reconnect_min_s}\n"
    text += f'[source.replay]\npath = "{path}"\n'
    if fps is not None:
        text += f"fps = {fps}\n"
    return text + f"loop = {str(loop).lower()}\n"


def gateway_toml(port: int, source: str | None = None, speed: float = 1.0, loop: bool = True,
                 key_file: str | None = None, stream: str = "", extra: str = "",
                 header_interval_s: float | None = 0.5,
                 status_interval_s: float | None = 0.1) -> str:
    """A gateway streaming to loopback ``port``: ``source`` (the ``[source]`` body; default a
    :func:`replay_source` of the fixture clip at ``speed``), ``stream`` (more ``[stream]``
    keys), ``extra`` (more tables).  The tests' quick settings, a header every 0.5 s and
    STATUS every 0.1 s, are None for a benchmark (the services' defaults)."""
    if source is None:
        source = replay_source(speed, loop)
    if header_interval_s is not None:
        stream = f"header_interval_s = {header_interval_s}\n{stream}"
    log = (f"[log]\nstatus_interval_s = {status_interval_s}\n" if status_interval_s is not None
           else "")
    return f"""
[source]
{source}
[network]
destination = "127.0.0.1:{port}"
{"[stream]" if stream else ""}
{stream}
{log}{auth_section(key_file)}
{extra}"""


class Daemon:
    """``mocap-gateway COMMAND --config FILE`` as a process with its own notify socket."""

    def __init__(self, command: str, config: Path, log: Path,
                 env: dict[str, str] | None = None) -> None:
        """``env``: extra variables (a fault injector's, see ``tools/faultinject``)."""
        self.notify = Notify(config.parent, command)
        environ = {k: v for k, v in os.environ.items()
                   if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "LISTEN_FDS", "LISTEN_PID")}
        environ.update(NOTIFY_SOCKET=str(self.notify.path), PYTHONUNBUFFERED="1",
                       OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", **(env or {}))
        self.log_path = log
        self._log = open(log, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "gateway", command, "--config",
                                      str(config)], env=environ, cwd=ROOT, stdout=self._log,
                                     stderr=subprocess.STDOUT)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def ready(self, timeout: float = 15.0) -> Daemon:
        wait_for(lambda: "READY=1" in self.notify.lines() or self.proc.poll() is not None,
                 timeout, f"READY=1 from {self.log_path.name}")
        if self.proc.poll() is not None:
            raise RuntimeError(f"{self.log_path.name} exited: {self.log_path.read_text()[-800:]}")
        return self

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self.close()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if not self._log.closed:
            self._log.close()
        self.notify.close()

    def memory_kb(self) -> tuple[int, int]:
        """(VmRSS, VmHWM = peak resident set) of the process, in kB."""
        fields = {}
        with open(f"/proc/{self.pid}/status") as handle:
            for line in handle:
                name, _, value = line.partition(":")
                if name in ("VmRSS", "VmHWM"):
                    fields[name] = int(value.split()[0])
        return fields["VmRSS"], fields["VmHWM"]

    def status_numbers(self, pattern: str) -> list[int]:
        """Every integer ``pattern``'s first group matched across the STATUS lines."""
        return [int(m) for s in self.notify.lines("STATUS=") for m in re.findall(pattern, s)]


def check_outputs(out: Path) -> dict:
    """The decoded files a decoder left: each BVH must parse, have a summary naming it with the
    same frame count; partial (hidden) files are counted separately (a crash leaves them)."""
    import json

    from gateway.errors import GatewayError
    from gateway.formats import read_bvh

    files, corrupt, frames, hidden = [], [], 0, []
    for path in sorted(out.glob("stream-*.bvh")):
        try:
            motion = read_bvh(path)
            summary = json.loads(path.with_suffix(".json").read_text())
            if summary["frames"] != motion.frames or summary["bvh"] != path.name:
                raise ValueError(f"summary says {summary['frames']} frames, file has "
                                 f"{motion.frames}")
        except (GatewayError, OSError, ValueError, KeyError) as exc:
            corrupt.append(f"{path.name}: {exc}")
            continue
        files.append({"path": str(path), "frames": motion.frames,
                      "first_frame": summary["first_frame"], "closed": summary["closed"],
                      "stream_id": summary["stream_id"], "counters": summary["counters"],
                      "fps": summary["fps"]})
        frames += motion.frames
    hidden = sorted(p.name for p in out.glob(".*"))
    return {"files": files, "corrupt": corrupt, "frames": frames, "partial_hidden": hidden}


def check_clips(directory: Path) -> dict:
    """The clip store's directory after a fault: every visible ``clip-*.mgc`` must decode
    (``corrupt`` otherwise), ``index.json`` must list exactly the visible clips with their sizes
    (``index_mismatch``); hidden temporary files (a write a kill interrupted) are listed."""
    import json

    from gateway.compress.clipfile import decode_clip
    from gateway.errors import GatewayError

    clips, corrupt, mismatch = [], [], []
    for path in sorted(directory.glob("clip-*.mgc")):
        try:
            clip = decode_clip(path.read_bytes(), path)
        except (GatewayError, OSError) as exc:
            corrupt.append(f"{path.name}: {exc}")
            continue
        clips.append({"name": path.name, "frames": clip.frames, "bytes": path.stat().st_size,
                      "sequence": int(path.name.split("-")[1])})
    try:
        index = {c["name"]: c["bytes"]
                 for c in json.loads((directory / "index.json").read_text())["clips"]}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        index = {}
        mismatch.append(f"index.json: {exc}")
    on_disk = {c["name"]: c["bytes"] for c in clips}
    for name in sorted(set(index) | set(on_disk)):
        if index.get(name) != on_disk.get(name):
            mismatch.append(f"{name}: index {index.get(name)} bytes, file {on_disk.get(name)}")
    hidden = sorted(p.name for p in directory.glob(".*"))
    return {"clips": clips, "corrupt": corrupt, "index_mismatch": mismatch,
            "partial_hidden": hidden, "frames": sum(c["frames"] for c in clips)}
