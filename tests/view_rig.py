"""The live view's test rig: a decoder serving ``[view]``, gateways replaying a clip through
lossy relays, and headless Chromium (Debian's package) driven by Selenium through Debian's
chromedriver.  Used by tests/test_view_browser.py, tools/screenshot_view.py, tools/bench_view.py.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from gateway.daemon.notify_listener import NotifyListener
from gateway.stream.relay import LossyRelay, TraceLoss

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT / "firmware-config" / "clips" / "cmu_60_01_short.bvh"
#: a two-hand recording (Leap frames, fitted to the two-hand skeleton by the replay source)
HANDS = ROOT / "tests" / "fixtures" / "leap_pinch57_v2_short.json"
CHROMIUM = os.environ.get("MOCAP_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("MOCAP_CHROMEDRIVER", "/usr/bin/chromedriver")
#: Without the background-networking flags Chromium keeps dialling out, which this closed
#: network refuses; swiftshader is WebGL without a GPU.
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
                  "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                  "--window-size=1280,720", "--hide-scrollbars", "--mute-audio")


class BrowserUnavailable(RuntimeError):
    """Why no headless browser can be had here (the browser tests skip with it)."""


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, what: str, poll: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def headless_browser(profile: Path):
    """A Selenium driver of Debian's chromium with a fresh profile in ``profile``."""
    for binary, package in ((CHROMIUM, "chromium"), (CHROMEDRIVER, "chromium-driver")):
        if not os.access(binary, os.X_OK):
            raise BrowserUnavailable(f"{binary} is missing (apt-get install {package}; "
                                     "make test installs it when it can)")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError as exc:
        raise BrowserUnavailable(f"selenium is not installed ({exc}); pip install -e '.[test]'"
                                 ) from None
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    try:
        return webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    except Exception as exc:  # noqa: BLE001 - any start failure is a reason to skip
        raise BrowserUnavailable(f"chromium did not start: {str(exc).splitlines()[0]}") from None


