"""The live view in a real browser: Debian's headless Chromium, driven by Selenium, watches a
gateway stream a clip through a lossy relay to a decoder serving ``[view]``."""

from __future__ import annotations

import io
import json
import re
import time
from pathlib import Path

import numpy as np
import pytest
from view_rig import BrowserUnavailable, LiveRig, headless_browser, wait_for

from gateway.formats import read_bvh
from gateway.gait.gallery import Gallery
from gateway.gait.match import motion_template
from gateway.outputs.view import skeleton_unit_cm
from gateway.skeleton.kinematics import forward_kinematics
from gateway.stream.params import DEFAULT_METHOD

PIL = pytest.importorskip("PIL.Image", reason="Pillow (matplotlib's) compares screenshots")
FIXTURES = Path(__file__).parent / "fixtures"
WALK = FIXTURES / "12_03.bvh"  # CMU subject 12 walking; the gallery holds 12 and 02


def canvas_pixels(driver) -> np.ndarray:
    """The 3D view's region of a screenshot, RGB."""
    image = PIL.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB")
    rect = driver.find_element("id", "canvas").rect
    scale = image.width / driver.execute_script("return window.innerWidth")
    box = [int(round(v * scale)) for v in (rect["x"], rect["y"], rect["x"] + rect["width"],
                                           rect["y"] + rect["height"])]
    return np.asarray(image.crop(box), dtype=np.int16)


def changed_pixels(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.count_nonzero(np.abs(a - b).max(axis=2) > 24))


def shown(card, name: str, attribute: str = "data-counter") -> str:
    return card.find_element("css selector", f'[{attribute}="{name}"]').text


@pytest.fixture
def browser(tmp_path):
    try:
        driver = headless_browser(tmp_path / "profile")
    except BrowserUnavailable as exc:
        pytest.skip(f"no headless browser: {exc}")
    yield driver
    driver.quit()


def gallery_of_two(path: Path) -> Path:
    """Subject 12 (whose walk the gateway replays) and subject 02, enrolled from other clips'
    strides as `gait enroll` does."""
    gallery = Gallery(path)
    gallery.enroll("12", [motion_template(read_bvh(WALK), 106, "12", "12_03")])
    gallery.enroll("02", [motion_template(read_bvh(FIXTURES / "02_02_daz.bvh"), 106, "02",
                                          "02_02")])
    return path


def gateway_matches(log: Path) -> list[dict]:
    """The gait matches the gateway's journal says it sent."""
    return [json.loads(line.split("gait match ", 1)[1]) for line in
            log.read_text(errors="replace").splitlines() if "gateway.gait: gait match " in line]


