"""UDP transport of stream datagrams: a connected sender and a batch-reading receiver."""

from __future__ import annotations

import ctypes
import errno
import os
import select
import socket
import struct
from collections.abc import Callable

#: The largest datagram a receiver accepts by default (a stream decoder's receiver is given
#: the wire's ``params.MAX_DATAGRAM_BYTES``).
MAX_DATAGRAM = 65535


def parse_address(text: str, *, default_host: str = "") -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) into ``(host, port)``; raises ``ValueError``."""
    host, sep, port = text.rpartition(":")
    if not sep:
        raise ValueError(f"{text!r} is not HOST:PORT")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    number = int(port)
    if not 0 <= number <= 65535:
        raise ValueError(f"port {number} is outside 0..65535")
    return host or default_host, number


def resolve(host: str, port: int, kind: int = socket.SOCK_DGRAM) -> tuple[int, tuple]:
    """``(family, sockaddr)`` of the first address ``host`` resolves to."""
    info = socket.getaddrinfo(host or None, port, type=kind, flags=socket.AI_PASSIVE)
    family, _, _, _, sockaddr = info[0]
    return family, sockaddr


#: ``<asm-generic/socket.h>`` (x86-64 and arm64 alike); Python's socket module lacks it
SO_ATTACH_REUSEPORT_CBPF = 51
#: a steering program's verdict for "no index": the kernel falls back to its 4-tuple hash
NO_INDEX = 0xFFFFFFFF


def reuseport_group(listen: str, count: int, receive_buffer_bytes: int = 1 << 20
                    ) -> list[socket.socket]:
    """``count`` UDP sockets bound to ``listen`` in one ``SO_REUSEPORT`` group, in bind order
    (the kernel's index of each in the group).  Port 0 binds the first to a free port and the
    rest to the same.  Raises ``OSError`` (none is left open), ``EADDRINUSE`` also when the
    port is another group's."""
    host, port = parse_address(listen)
    family, address = resolve(host, port)
    if port:  # a plain bind first: another group on the port (a second decoder of the same
        # user, say) would let ours join it and share its datagrams; this way it is EADDRINUSE
        with socket.socket(family, socket.SOCK_DGRAM) as probe:
            probe.bind(address)
    group: list[socket.socket] = []
    try:
        for _ in range(count):
            sock = socket.socket(family, socket.SOCK_DGRAM)
            group.append(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            try:  # asked before bind, so datagrams queue for a worker that is restarting
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
            except OSError:
                pass
            sock.bind(address)
            address = sock.getsockname()  # port 0: the rest join the port the first got
    except OSError:
        for sock in group:
            sock.close()
        raise
    return group


def steering_program(count: int, rules: list[tuple[int, int]]) -> list[tuple[int, int, int, int]]:
    """A classic BPF program for ``SO_ATTACH_REUSEPORT_CBPF`` choosing the socket of a UDP
    datagram by its index in the group (the program sees the payload from offset 0).
    ``rules`` are ``(magic, offset)``: a datagram whose first 2 bytes (big-endian) are
    ``magic`` goes to ``u32 at offset % count``; anything else, or too short to hold that
    word, to :data:`NO_INDEX` (the kernel's hash).  Instructions as ``(code, jt, jf, k)``,
    jumps relative to the next instruction, as ``<linux/filter.h>`` has them."""
    if not 0 < count < 1 << 16 or not rules:
        raise ValueError("a steering program needs 1..65535 sockets and a rule")
    ld_len, ldh_abs, ld_abs = 0x80, 0x28, 0x20  # BPF_LD|BPF_W|BPF_LEN; |BPF_H|BPF_ABS; BPF_W
    jge, jeq, ja, mod_k, ret_a, ret_k = 0x35, 0x15, 0x05, 0x94, 0x16, 0x06
    per_rule = 6
    modulo = per_rule * len(rules)  # "A %= count", then "return A", then "return NO_INDEX"
    no_index = modulo + 2
    program = []
    for k, (magic, offset) in enumerate(rules):
        at = per_rule * k
        refused = at + per_rule if k + 1 < len(rules) else no_index
        program += [
            (ld_len, 0, 0, 0),                                     # A = length
            (jge, 0, refused - (at + 2), max(offset + 4, 2)),      # too short for this rule
            (ldh_abs, 0, 0, 0),                                    # A = u16 at 0
            (jeq, 0, refused - (at + 4), magic & 0xFFFF),          # not this magic
            (ld_abs, 0, 0, offset),                                # A = u32 at offset
            (ja, 0, 0, modulo - (at + 6)),
        ]
    return program + [(mod_k, 0, 0, count), (ret_a, 0, 0, 0), (ret_k, 0, 0, NO_INDEX)]


def attach_steering(sock: socket.socket, program: list[tuple[int, int, int, int]]) -> None:
    """Attach a :func:`steering_program` to the ``SO_REUSEPORT`` group ``sock`` is bound in
    (any member will do; a setsockopt, no ``bpf()`` call, unprivileged).  Raises ``OSError``
    (a kernel before 4.5, or a socket bound without ``SO_REUSEPORT``)."""
    instructions = (ctypes.c_uint8 * (8 * len(program)))()
    for k, (code, jt, jf, value) in enumerate(program):
        struct.pack_into("=HBBI", instructions, 8 * k, code, jt, jf, value)
    fprog = struct.pack("@HP", len(program), ctypes.addressof(instructions))  # sock_fprog
    sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_REUSEPORT_CBPF, fprog)


#: the most of /proc/net/udp{,6} read for :func:`udp_sockets` (about 150 bytes a socket)
MAX_PROC_NET_BYTES = 4 << 20


def udp_sockets() -> list[list[str]]:
    """This network namespace's UDP sockets, one split line of ``/proc/net/udp`` or ``udp6``
    each (``fields[1]`` the local address, ``fields[9]`` the inode, ``fields[-1]`` the kernel's
    drops); each table read within :data:`MAX_PROC_NET_BYTES`, one that cannot be read (a
    sandbox without /proc/net) left out."""
    rows: list[list[str]] = []
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table, "rb") as handle:
                lines = handle.read(MAX_PROC_NET_BYTES).decode("ascii", "replace").splitlines()
        except OSError:
            continue
        rows += [fields for fields in (line.split() for line in lines[1:]) if len(fields) >= 13]
    return rows