class LiveRig:
    """A decoder with ``[view]`` on loopback and ``streams`` gateways each replaying the clip
    (looped) through its own lossy relay.  A context manager; logs under ``work``."""

    def __init__(self, work: Path | None = None, *, streams: int = 1, loss: float = 0.2,
                 burst: float = 6.0, seed: int = 1, fps: float = 30.0, view: bool = True,
                 max_clients: int = 4, max_fps: float = 30.0, token: str = "",
                 idle_timeout_s: float = 2.0, clips: list[Path] | None = None,
                 gait_gallery: Path | None = None) -> None:
        """``gait_gallery``: the first gateway watches its stream's gait against that gallery
        and sends its matches to the decoder's ``events_listen`` ([gait] events_to)."""
        self._tmp = None
        if work is None:
            self._tmp = tempfile.mkdtemp(prefix="liveview-")
            work = Path(self._tmp)
        self.work = Path(work)
        self.work.mkdir(parents=True, exist_ok=True)
        self.decoded = self.work / "decoded"
        self.streams, self.loss, self.burst, self.seed, self.fps = (streams, loss, burst, seed,
                                                                    fps)
        self.view, self.max_clients, self.max_fps, self.token = view, max_clients, max_fps, token
        self.idle_timeout_s = idle_timeout_s
        self.clips = clips or [CLIP]
        self.gait_gallery = gait_gallery
        self.decoder: subprocess.Popen | None = None
        self.gateways: list[subprocess.Popen] = []
        self.relays: list[LossyRelay] = []
        self.notify: NotifyListener | None = None

    # -------------------------------------------------------------- start and stop
    def __enter__(self) -> LiveRig:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _spawn(self, command: str, config: Path, log: Path, notify: str | None = None
               ) -> subprocess.Popen:
        env = {k: v for k, v in os.environ.items()
               if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "LISTEN_FDS", "LISTEN_PID")}
        env["PYTHONUNBUFFERED"] = "1"
        if notify:
            env["NOTIFY_SOCKET"] = notify
        return subprocess.Popen([sys.executable, "-m", "gateway", command, "--config",
                                 str(config)], cwd=ROOT, env=env, stdout=open(log, "wb"),
                                stderr=subprocess.STDOUT)

    def start(self) -> None:
        self.decoder_port = free_port()
        self.view_port = free_port(socket.SOCK_STREAM)
        self.events_port = free_port()
        view = (f'[view]\nenabled = true\nlisten = "127.0.0.1:{self.view_port}"\n'
                f'events_listen = "127.0.0.1:{self.events_port}"\n'
                f'max_clients = {self.max_clients}\nmax_fps = {self.max_fps}\n'
                + (f'token = "{self.token}"\n' if self.token else "")) if self.view else ""
        (self.work / "decoder.toml").write_text(
            f'[network]\nlisten = "127.0.0.1:{self.decoder_port}"\n'
            f'[sessions]\noutput_dir = "{self.decoded}"\n'
            f'idle_timeout_s = {self.idle_timeout_s}\n[log]\nstatus_interval_s = 0.2\n' + view)
        self.notify = NotifyListener(str(self.work / "decoder.notify"))
        self.decoder = self._spawn("decode", self.work / "decoder.toml",
                                   self.work / "decoder.log", self.notify.address)
        wait_for(lambda: "READY=1" in self.notify.lines() or self.decoder.poll() is not None,
                 20, "the decoder's READY=1")
        if self.decoder.poll() is not None:
            raise RuntimeError(f"the decoder exited; see {self.work / 'decoder.log'}")
        for k in range(self.streams):
            self.start_gateway(k)

    def start_gateway(self, k: int) -> None:
        relay_port = free_port()
        relay = LossyRelay(f"127.0.0.1:{relay_port}", f"127.0.0.1:{self.decoder_port}",
                           TraceLoss("gilbert", self.loss, self.burst, self.seed + k))
        threading.Thread(target=relay.run, daemon=True).start()
        self.relays.append(relay)
        config = self.work / f"gateway{k}.toml"
        config.write_text(
            f'[source]\nkind = "replay"\n[source.replay]\n'
            f'path = "{self.clips[k % len(self.clips)]}"\nfps = {self.fps}\n'
            f'loop = true\n[network]\ndestination = "127.0.0.1:{relay_port}"\n'
            f'[stream]\nstream_id = {0x5EED0000 + k}\n[log]\nstatus_interval_s = 0.5\n'
            + (f'[gait]\nenabled = true\ngallery = "{self.gait_gallery}"\nthreshold = 0.3\n'
               f'events_to = "127.0.0.1:{self.events_port}"\n'
               if self.gait_gallery is not None and k == 0 and self.view else ""))
        self.gateways.append(self._spawn("run", config, self.work / f"gateway{k}.log"))

    def stop_gateways(self, timeout: float = 10.0) -> None:
        """SIGTERM: each gateway flushes and sends END_OF_STREAM, so its session closes."""
        for gateway in self.gateways:
            if gateway.poll() is None:
                gateway.send_signal(signal.SIGTERM)
        for gateway in self.gateways:
            try:
                gateway.wait(timeout)
            except subprocess.TimeoutExpired:
                gateway.kill()

    def stop(self) -> None:
        self.stop_gateways()
        if self.decoder is not None and self.decoder.poll() is None:
            self.decoder.send_signal(signal.SIGTERM)
            try:
                self.decoder.wait(10)
            except subprocess.TimeoutExpired:
                self.decoder.kill()
        for relay in self.relays:
            relay.stop()
        time.sleep(0.1)
        for relay in self.relays:
            relay.close()
        if self.notify is not None:
            self.notify.close()
            self.notify = None
        if self._tmp:
            shutil.rmtree(self._tmp, ignore_errors=True)

    # -------------------------------------------------------------- talking to it
    @property
    def url(self) -> str:
        query = f"?token={self.token}" if self.token else ""
        return f"http://127.0.0.1:{self.view_port}/{query}"

    def send_event(self, record: dict) -> None:
        """A JSON event datagram as the gateway's ``[gait] events_to`` sends it."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(json.dumps(record).encode(), ("127.0.0.1", self.events_port))

    def summaries(self) -> list[dict]:
        return [json.loads(p.read_text()) for p in sorted(self.decoded.glob("stream-*.json"))]

    def status(self) -> str:
        lines = [line for line in self.notify.lines() if line.startswith("STATUS=")]
        return lines[-1] if lines else ""
