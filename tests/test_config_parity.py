"""``run --check`` / ``decode --check`` accept exactly what the services accept.

Each shipped TOML is mutated one value at a time across its bounds (and to the wrong type,
bad addresses, missing files); for every variant the command-line check and the service's own
start (``run_gateway``'s validation, then the service for its first frames; the decoder's
validation, then its socket) must agree, and a refusal is one ``GatewayError`` line, exit 2."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import socket
import tomllib
import typing
from pathlib import Path

import pytest

from gateway.cli import main
from gateway.config import (
    DecoderConfig,
    GatewayConfig,
    load_decoder_config,
    load_gateway_config,
)
from gateway.daemon.decoder import DecoderService
from gateway.daemon.gateway import GatewayService, load_checked
from gateway.daemon.preflight import check_decoder
from gateway.errors import GatewayError
from gateway.formats import read_bvh, write_bvh
from gateway.stream.transport import UdpReceiver

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "firmware-config"
CLIP = SHIPPED / "clips" / "cmu_60_01_short.bvh"

BAD_ADDRESSES = ["h:p:1", "127.0.0.1:0", "127.0.0.1:70000", "127.0.0.1", "no-such-host.invalid:9",
                 "127.0.0.1:x", "[::1]:0"]  # no fixed port: other suites may run beside


def to_toml(data: dict) -> str:
    """A TOML text of ``data`` (tables of scalars, one level of sub-tables)."""
    def scalar(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        return repr(v)

    out = []

    def table(name, items):
        out.append(f"[{name}]")
        subs = {}
        for key, value in items.items():
            if isinstance(value, dict):
                subs[key] = value
            else:
                out.append(f"{key} = {scalar(value)}")
        for key, value in subs.items():
            table(f"{name}.{key}", value)

    for name, items in data.items():
        table(name, items)
    return "\n".join(out) + "\n"


def _specs(config_cls: type) -> dict[str, dict[str, tuple[type, object]]]:
    sections = {}
    for f in dataclasses.fields(config_cls):
        if f.name == "path":
            continue
        cls = typing.get_type_hints(config_cls)[f.name]
        hints = typing.get_type_hints(cls)
        sections[f.name] = {o.name: (hints[o.name], o.metadata["spec"])
                            for o in dataclasses.fields(cls) if "spec" in o.metadata}
    return sections


def mutations(section: str, key: str, kind: type, spec) -> list[object]:
    """Values across ``key``'s bounds: at and beyond each bound, the wrong type."""
    values: list[object] = ["not a value" if kind is not str else 7]
    if kind in (int, float):
        step = 1 if kind is int else 1e-3
        low = spec.minval if spec.minval is not None else spec.above
        if low is not None:
            values += [kind(low), kind(low - step)]
        if spec.maxval is not None:
            values += [kind(spec.maxval), kind(spec.maxval + step)]
    elif kind is str and spec.choices:
        values += ["nonsense", spec.choices[-1]]
    elif kind is str and key in ("destination", "listen", "events_to", "bind"):
        values += BAD_ADDRESSES
    elif kind is bool:
        values += [True, False]
    return values


def variants(shipped: dict, config_cls: type, extra: dict):
    for section, keys in _specs(config_cls).items():
        for key, (kind, spec) in keys.items():
            for value in mutations(section, key, kind, spec):
                data = json.loads(json.dumps(shipped))
                data.setdefault(section, {})[key] = value
                yield f"[{section}] {key} = {value!r}", data
    for label, data in extra(shipped):
        yield label, data


def gateway_extra(shipped: dict):
    for path in ("missing.bvh", ".", str(ROOT / "pyproject.toml")):
        data = json.loads(json.dumps(shipped))
        data["source"]["replay"]["path"] = path
        yield f"[source.replay] path = {path!r}", data
    for budget in (500.0, 3000.0, 12000.0):  # 12000: fits; the others do not
        data = json.loads(json.dumps(shipped))
        data["stream"]["budget"] = budget
        yield f"[stream] budget = {budget}", data
    data = json.loads(json.dumps(shipped))
    del data["source"]["replay"]["path"]
    yield "[source.replay] without path", data


def run_cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
    return code, err.getvalue()


def gateway_service_verdict(path: Path) -> str | None:
    """``run_gateway``'s start, bounded to the first frames: None if it serves, else the
    error it stops with (anything but a GatewayError fails the test: a traceback)."""
    try:
        config = load_checked(str(path))
        service = GatewayService(config)
        service.sender = service._new_sender(config)
        try:
            for _ in range(3):
                if not service.step() or service.frames.count:
                    break
            return None
        finally:
            service._end_stream()
            service._close_source()
            service.sender.close()
    except GatewayError as exc:
        return str(exc)


def decoder_service_verdict(path: Path) -> str | None:
    try:
        config = check_decoder(load_decoder_config(path))
        service = DecoderService(config)
        try:
            service.step(timeout=0)
        finally:
            service.outputs.close()  # a [view] variant's server thread and port
            service.receiver.close()
        return None
    except GatewayError as exc:
        return str(exc)


@pytest.fixture
def sink():
    receiver = UdpReceiver("127.0.0.1:0")
    yield receiver
    receiver.close()


def _agree(tmp_path, command, label, data, service_verdict):
    path = tmp_path / f"{command}.toml"
    path.write_text(to_toml(data))
    code, err = run_cli([command, "--config", str(path), "--check"])
    verdict = service_verdict(path)
    assert code == (0 if verdict is None else 2), (label, code, err, verdict)
    if code:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (label, err)
    return code


