"""Config files: typed, bounded, and every key accounted for."""

from __future__ import annotations

from pathlib import Path

import pytest

from gateway.cli import main
from gateway.config import (
    ConfigError,
    checked_address,
    load_decoder_config,
    load_gateway_config,
    parse_address,
    parse_decoder_config,
    parse_gateway_config,
)

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware-config"


def test_shipped_defaults_load_and_match_the_dataclass_defaults():
    gateway = load_gateway_config(FIRMWARE / "gateway.toml")
    assert gateway.stream == parse_gateway_config({}).stream
    assert gateway.network == parse_gateway_config({}).network
    assert Path(gateway.source.backend["path"]).is_file()  # relative to the config file
    assert gateway.source.backend["fps"] == 30.0
    decoder = load_decoder_config(FIRMWARE / "decoder.toml")
    # the defaults listen beyond loopback, which without a key must be asked for
    defaults = parse_decoder_config({"auth": {"allow_unauthenticated": True}})
    assert decoder.sessions == defaults.sessions
    assert decoder.network == defaults.network
    # secure by default: both shipped files seal with the key beside them
    assert decoder.auth.key_file == gateway.auth.key_file == str(FIRMWARE / "link.key")
    assert decoder.auth.encrypt and gateway.auth.encrypt


@pytest.mark.parametrize("data, message", [
    ({"stream": {"interleave": 30}}, "[stream] unknown key 'interleave'; allowed keys: method"),
    ({"stream": {"interleave_window": "30"}}, "[stream] interleave_window = '30': expected an"
                                              " integer"),
    ({"stream": {"interleave_window": True}}, "expected an integer"),
    ({"stream": {"interleave_window": 0}}, "interleave_window = 0: must be between 1 and 600"),
    ({"stream": {"method": "fec"}}, "method = 'fec': expected one of 'simple', 'interleaved'"),
    ({"stream": {"method": "ildpc", "syndrome_offset": 40}},
     "syndrome_offset = 40: must be at most interleave_window (30)"),
    ({"source": {"speed": 0}}, "[source] speed = 0: must be greater than 0.0"),
    ({"source": {"kind": "kinect"}}, "[source] kind = 'kinect': expected one of"),
    ({"source": {"replay": {"path": "x.bvh", "rate": 3}}}, "[source.replay] unknown key 'rate'"
                                                           "; allowed keys: path, asf, fps, loop"),
    ({"source": {"kinect": {}}}, "unknown section [source.kinect]"),
    ({"network": {"destination": "localhost"}}, "[network] destination = 'localhost': expected"
                                                " HOST:PORT"),
    ({"network": {"dscp": 64}}, "dscp = 64: must be between 0 and 63"),
    ({"board": {"led_line": 2048}}, "[board] led_line = 2048: must be between 0 and 1023"),
    ({"clips": {"quota": 1}}, "[clips] unknown key 'quota'"),
    ({"streams": {}}, "unknown section [streams]; allowed sections: [source], [stream]"),
    ({"stream": 3}, "[stream] must be a table"),
])
def test_gateway_config_errors_name_file_key_and_allowed_values(data, message):
    with pytest.raises(ConfigError) as info:
        parse_gateway_config(data, "/etc/mocap-gateway/gateway.toml")
    assert str(info.value).startswith("/etc/mocap-gateway/gateway.toml: ")
    assert message in str(info.value)


def test_decoder_config_errors():
    with pytest.raises(ConfigError, match=r"\[sessions\] max_streams = 0: must be between 1"):
        parse_decoder_config({"sessions": {"max_streams": 0}}, "d.toml")
    with pytest.raises(ConfigError, match=r"unknown section \[source\]"):
        parse_decoder_config({"source": {}}, "d.toml")


def test_ints_are_accepted_where_floats_are_expected_and_paths_resolve(tmp_path):
    config = tmp_path / "g.toml"
    config.write_text('[source]\nspeed = 2\n[source.replay]\npath = "clip.bvh"\n'
                      '[clips]\ndirectory = "clips"\n')
    settings = load_gateway_config(config)
    assert settings.source.speed == 2.0 and isinstance(settings.source.speed, float)
    assert settings.source.backend["path"] == str(tmp_path / "clip.bvh")
    assert settings.clips.directory == str(tmp_path / "clips")


def test_toml_syntax_error_names_the_file(tmp_path):
    config = tmp_path / "g.toml"
    config.write_text("[stream\n")
    with pytest.raises(ConfigError, match=r"g\.toml: not valid TOML: .*line 1"):
        load_gateway_config(config)