def socket_drops(socks: list[socket.socket]) -> list[int | None]:
    """Datagrams the kernel dropped on each socket (its receive buffer was full), from
    :func:`udp_sockets` by the socket's inode; None where it is not listed."""
    inodes = {}
    for k, sock in enumerate(socks):
        try:
            inodes[str(os.fstat(sock.fileno()).st_ino)] = k
        except OSError:
            pass
    found: list[int | None] = [None] * len(socks)
    for fields in udp_sockets():
        if fields[9] in inodes and fields[-1].isdigit():
            found[inodes[fields[9]]] = int(fields[-1])
    return found


class UdpSender:
    """Sends datagrams to one destination; transient errors are counted, never raised:
    the stream is meant to survive loss, and ICMP port-unreachable (no decoder running yet)
    is just loss."""

    def __init__(self, destination: str, bind: str = "", dscp: int = 0) -> None:
        host, port = parse_address(destination)
        family, self.address = resolve(host, port)
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        if dscp:
            if family == socket.AF_INET6:
                self.sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_TCLASS, dscp << 2)
            else:
                self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_TOS, dscp << 2)
        if bind:
            bind_host, bind_port = parse_address(bind) if ":" in bind else (bind, 0)
            self.sock.bind(resolve(bind_host, bind_port)[1])
        self.datagrams = 0
        self.bytes = 0
        self.errors = 0
        #: Datagrams the host refused to send (EPERM: a firewall rule, or a unit's
        #: IPAddressDeny= that the destination is not allowed by); also in ``errors``.
        self.denied = 0

    def send(self, datagrams: list[bytes]) -> int:
        """Send each datagram; returns how many left the socket."""
        sent = 0
        for datagram in datagrams:
            try:
                self.sock.sendto(datagram, self.address)
            except OSError as exc:
                if exc.errno not in (errno.ECONNREFUSED, errno.ENOBUFS, errno.EAGAIN,
                                     errno.ENETUNREACH, errno.EHOSTUNREACH, errno.EPERM):
                    raise
                self.errors += 1
                self.denied += exc.errno == errno.EPERM
                continue
            sent += 1
            self.bytes += len(datagram)
        self.datagrams += sent
        return sent

    def close(self) -> None:
        self.sock.close()


