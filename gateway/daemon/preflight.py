"""What a service proves about its config before it serves: the same calls for ``run --check``
/ ``decode --check`` (also the units' ``ExecReload``), the service's own start and a reload,
so the check accepts exactly what the service accepts.

Beyond the file's own validation (``gateway.config``): every address resolves, a local one
(``listen``, ``bind``) is an address of this host, a file-backed source opens and the
``[stream]`` settings fit its skeleton.  Nothing here takes a port a running service holds
(the check runs beside it on reload): a port that is busy is the one thing only the start
itself can find, and it reports it in one line too."""

from __future__ import annotations

import inspect
import os
import socket

from gateway.config import (
    ConfigError,
    DecoderConfig,
    GatewayConfig,
    backend_parameters,
    checked_address,
)
from gateway.errors import GatewayError

#: Sources that read files (no hardware): a check opens them, so a missing or unreadable
#: recording, or a stream its skeleton cannot carry, is found before the service starts.
FILE_SOURCES = ("replay", "capture")


def check_address(path: str, where: str, text: str, *, local: bool,
                  zero_port: bool = False) -> int:
    """``text`` as HOST:PORT that resolves; ``local``: to an address this host can bind
    (checked on port 0, so a running service's port is never taken).  Returns the address
    family it resolves to."""
    try:
        host, port = checked_address(text, zero_port=zero_port)
    except ValueError as exc:
        raise ConfigError(path, f"{where} = {text!r}: expected HOST:PORT ({exc})") from None
    try:
        info = socket.getaddrinfo(host or None, port, type=socket.SOCK_DGRAM,
                                  flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        reason = getattr(exc, "strerror", None) or exc
        raise ConfigError(path, f"{where} = {text!r}: host {host!r} does not resolve "
                                f"({reason})") from None
    family, _, _, _, sockaddr = info[0]
    if not local:
        return family
    probe = socket.socket(family, socket.SOCK_DGRAM)
    try:
        probe.bind((sockaddr[0], 0, *sockaddr[2:]))
    except OSError as exc:
        raise ConfigError(path, f"{where} = {text!r}: {host!r} is not an address of this "
                                f"host ({exc.strerror or exc})") from None
    finally:
        probe.close()
    return family


def check_backend_settings(config: GatewayConfig) -> None:
    """Every setting the configured source cannot do without is given."""
    kind = config.source.kind
    params = backend_parameters(kind)
    missing = [name for name, p in params.items()
               if p.default is inspect.Parameter.empty and name not in config.source.backend]
    if missing:
        raise ConfigError(config.path, f"[source.{kind}] {missing[0]}: required (the {kind} "
                                       "source has no default for it)")


def check_gateway_network(config: GatewayConfig) -> None:
    path, network = config.path, config.network
    family = check_address(path, "[network] destination", network.destination, local=False)
    if network.bind:
        bind = network.bind if ":" in network.bind else f"{network.bind}:0"
        if check_address(path, "[network] bind", bind, local=True, zero_port=True) != family:
            raise ConfigError(path, f"[network] bind = {network.bind!r}: not of the address "
                                    f"family of destination {network.destination!r} (IPv4 "
                                    "and IPv6 do not mix on one socket)")
    if config.gait.events_to:
        check_address(path, "[gait] events_to", config.gait.events_to, local=False)


def probe_source(config: GatewayConfig, source, fit_stream) -> None:
    """Open a file-backed ``source`` and build an encoder for its skeleton with
    ``fit_stream(skeleton, fps)``; live sources are not opened (that is hardware), but a
    skeleton they know before opening is still fitted."""
    kind = config.source.kind
    if kind in FILE_SOURCES:
        try:
            source.open()
        except GatewayError as exc:
            raise ConfigError(config.path, f"[source.{kind}] path = "
                                           f"{config.source.backend.get('path')!r}: {exc}"
                              ) from None
        try:
            fit_stream(source.skeleton, source.nominal_fps)
        finally:
            source.close()
        return
    try:
        skeleton, fps = source.skeleton, source.nominal_fps
    except GatewayError:
        return  # known once the device is open
    if fps and fps > 0:
        fit_stream(skeleton, fps)


def check_decoder(config: DecoderConfig, *, activated: bool | None = None) -> DecoderConfig:
    """The decoder's start, reload and ``decode --check``: the key file, the addresses.

    ``activated``: whether systemd passed the sockets (then ``[network] listen`` is not used);
    by default read from ``LISTEN_FDS``, which is only set before the sockets are taken."""
    from gateway.stream.authlink import load_key

    load_key(config.auth.key_file)  # a key file others can read is refused
    if activated is None:
        activated = bool(os.environ.get("LISTEN_FDS"))
    if not activated:
        check_address(config.path, "[network] listen", config.network.listen, local=True,
                      zero_port=True)
    if config.forward.enabled:
        check_address(config.path, "[forward] destination", config.forward.destination,
                      local=False)
    return config