def test_cli_prints_one_line_and_exits_2(tmp_path, capsys):
    config = tmp_path / "decoder.toml"
    config.write_text("[sessions]\nidle_timeout_s = -1\n")
    assert main(["decode", "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"mocap-gateway decode: error: {config}: [sessions] idle_timeout_s = -1: "
                   "must be greater than 0.0 and at most 86400.0"]


def test_parse_address():
    assert parse_address("127.0.0.1:9870") == ("127.0.0.1", 9870)
    assert parse_address("[::1]:5") == ("::1", 5)
    for bad in ("host", "h:99999", "h:x", "h:p:1", "h: 9"):
        with pytest.raises(ValueError):
            checked_address(bad)
    assert checked_address("h:0") == ("h", 0)
    with pytest.raises(ValueError, match="port 0"):
        checked_address("h:0", zero_port=False)


def test_wire_format_limits_of_the_codec_are_config_errors_too(fixtures):
    from gateway.daemon.gateway import check_config

    clip = str(fixtures / "12_03_short.bvh")
    config = parse_gateway_config({"source": {"replay": {"path": clip}},
                                   "stream": {"method": "ildpc", "syndrome_bits": 50}},
                                  "g.toml")
    with pytest.raises(ConfigError, match=r"^g\.toml: \[stream\]: .*syndrome_bits=50"):
        check_config(config)
    missing = parse_gateway_config({"source": {"replay": {"path": "/nonexistent.bvh"}}},
                                   "g.toml")
    # the check opens a file-backed source, as the start does (issue 23: --check said OK)
    with pytest.raises(ConfigError, match=r"^g\.toml: \[source\.replay\] path = "
                                          r"'/nonexistent\.bvh': .*No such file"):
        check_config(missing)


@pytest.mark.parametrize("key, value, expected", [
    ("loop", "yes", "[source.replay] loop = 'yes': expected true or false"),
    ("fps", "30", "[source.replay] fps = '30': expected a number"),
    ("fps", True, "[source.replay] fps = True: expected a number"),
    ("path", 3, "[source.replay] path = 3: expected a string"),
])
def test_backend_settings_are_type_checked_from_the_constructor(key, value, expected):
    settings = {"path": "clip.bvh", key: value}
    with pytest.raises(ConfigError) as info:
        parse_gateway_config({"source": {"replay": settings}}, "g.toml")
    assert expected in str(info.value)


def test_stream_defaults_to_v3_and_the_low_latency_preset_applies():
    """v3 is the default wire format everywhere one is named: the parameters, ``[stream]``,
    the shipped gateway.toml, the ``default`` preset and ``simulate``; v2 stays selectable."""
    import argparse
    import tomllib

    from gateway.commands import simulate
    from gateway.daemon import codec
    from gateway.stream.params import DEFAULT_METHOD, StreamParams

    default = codec.stream_params(parse_gateway_config({}).stream)
    assert DEFAULT_METHOD == "v3" and StreamParams().method == "v3"
    assert default.method == "v3" and default.budget == 0  # automatic
    assert StreamParams.preset("default").method == "v3"
    shipped = tomllib.loads((FIRMWARE / "gateway.toml").read_text())
    assert shipped["stream"]["method"] == "v3"
    parser = argparse.ArgumentParser()
    simulate.register(parser.add_subparsers())
    assert parser.parse_args(["simulate", "clip.bvh"]).method == "v3"
    assert codec.stream_params(parse_gateway_config(
        {"stream": {"method": "v2"}}).stream).method == "v2"
    low = codec.stream_params(parse_gateway_config(
        {"stream": {"preset": "low-latency", "budget": 20000}}).stream)
    assert (low.method, low.interleave_window, low.lookahead, low.budget) == ("v2", 5, 2, 20000)
    with pytest.raises(ConfigError, match="preset = 'fast': expected one of"):
        parse_gateway_config({"stream": {"preset": "fast"}}, "g.toml")


def test_a_budget_the_skeleton_cannot_fit_stops_the_gateway_naming_the_file(fixtures, tmp_path,
                                                                          capsys):
    config = tmp_path / "gateway.toml"
    config.write_text(f'[source.replay]\npath = "{fixtures / "cmu_60_01_short.bvh"}"\n'
                      '[stream]\nbudget = 5000.0\n[network]\ndestination = "127.0.0.1:9"\n')
    assert main(["run", "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"{config}: [stream]: stream parameter budget=5000: this skeleton needs" in err


def test_stream_section_bounds_and_defaults_are_the_stream_parameters_own():
    """One schema: ``[stream]`` accepts exactly what StreamParams accepts, at its defaults."""
    import dataclasses

    from gateway.config import StreamSettings
    from gateway.stream.params import LIMITS, StreamParams, StreamParamsError

    params = {f.name: f.default for f in dataclasses.fields(StreamParams)}
    for f in dataclasses.fields(StreamSettings):
        if f.name in LIMITS:
            spec = f.metadata["spec"]
            assert (spec.minval, spec.maxval) == LIMITS[f.name], f.name
            assert f.default == params[f.name], f.name
    for name, (low, high) in LIMITS.items():
        for edge, outside in ((low, -1), (high, 1)):
            value = type(params[name])(edge)
            beyond = value + (outside if isinstance(value, int) else outside / 2)
            parse_gateway_config({"stream": {name: value}})  # the edge is allowed by both
            StreamParams(method="simple", **{name: value})
            with pytest.raises(ConfigError, match=f"{name} = "):
                parse_gateway_config({"stream": {name: beyond}})
            with pytest.raises(StreamParamsError):
                StreamParams(method="simple", **{name: beyond})