class UdpReceiver:
    """Receives datagrams on a bound socket (bound here, or passed by socket activation).

    Each read lands in one preallocated buffer; a ``screen`` (``screen(view, nbytes, peer)``
    → keep?) sees it there, so a datagram it refuses (a prefix that is not ours, a key id we
    lack) costs no allocation of its own and never reaches the codec: at line rate the cheap
    drops keep the socket draining.  The screen counts what it refuses."""

    def __init__(self, listen: str | None = None, sock: socket.socket | None = None,
                 receive_buffer_bytes: int = 1 << 20, max_datagram: int = MAX_DATAGRAM,
                 screen: Callable[[memoryview, int, tuple], bool] | None = None) -> None:
        """``max_datagram``: larger datagrams are dropped and counted (``oversized``); each
        read takes one byte more, so the kernel's truncation shows.  ``receive_buffer_bytes``
        is asked for with SO_RCVBUF (the kernel caps it at ``net.core.rmem_max``) and only
        ever grows the buffer: a socket systemd passed with a larger ``ReceiveBuffer=`` keeps
        it."""
        if sock is None:
            if listen is None:
                raise ValueError("UdpReceiver needs a listen address or a socket")
            host, port = parse_address(listen)
            family, address = resolve(host, port)
            sock = socket.socket(family, socket.SOCK_DGRAM)
            sock.bind(address)
        self.sock = sock
        # the kernel reports twice what was asked (its bookkeeping share)
        if sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) < 2 * receive_buffer_bytes:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
            except OSError:
                pass  # the default still works
        #: What the kernel granted (counting its share), for the log.
        self.receive_buffer_bytes = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        sock.setblocking(False)
        self.max_datagram = int(max_datagram)
        self.screen = screen
        self._buffer = bytearray(min(self.max_datagram + 1, 65535))
        self._view = memoryview(self._buffer)
        self.datagrams = 0
        self.bytes = 0
        self.oversized = 0
        self.screened = 0

    @property
    def address(self) -> tuple:
        return self.sock.getsockname()

    def receive(self, timeout: float, limit: int = 1024) -> list[tuple[bytes, tuple]]:
        """Datagrams already queued, waiting up to ``timeout`` s for the first one; those the
        ``screen`` refuses are counted (``screened``) and not returned."""
        out: list[tuple[bytes, tuple]] = []
        screen = self.screen

        def keep(view: memoryview, size: int, peer: tuple) -> bool:
            if screen is not None and not screen(view, size, peer):
                self.screened += 1
                return False
            out.append((bytes(view[:size]), peer))
            return True

        self.drain(timeout, keep, limit)
        return out

    def drain(self, timeout: float, handle: Callable[[memoryview, int, tuple], bool],
              limit: int = 1024) -> int:
        """Hand each queued datagram to ``handle(view, nbytes, peer)`` in the receive buffer
        (valid only during the call: nothing is allocated per datagram), waiting up to
        ``timeout`` s for the first; at most ``limit`` reads (dropped ones count too).
        ``handle`` says whether it took the datagram; those are counted in ``datagrams`` and
        ``bytes`` and their number returned."""
        ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout))
        if not ready:
            return 0
        read, buffer, view, largest = self.sock.recvfrom_into, self._buffer, self._view, \
            self.max_datagram
        handled = taken = 0
        for _ in range(limit):
            try:
                size, peer = read(buffer)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                if exc.errno == errno.ECONNREFUSED:
                    continue
                raise
            if size > largest:
                self.oversized += 1
                continue
            if handle(view, size, peer):
                handled += 1
                taken += size
        self.datagrams += handled
        self.bytes += taken
        return handled

    def close(self) -> None:
        self.sock.close()