def test_the_page_shows_live_streams_their_figures_events_and_plays_a_session(browser,
                                                                              tmp_path):
    # a gateway replays a walk and watches its gait against a small gallery: its match
    # events go to the decoder's event socket ([gait] events_to), as on a real deployment
    with LiveRig(tmp_path / "rig", loss=0.25, burst=6.0, clips=[WALK],
                 gait_gallery=gallery_of_two(tmp_path / "gallery")) as rig:
        browser.get(rig.url)
        # the gateway loads the gait analysis (scipy) first: seconds on a busy machine
        card = wait_for(lambda: browser.find_elements("css selector",
                                                      '[data-stream="5eed0000"]'), 60,
                        "the stream's card")[0]
        wait_for(lambda: browser.execute_script("return window.liveview.poses") > 5, 10,
                 "poses drawn")
        # figures come with the stats message, twice a second
        wait_for(lambda: shown(card, "method", "data-field") == DEFAULT_METHOD, 5,
                 "the stream's method")
        assert shown(card, "fps", "data-field") == "30.0"
        # the source is taken from the first datagram after the stream joined
        wait_for(lambda: re.fullmatch(r"127\.0\.0\.1:\d+",
                                      shown(card, "source", "data-field")), 5, "the source")
        wait_for(lambda: shown(card, "delay", "data-field").endswith(" ms"), 5, "a delay")

        # the page's own kinematics of a frame, checked below against the decoder's BVH
        drawn = browser.execute_script("return window.liveview.lastPose")

        # it moves: a later screenshot differs where the skeleton is (within seconds: on a
        # busy machine the frames of a tick can come late, and a pose can be held a while)
        first = canvas_pixels(browser)
        wait_for(lambda: changed_pixels(first, canvas_pixels(browser)) > 150, 10,
                 "the skeleton moving")

        # the gateway's gait watcher recognises subject 12 (a stride of each foot: ~2.5 s of
        # stream), and the page lists the match its journal line reports, with its stream
        # (read at once: the watcher matches about twice a second and the page keeps 50)
        shown_events = wait_for(lambda: browser.execute_script(
            "return Array.from(document.querySelectorAll('#events li[data-event=gait_match]'),"
            " (li) => li.innerText.trim())"), 30, "the gait match")
        sent = wait_for(lambda: gateway_matches(rig.work / "gateway0.log"), 5,
                        "the gateway's journal line")
        assert {e["subject"] for e in sent} == {"12"}
        assert {e["stream"] for e in sent} == {"5eed0000"}
        texts = {f"gait match 12 score {e['score']:.3f} (distance) at {e['time']:.2f} s"
                 for e in sent}
        for text in shown_events:  # each one shown is one the gateway sent, for its stream
            assert text.endswith("· 5eed0000"), text
            assert " ".join(text.split(" ")[:9]) in texts, (text, texts)

        # the stream ends: the page's counters are the decoder's own (its JSON summary) and
        # its measured loss is the relay's
        rig.stop_gateways()
        wait_for(lambda: shown(card, "state", "data-field") == "ended", 15, "the stream's end")
        summary = wait_for(rig.summaries, 5, "the decoder's summary")[0]
        counters = summary["counters"]
        for page_name, decoder_name in (("received", "received"), ("lost", "lost"),
                                        ("repaired", "repaired"),
                                        ("interpolated", "interpolated")):
            assert int(shown(card, page_name)) == counters[decoder_name], page_name
        # (v3 counts a keyframe received when a coarse copy reached it, and at this loss one
        # of its many copies mostly does, so it may count none lost: the relay's own loss says
        # the loss did bite)
        assert counters["received"] > 0 and rig.relays[0].loss.summary()["loss_rate"] > 0.1
        # the browser's forward kinematics (JavaScript) of the frame it drew = Python's of the
        # same frame as the decoder wrote it (BVH rows start at first_frame; 5 decimals)
        motion = read_bvh(rig.decoded / summary["bvh"])
        row = drawn["frame"] - summary["first_frame"]
        expected = forward_kinematics(motion.skeleton, motion.channels[row:row + 1])[0]
        page = np.array(drawn["positions"]).reshape(-1, 3)
        assert np.abs(page - expected * skeleton_unit_cm(motion.skeleton)).max() < 0.01
        page_loss = float(shown(card, "loss", "data-field").rstrip(" %")) / 100
        relay_loss = rig.relays[0].loss.summary()["loss_rate"]
        assert abs(page_loss - relay_loss) < 0.05, (page_loss, relay_loss)

        # the finished session plays back: it advances, pauses, and scrubs
        row = wait_for(lambda: browser.find_elements(
            "css selector", f'#sessions li[data-session="{summary["bvh"]}"]'), 10,
            "the session in the list")[0]
        row.find_element("tag name", "button").click()
        wait_for(lambda: browser.execute_script("return window.liveview.clipFrame") is not None,
                 10, "playback")
        start = browser.execute_script("return window.liveview.clipFrame")
        wait_for(lambda: browser.execute_script("return window.liveview.clipFrame") > start + 5,
                 5, "playback advancing")
        browser.find_element("id", "play").click()  # pause
        paused = browser.execute_script("return window.liveview.clipFrame")
        still_a = canvas_pixels(browser)
        time.sleep(0.4)
        assert browser.execute_script("return window.liveview.clipFrame") == paused
        assert changed_pixels(still_a, canvas_pixels(browser)) == 0  # paused: nothing moves
        browser.find_element("id", "scrub").send_keys("\ue010")  # the End key
        assert browser.execute_script("return window.liveview.clipFrame") == \
            summary["frames"] - 1
        assert changed_pixels(still_a, canvas_pixels(browser)) > 50  # another pose


#: A reload's first skeleton comes within this (page load measures 0.2–0.5 s on a quiet box,
#: ~4 s at load 18); a load refused for the old pages' sockets waited 12–14 s.
RELOAD_FIRST_SKELETON_S = 6.0


def test_quick_reloads_in_one_tab_replace_its_old_connection_instead_of_waiting(browser,
                                                                               tmp_path):
    with LiveRig(tmp_path / "rig", max_clients=2) as rig:
        browser.get(rig.url)
        wait_for(lambda: browser.execute_script("return window.liveview.firstRenderAt"), 60,
                 "the first skeleton")
        tab = browser.execute_script("return sessionStorage.getItem('liveviewTab')")
        firsts = []
        for _ in range(5):  # more reloads than max_clients, each at once after the last
            browser.get("about:blank")  # as the page-load benchmark does: left, come back
            browser.get(rig.url)
            first = wait_for(lambda: browser.execute_script(
                "return window.liveview && window.liveview.firstRenderAt"), 30,
                "a reload's first skeleton")
            firsts.append(first / 1000.0)  # ms since this page's navigation start
        assert browser.execute_script("return sessionStorage.getItem('liveviewTab')") == tab
        # the decoder's figures as the page last got them: one viewer, none refused
        view = wait_for(lambda: (v := browser.execute_script("return window.liveview.view"))
                        and v["clients"] == 1 and v, 5, "one viewer counted")
    assert max(firsts) < RELOAD_FIRST_SKELETON_S, firsts
    assert view["refused_clients"] == 0 and view["refused_tab"] == 0, view
    # each reload's page replaced the one before it, whose socket Chromium kept open
    assert view["served_replaced"] >= 1, view
