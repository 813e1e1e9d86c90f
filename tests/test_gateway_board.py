"""The gateway with [board]: the LED follows the stream, the button enrols the walker now."""

from __future__ import annotations

import time

from gateway.board.gpio import FakeBackend, FakeChip
from gateway.config import parse_gateway_config
from gateway.daemon.gateway import GatewayService
from gateway.formats import read_bvh
from gateway.gait.gallery import Gallery
from gateway.gait.match import motion_template

CHIP = "pinctrl-test"


def _service(tmp_path, clip, gait: bool):
    config = {
        "source": {"speed": 100.0, "replay": {"path": str(clip)}},
        "network": {"destination": "127.0.0.1:9"},
        "board": {"enabled": True, "gpiochip": CHIP, "led_line": 17, "button_line": 27},
    }
    if gait:
        gallery = tmp_path / "gallery"
        Gallery(gallery).enroll("12", [motion_template(read_bvh(clip), subject="12")])
        config["gait"] = {"enabled": True, "gallery": str(gallery)}
    chip = FakeChip(CHIP, time.monotonic)
    service = GatewayService(parse_gateway_config(config), board_backend=FakeBackend([chip]))
    return service, chip


def test_led_shows_streaming_and_goes_dark_on_stop(tmp_path, fixtures):
    service, chip = _service(tmp_path, fixtures / "10_01_makehuman19.bvh", gait=False)
    led = service.board.led
    for _ in range(20):
        assert service.step()
    assert led.pattern == "streaming"
    assert "streaming" in service.status_line(time.monotonic())
    assert service.run(handle_signals=False) == 0
    assert chip.lines[17].released and chip.lines[27].released


def test_long_press_enrols_the_current_walker(tmp_path, fixtures):
    clip = fixtures / "12_03.bvh"
    service, chip = _service(tmp_path, clip, gait=True)
    while service.step():
        if service.frames.count == 500:
            break
    button = chip.lines[27]
    button.push_edge(True, 1_000_000_000)
    button.push_edge(False, 3_000_000_000)  # held 2 s: a long press
    assert service.step()
    walkers = [s for s in Gallery(tmp_path / "gallery").subjects() if s.startswith("walker-")]
    assert len(walkers) == 1
    assert service.gait.enrolled == 1
    # A short press without [clips] is refused in the log, not fatal.
    button.push_edge(True, 4_000_000_000)
    button.push_edge(False, 4_200_000_000)
    assert service.step()


def test_missing_chip_leaves_the_gateway_streaming(tmp_path, fixtures):
    config = parse_gateway_config({
        "source": {"speed": 100.0, "replay": {"path": str(fixtures / "10_01_makehuman19.bvh")}},
        "network": {"destination": "127.0.0.1:9"},
        "board": {"enabled": True, "gpiochip": "no-such-chip"}})
    service = GatewayService(config, board_backend=FakeBackend([FakeChip(CHIP, time.monotonic)]))
    assert not service.board.active and "no-such-chip" in service.board.status()
    assert service.step() and service.frames.count == 1
