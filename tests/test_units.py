"""The systemd units and the install tree: ``systemd-analyze`` verifies them offline."""

from __future__ import annotations

import re
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

from gateway.auth import read_key_file
from gateway.config import load_decoder_config, load_gateway_config

ROOT = Path(__file__).resolve().parents[1]
UNITS = ("mocap-gateway.service", "mocap-decoder.service", "mocap-decoder.socket")
SYSTEM_UNITS = Path("/usr/lib/systemd/system")


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    destdir = tmp_path_factory.mktemp("destdir")
    subprocess.run(["make", "-s", "install-system", f"DESTDIR={destdir}"], cwd=ROOT, check=True,
                   capture_output=True)
    return destdir


def test_install_system_lays_out_a_package_tree(installed):
    for path in [*(f"usr/lib/systemd/system/{u}" for u in UNITS),
                 "usr/lib/udev/rules.d/70-mocap-gateway.rules",
                 "usr/lib/sysusers.d/mocap-gateway.conf",
                 "usr/share/mocap-gateway/clips/cmu_60_01_short.bvh",
                 "etc/mocap-gateway/gateway.toml", "etc/mocap-gateway/decoder.toml"]:
        assert (installed / path).is_file(), path
    gateway = load_gateway_config(installed / "etc/mocap-gateway/gateway.toml")
    assert gateway.source.backend["path"] == "/usr/share/mocap-gateway/clips/cmu_60_01_short.bvh"
    decoder = load_decoder_config(installed / "etc/mocap-gateway/decoder.toml")
    # secure by default: both configs name the key the install made, private to its owner
    key = installed / "etc/mocap-gateway/link.key"
    assert gateway.auth.key_file == decoder.auth.key_file == str(key)
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert read_key_file(key).key_id >= 0


def test_install_system_keeps_an_existing_key(installed):
    key = installed / "etc/mocap-gateway/link.key"
    before = key.read_bytes()
    subprocess.run(["make", "-s", "install-system", f"DESTDIR={installed}"], cwd=ROOT, check=True,
                   capture_output=True)
    assert key.read_bytes() == before


@pytest.mark.parametrize("unit", ["mocap-gateway.service", "mocap-decoder.service"])
def test_units_pass_the_key_as_a_credential_and_bound_memory_and_peers(unit):
    text = (ROOT / "services" / unit).read_text()
    assert "\nLoadCredential=link.key:/etc/mocap-gateway/link.key\n" in text
    assert "\nDynamicUser=yes\n" in text  # the reason the credential is needed
    assert re.search(r"\nMemoryMax=\d+[MG]\n", text)
    # both filter their peers: loopback, link-local and the private ranges, nothing else
    assert "\nIPAddressDeny=any\n" in text
    allow = re.search(r"\nIPAddressAllow=(.*)\n", text).group(1).split()
    assert allow == ["localhost", "link-local", "10.0.0.0/8", "172.16.0.0/12",
                     "192.168.0.0/16", "fc00::/7"]


def test_udev_rules_match_the_devices():
    rules = (ROOT / "firmware-config/udev/70-mocap-gateway.rules").read_text()
    for vendor in ("03e7", "f182", "2936", "0403", "10c4", "1a86"):
        assert f'ATTRS{{idVendor}}=="{vendor}"' in rules
    assert 'KERNEL=="gpiochip[0-9]*"' in rules and 'SUBSYSTEM=="i2c-dev"' in rules


def _analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed: the units are not verified here")
    return tool


def test_systemd_analyze_verify_passes(installed, tmp_path):
    tool = _analyze()
    if not SYSTEM_UNITS.is_dir():
        pytest.skip(f"{SYSTEM_UNITS} is absent: verify needs the system's own units")
    # a root holding the system's units, ours, and the executables our units name
    root = tmp_path / "root"
    shutil.copytree(SYSTEM_UNITS, root / "usr/lib/systemd/system", symlinks=True)
    for unit in UNITS:
        shutil.copy(installed / "usr/lib/systemd/system" / unit, root / "usr/lib/systemd/system")
    for exe in ("usr/bin/mocap-gateway", "bin/kill"):
        (root / exe).parent.mkdir(parents=True, exist_ok=True)
        (root / exe).write_text("#!/bin/sh\n")
        (root / exe).chmod(0o755)
    result = subprocess.run([tool, "verify", f"--root={root}", *UNITS], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0 and not result.stderr.strip(), result.stderr


@pytest.mark.parametrize("unit, limit", [("mocap-decoder.service", 3.0),
                                         ("mocap-gateway.service", 5.0)])
def test_exposure_is_within_the_budget(unit, limit):
    tool = _analyze()
    result = subprocess.run([tool, "security", "--offline=yes", str(ROOT / "services" / unit)],
                            capture_output=True, text=True, timeout=60)
    match = re.search(r"Overall exposure level for \S+: ([\d.]+)", result.stdout)
    assert match, result.stdout + result.stderr
    assert float(match.group(1)) <= limit