def short_clip(tmp_path: Path) -> Path:
    """The bundled clip's first 16 frames (the checks read it several times per variant)."""
    motion = read_bvh(CLIP)
    path = tmp_path / "short.bvh"
    write_bvh(motion.with_channels(motion.channels[:16]), path)
    return path


def with_key(shipped: dict, tmp_path: Path) -> dict:
    """The shipped [auth] names a key file beside the config: make one for the test."""
    if shipped.get("auth", {}).get("key_file"):
        key = tmp_path / "link.key"
        if not key.exists():
            assert run_cli(["keygen", "-o", str(key)])[0] == 0
        shipped["auth"]["key_file"] = str(key)
    return shipped


def test_gateway_check_and_service_agree_on_every_mutation(tmp_path, sink):
    shipped = with_key(tomllib.loads((SHIPPED / "gateway.toml").read_text()), tmp_path)
    shipped["source"]["replay"]["path"] = str(short_clip(tmp_path))
    shipped["network"]["destination"] = f"127.0.0.1:{sink.address[1]}"
    shipped["clips"]["directory"] = str(tmp_path / "clips")  # not ./clips of the test run
    refused = {}
    for label, data in variants(shipped, GatewayConfig, gateway_extra):
        refused[label] = _agree(tmp_path, "run", label, data, gateway_service_verdict)
    # the reference: what must be refused whatever the code does
    for label in ("[network] destination = '127.0.0.1:0'", "[network] destination = 'h:p:1'",
                  "[source.replay] path = 'missing.bvh'", "[stream] budget = 3000.0",
                  "[source.replay] without path", "[stream] budget = 500.0"):
        assert refused[label] == 2, label
    assert refused["[stream] budget = 12000.0"] == 0 and refused["[log] level = 'error'"] == 0


def decoder_extra(shipped: dict):
    return []


def test_decoder_check_and_service_agree_on_every_mutation(tmp_path):
    shipped = with_key(tomllib.loads((SHIPPED / "decoder.toml").read_text()), tmp_path)
    shipped["network"]["listen"] = "127.0.0.1:0"  # never the real port: tests run in parallel
    shipped.setdefault("view", {})["listen"] = "127.0.0.1:0"  # nor the view's
    shipped["sessions"]["output_dir"] = str(tmp_path / "decoded")
    refused = {}
    for label, data in variants(shipped, DecoderConfig, decoder_extra):
        refused[label] = _agree(tmp_path, "decode", label, data, decoder_service_verdict)
    for label in ("[network] listen = 'h:p:1'", "[forward] destination = '127.0.0.1:0'",
                  "[network] listen = 'no-such-host.invalid:9'"):
        assert refused[label] == 2, label


def test_the_units_failures_exit_2_from_the_service_too(tmp_path, sink):
    """The four cases of the issue, through ``run`` itself (not --check): exit 2, one line."""
    shipped = with_key(tomllib.loads((SHIPPED / "gateway.toml").read_text()), tmp_path)
    shipped["source"]["replay"]["path"] = str(CLIP)
    cases = {"missing clip": ("source", "replay", "path", str(tmp_path / "gone.bvh")),
             "budget": ("stream", None, "budget", 3000.0),
             "destination port 0": ("network", None, "destination", "127.0.0.1:0")}
    for label, (section, sub, key, value) in cases.items():
        data = json.loads(json.dumps(shipped))
        (data[section][sub] if sub else data[section])[key] = value
        path = tmp_path / "g.toml"
        path.write_text(to_toml(data))
        code, err = run_cli(["run", "--config", str(path)])
        assert code == 2 and len(err.strip().splitlines()) == 1, (label, err)
    decoder = tmp_path / "d.toml"
    decoder.write_text('[network]\nlisten = "h:p:1"\n')
    code, err = run_cli(["decode", "--config", str(decoder)])
    assert code == 2 and "[network] listen" in err and len(err.strip().splitlines()) == 1


def test_every_shipped_file_loads(tmp_path):
    load_gateway_config(SHIPPED / "gateway.toml")
    load_decoder_config(SHIPPED / "decoder.toml")


def test_a_socket_activated_decoder_reloads_without_checking_the_listen_it_does_not_use(
        tmp_path, monkeypatch):
    """systemd chose the address; ``LISTEN_FDS`` is gone once the sockets are taken, so a reload
    must not fall back to checking ``[network] listen`` (a bound decoder still does)."""
    from gateway.config import load_decoder_config as load
    from gateway.testing.harness import decoder_toml

    path = tmp_path / "decoder.toml"
    path.write_text(decoder_toml(0, tmp_path / "out", idle=7.0))
    config = check_decoder(load(path))
    # an address of no interface here: refused where the decoder binds it
    path.write_text(decoder_toml(0, tmp_path / "out", idle=3.0,
                                 extra="[auth]\nallow_unauthenticated = true\n")
                    .replace("127.0.0.1:0", "192.0.2.1:0"))
    monkeypatch.delenv("LISTEN_FDS", raising=False)
    with pytest.raises(GatewayError, match=r"192\.0\.2\.1.*not an address of this host"):
        check_decoder(load(path))
    assert check_decoder(load(path), activated=True).network.listen == "192.0.2.1:0"
    for activated in (True, False):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        service = DecoderService(config, sock=sock if activated else None,
                                 reload=lambda: load(path))
        try:
            service._apply_reload()
            assert service.config.sessions.idle_timeout_s == (3.0 if activated else 7.0)
        finally:
            service.outputs.close()
            service.receiver.close()
            sock.close()
