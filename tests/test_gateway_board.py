"""The gateway with [board]: the LED follows the stream, the button enrols the walker now."""

from __future__ import annotations

import errno
import logging
import re
import time

from gait_helpers import synthetic_walkers, synthetic_windows
from gpiod.line import Value

from gateway.board.gpio import FakeBackend, FakeChip
from gateway.config import parse_gateway_config
from gateway.daemon.gateway import GatewayService, check_config
from gateway.formats import read_bvh
from gateway.gait.gallery import Gallery
from gateway.gait.likelihood import calibrate, calibrate_live
from gateway.gait.match import motion_template

CHIP = "pinctrl-test"


def _service(tmp_path, clip, gait: bool, board: dict | None = None, calibrated: bool = False,
             threshold: float = 0.0, loop: bool = False):
    config = {
        "source": {"speed": 100.0, "replay": {"path": str(clip), "loop": loop}},
        "network": {"destination": "127.0.0.1:9"},
        "board": {"enabled": True, "gpiochip": CHIP, "led_line": 17, "button_line": 27,
                  **(board or {})},
    }
    if gait:
        gallery = tmp_path / "gallery"
        template = motion_template(read_bvh(clip), subject="12")
        Gallery(gallery).enroll("12", [template])
        if calibrated:
            other = motion_template(read_bvh(clip.parent / "02_02_daz.bvh"), subject="02")
            background = synthetic_walkers([template, other])
            model, _ = calibrate(background, "fused")
            calibrate_live(model, background, synthetic_windows(background))
            Gallery(gallery).save_models({"fused": model})
        config["gait"] = {"enabled": True, "gallery": str(gallery), "threshold": threshold}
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


def _walk_until_matches(service, matches: int, limit: int = 5000) -> None:
    for _ in range(limit):
        assert service.step()
        if service.gait.matches >= matches:
            return
    raise AssertionError(f"no {matches} gait matches in {limit} frames")


def test_gait_match_pulses_the_led(tmp_path, fixtures):
    # looped: the walker comes back (the watcher flags a walk once)
    service, chip = _service(tmp_path, fixtures / "12_03.bvh", gait=True, loop=True)
    led, line = service.board.led, chip.lines[17]
    _walk_until_matches(service, 1)
    assert led.pulses == 1 and led.pulsing
    assert line.value == Value.INACTIVE  # the wink starts dark over a steady streaming LED
    stamp = time.monotonic()
    while led.pulsing:
        time.sleep(0.05)
        assert service.step()
    # it lit again inside the pulse and streaming resumed steady afterwards
    assert any(v == Value.ACTIVE and t >= stamp for t, v in line.history)
    assert line.value == Value.ACTIVE and led.pattern == "streaming"
    # the next walk's match pulses too
    _walk_until_matches(service, 2)
    assert led.pulses == service.gait.matches


def test_no_pulse_when_disabled(tmp_path, fixtures):
    service, _ = _service(tmp_path, fixtures / "12_03.bvh", gait=True,
                          board={"match_pulse_s": 0.0})
    _walk_until_matches(service, 1)
    assert service.board.led.pulses == 0


def test_gpio_error_on_a_match_is_counted_and_the_gateway_carries_on(tmp_path, fixtures,
                                                                      caplog):
    caplog.set_level(logging.INFO, "gateway.board")
    service, chip = _service(tmp_path, fixtures / "12_03.bvh", gait=True, loop=True)
    line = chip.lines[17]
    working = line.set_value

    def broken(offset, value):
        raise OSError(errno.EIO, "Input/output error")

    _walk_until_matches(service, 1)
    frames = service.frames.count
    line.set_value = broken  # the LED line fails from here on
    _walk_until_matches(service, 2)
    for _ in range(30):
        assert service.step()
    assert service.frames.count > frames + 30  # still streaming and matching
    assert service.board.led_errors >= 2  # the pulse and the ticks after it
    assert "LED errors" in service.board.status()
    assert sum("LED line 17" in r.message for r in caplog.records) == 1  # logged once
    line.set_value = working
    assert service.step()
    assert any("works again" in r.message for r in caplog.records)


def test_calibrated_gallery_sends_likelihood_ratio_events(tmp_path, fixtures, caplog):
    caplog.set_level(logging.INFO, "gateway.gait")
    # the synthetic background's threshold is strict for a live window; -1e6 nats accepts all
    service, _ = _service(tmp_path, fixtures / "12_03.bvh", gait=True, calibrated=True,
                          threshold=-1e6)
    _walk_until_matches(service, 1)
    assert service.gait.watcher.model is not None
    assert service.board.led.pulses == service.gait.matches
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("gait match")]
    assert lines and '"score_kind": "llr"' in lines[0] and '"subject": "12"' in lines[0]


def test_damaged_model_file_is_named_at_start_up_and_streaming_goes_on(tmp_path, fixtures,
                                                                       caplog):
    gallery = tmp_path / "gallery"
    Gallery(gallery).enroll("12", [motion_template(read_bvh(fixtures / "12_03.bvh"),
                                                   subject="12")])
    (gallery / "population.gait-model.json").write_text("{}")
    config = parse_gateway_config({
        "source": {"replay": {"path": str(fixtures / "12_03.bvh")}},
        "network": {"destination": "127.0.0.1:9"},
        "gait": {"enabled": True, "gallery": str(gallery)}})
    with caplog.at_level("ERROR", logger="gateway.gait"):
        check_config(config)  # gait is optional: the gateway still starts
    assert re.search(r"gait watching off.*population.gait-model.json.*'format'",
                     caplog.text)
