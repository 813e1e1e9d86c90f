"""Fuzzer: millions of mutated and random datagrams into stream decoders, joined to real streams
or fresh.

Each stream method (``gateway.stream.METHODS``: whatever the stream header may announce) gets a
real stream of ``tests/fixtures/cmu_60_01_short.bvh``. The stream's own datagrams flow in order
while hostile ones are mixed in: random bytes, truncations, bit flips, wrong lengths, huge
fragment counts, wrong versions and types, forged header fields and checksum-valid garbage
bodies, replays, forged END_OF_STREAMs (the stream's id, any count up to its real one). With
``--key FILE`` every datagram goes through ``auth.Opener`` first, and the hostile mix adds
envelope forgeries, replays of sealed datagrams and authentic garbage (mutated stream datagrams
sealed with the real key, i.e. a compromised sender).

Structure-aware classes (``--classes``, ``CLASSES``) go where mutations of a joined stream
cannot: into FRESH decoders, under a table of at most 64 of them sharing the service's byte
budgets and decode work per step (``gateway.daemon.decoder.STEP_CELLS``), like the decoder
service: forged stream headers (valid CRC, extreme but parseable parameters: skeletons up to
and past the bounds, fps from 10⁻⁶ to 10⁹, windows, lookahead, translation step 0, inflation
bombs) followed by data of a real encoder for that header and frame indices and ENDs far
ahead; header parts out of order, repeated, conflicting and incomplete; ENDs of streams never
joined; datagrams larger than the wire's maximum; many stream ids at once.  Per class: peak
RSS (``getrusage``) and the slowest step (1024 datagrams and a grant to every live decoder).

A crash is an exception escaping ``Opener.open``/``StreamDecoder.feed``/``finish``, a datagram
the decoder counted as ``malformed_internal`` (its own last-resort catch), or an ERROR it
logged. Every datagram fed must show up in exactly one ``datagram_outcomes()`` bucket.

    .venv/bin/python -m tools.fuzz_decoder --count 1000000 [--key FILE] [--json]
    .venv/bin/python -m tools.fuzz_decoder --classes all --class-count 1000000
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import random  # noqa: E402
import resource  # noqa: E402
import struct  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gateway import auth  # noqa: E402
from gateway.daemon.decoder import STEP_CELLS  # noqa: E402
from gateway.formats import read_bvh  # noqa: E402
from gateway.formats.bvh import parse_bvh  # noqa: E402
from gateway.stream import METHODS, StreamParams, packet  # noqa: E402
from gateway.stream import params as bounds  # noqa: E402
from gateway.stream.decoder import (  # noqa: E402
    DESCRIPTION_REASONS,
    ByteBudget,
    StreamDecoder,
)
from gateway.stream.encoder import StreamEncoder  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

CLIP = ROOT / "tests" / "fixtures" / "cmu_60_01_short.bvh"
#: one real datagram in this many by default, the rest hostile
REAL_EVERY = 25
#: header fields a forger may set: (offset, struct format)
FIELDS = [(2, ">B"), (3, ">B"), (4, ">I"), (8, ">I"), (12, ">I"), (16, ">H")]
MUTATIONS = ("random", "truncate", "bit_flip", "wrong_length", "huge_count", "wrong_version",
             "wrong_type", "forged_field", "garbage_body", "forged_fragment", "replay",
             "forged_end")
ENVELOPE_MUTATIONS = ("env_random", "env_flip", "env_truncate", "env_key_id", "env_mode",
                      "env_replay", "authentic_garbage")


def real_stream(method: str, stream_id: int) -> list[bytes]:
    motion = read_bvh(CLIP)
    params = StreamParams(method=method, interleave_window=20, syndrome_offset=8, lookahead=10)
    encoder = StreamEncoder(motion.skeleton, motion.fps, params, stream_id=stream_id, seed=1)
    return [d for frame in motion.channels for d in encoder.push(frame)] + encoder.flush()


class Mutator:
    """Hostile datagrams derived from a pool of real ones."""

    def __init__(self, pool: list[bytes], rng: random.Random) -> None:
        self.pool = pool
        self.rng = rng
        # the stream's own END_OF_STREAM (its last datagram): forged ends copy its wire version
        self.end_datagram = pool[-1]
        self.end = packet.parse(self.end_datagram)
        assert isinstance(self.end, packet.EndOfStream), "the pool must end with its END"

    def make(self, kind: str) -> bytes:
        rng = self.rng
        base = bytearray(rng.choice(self.pool))
        if kind == "random":
            return rng.randbytes(rng.randrange(0, 600))
        if kind == "truncate":
            return bytes(base[:rng.randrange(0, len(base))])
        if kind == "bit_flip":
            for _ in range(rng.randrange(1, 9)):
                bit = rng.randrange(len(base) * 8)
                base[bit // 8] ^= 1 << (bit % 8)
            return bytes(base)
        if kind == "wrong_length":
            if rng.random() < 0.5:
                base += rng.randbytes(rng.randrange(1, 40))
            else:
                del base[rng.randrange(packet.HEADER_SIZE, len(base)):]
            return packet.reseal(base)
        if kind == "huge_count":
            base[16:18] = struct.pack(">H", rng.choice([0xFFFF, 0x8000, 0, rng.randrange(65536)]))
            return packet.reseal(base)
        if kind == "wrong_version":
            base[2] = rng.choice([0, 2, 3, 255, rng.randrange(256)])
            return packet.reseal(base)
        if kind == "wrong_type":
            base[3] = rng.randrange(256)
            return packet.reseal(base)
        if kind == "forged_field":
            for _ in range(rng.randrange(1, 4)):
                offset, fmt = rng.choice(FIELDS)
                size = struct.calcsize(fmt)
                if fmt == ">I" and rng.random() < 0.5:  # near the real value: reaches deeper
                    old = struct.unpack_from(fmt, base, offset)[0]
                    value = (old + rng.randrange(-200, 200)) % 2**32
                else:
                    value = rng.randrange(2 ** (8 * size))
                struct.pack_into(fmt, base, offset, value)
            return packet.reseal(base)
        if kind == "garbage_body":
            return packet.reseal(bytes(base[:packet.HEADER_SIZE])
                          + rng.randbytes(max(0, len(base) - packet.HEADER_SIZE)))
        if kind == "forged_fragment":
            # overwrite bytes inside the body (joint ids, key times, floats, syndromes)
            for _ in range(rng.randrange(1, 6)):
                if len(base) <= packet.HEADER_SIZE:
                    break
                at = rng.randrange(packet.HEADER_SIZE, len(base))
                span = min(len(base) - at, rng.choice([1, 2, 4]))
                base[at:at + span] = rng.choice([b"\xff" * span, b"\0" * span,
                                                 b"\x7f\xc0\0\0"[:span], rng.randbytes(span)])
            return packet.reseal(base)
        if kind == "replay":
            return bytes(base)
        if kind == "forged_end":
            # the stream's own id, a count anywhere up to its real one: an END below what the
            # decoder already holds must be dropped, one above it ends the stream early
            end = self.end
            forged = packet.EndOfStream(end.stream_id, rng.randrange(2**32),
                                        rng.randrange(end.clock + 1), rng.randrange(end.frames))
            return packet.serialize(forged, version=self.end_datagram[2])
        raise ValueError(kind)


class ErrorCount(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.count = 0
        self.first: str | None = None

    def emit(self, record: logging.LogRecord) -> None:
        self.count += 1
        if self.first is None:
            self.first = self.format(record)


def fuzz_method(method: str, count: int, seed: int, key: auth.Key | None,
                real_every: int = REAL_EVERY) -> dict:
    """Feed ``count`` datagrams (real and hostile) to decoders of one method."""
    rng = random.Random(seed)
    stream_id = 0x5EED0000 + METHODS.index(method)
    stream = real_stream(method, stream_id)
    mutator = Mutator(stream, rng)
    kinds = list(MUTATIONS) + (list(ENVELOPE_MUTATIONS) if key else [])
    made: Counter = Counter()
    drops: Counter = Counter()
    auth_drops: Counter = Counter()
    accepted: Counter = Counter()
    fragments: Counter = Counter()
    escaped = 0
    first_escape = None
    fed = decoders = unaccounted = internal = frames = into_decoders = 0
    sealed_pool: list[bytes] = []
    t0 = time.perf_counter()
    i = 0
    while fed < count:
        decoder = StreamDecoder()
        decoders += 1
        sealer = auth.Sealer(key, encrypt=True) if key else None
        opener = auth.Opener(key) if key else None
        position = 0
        while fed < count and position < len(stream):
            if i % real_every == 0:
                datagram, kind = stream[position], "real"
                position += 1
                frames += len(decoder.pop_ready())  # as a live decoder would
                if sealer:
                    datagram = sealer.seal(datagram)
                    sealed_pool.append(datagram)
                    del sealed_pool[:-64]
            else:
                kind = rng.choice(kinds)
                if kind in ENVELOPE_MUTATIONS:
                    datagram = envelope_mutation(kind, rng, mutator, sealer, sealed_pool, key)
                else:
                    datagram = mutator.make(kind)
                    if sealer and rng.random() < 0.5:
                        datagram = sealer.seal(datagram)  # authentic sender, hostile content
            i += 1
            made[kind] += 1
            fed += 1
            try:
                if opener:
                    payload, reason = opener.open(datagram)
                    if payload is None:
                        auth_drops[reason] += 1
                        continue
                    datagram = payload
                decoder.feed(datagram)
            except Exception as exc:  # noqa: BLE001 - this is what the fuzzer looks for
                escaped += 1
                first_escape = first_escape or f"{kind}: {exc!r}"
        try:
            frames += len(decoder.finish())
        except Exception as exc:  # noqa: BLE001
            escaped += 1
            first_escape = first_escape or f"finish: {exc!r}"
        outcomes = decoder.datagram_outcomes()
        unaccounted += abs(decoder.counters["datagrams"] - sum(outcomes.values()))
        into_decoders += decoder.counters["datagrams"]
        internal += decoder.counters.get("malformed_internal", 0)
        for name, value in outcomes.items():
            if name not in ("data_packets", "end_packets", "header_parts", "pending"):
                drops[name.removeprefix("malformed_")] += value
            else:
                accepted[name] += value
        for name in ("late", "duplicate", "skipped"):  # fragments and frames, not datagrams
            fragments[name] += decoder.counters[name]
    elapsed = time.perf_counter() - t0
    unaccounted += abs(fed - sum(auth_drops.values()) - into_decoders)  # Opener drops the rest
    return {"method": method, "datagrams": fed, "seconds": elapsed, "rate": fed / elapsed,
            "decoders": decoders, "frames_decoded": frames, "escaped": escaped,
            "first_escape": first_escape, "internal": internal, "unaccounted": unaccounted,
            "made": dict(made), "drops": dict(drops), "auth_drops": dict(auth_drops),
            "accepted": dict(accepted), "fragment_counters": dict(fragments)}


def envelope_mutation(kind: str, rng: random.Random, mutator: Mutator, sealer: auth.Sealer,
                      sealed: list[bytes], key: auth.Key) -> bytes:
    if kind in ("env_flip", "env_truncate", "env_key_id", "env_mode") or not sealed:
        # a fresh counter, so the replay window does not refuse it before authentication does
        base = bytearray(sealer.seal(rng.choice(mutator.pool)))
    else:
        base = bytearray(rng.choice(sealed))
    if kind == "env_random":
        return (auth.MAGIC + bytes([auth.VERSION]) if rng.random() < 0.5 else b"") + \
            rng.randbytes(rng.randrange(0, 600))
    if kind == "env_flip":
        bit = rng.randrange(len(base) * 8)
        base[bit // 8] ^= 1 << (bit % 8)
        return bytes(base)
    if kind == "env_truncate":
        return bytes(base[:rng.randrange(0, len(base))])
    if kind == "env_key_id":
        struct.pack_into(">H", base, 4, (key.key_id + rng.randrange(1, 65536)) % 65536)
        return bytes(base)
    if kind == "env_mode":
        base[3] ^= rng.choice([1, 2, 0x80])
        return bytes(base)
    if kind == "env_replay":
        return bytes(base)
    if kind == "authentic_garbage":
        return sealer.seal(mutator.make(rng.choice(MUTATIONS)))
    raise ValueError(kind)


def fuzz(count: int, methods: tuple[str, ...] = METHODS, key: auth.Key | None = None,
         seed: int = 0, real_every: int = REAL_EVERY) -> dict:
    """``count`` datagrams split over ``methods``; the summary the report and table use."""
    errors = ErrorCount()
    stream_log = logging.getLogger("gateway.stream")
    stream_log.addHandler(errors)
    propagate, stream_log.propagate = stream_log.propagate, False
    try:
        share = [count // len(methods) + (i < count % len(methods)) for i in range(len(methods))]
        rows = [fuzz_method(m, n, seed + i, key, real_every)
                for i, (m, n) in enumerate(zip(methods, share, strict=True))]
    finally:
        stream_log.removeHandler(errors)
        stream_log.propagate = propagate
    total = sum(r["datagrams"] for r in rows)
    seconds = sum(r["seconds"] for r in rows)
    crashes = sum(r["escaped"] + r["internal"] for r in rows) + errors.count
    return {"datagrams": total, "seconds": seconds, "rate": total / seconds if seconds else 0.0,
            "crashes": crashes, "logged_errors": errors.count, "first_error": errors.first,
            "unaccounted": sum(r["unaccounted"] for r in rows), "authenticated": key is not None,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "methods": rows}


# -- structure-aware classes: fresh decoders, forged headers, many ids ----------------------------

CLASSES = ("forged_header", "parts_disorder", "end_unjoined", "oversized", "many_ids")
#: Live decoders at once (the decoder service's default ``[sessions] max_streams``).
TABLE = 64
#: Datagrams per step (the service reads at most this many per step).
STEP_DATAGRAMS = 1024


def forged_bvh(joints: int, rng: random.Random) -> str:
    """A hierarchy of ``joints`` joints (a root with 6 channels, the rest 3 or 6), as a chain
    or a star, with end sites."""
    lines = ["HIERARCHY", "ROOT J0", "{", "OFFSET 0 0 0",
             "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    star = rng.random() < 0.5
    depth = 0
    for j in range(1, joints):
        chans = ("CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
                 if rng.random() < 0.3 else "CHANNELS 3 Zrotation Xrotation Yrotation")
        lines += [f"JOINT J{j}", "{", f"OFFSET {rng.uniform(-5, 5):.3f} 1 0", chans]
        if star:
            lines += ["End Site", "{", "OFFSET 0 1 0", "}", "}"]
        else:
            depth += 1
    lines += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * (depth + 1)
    return "\n".join(lines + ["MOTION", "Frames: 0", "Frame Time: 0.0333333", ""])


def forged_params(rng: random.Random) -> dict:
    """Extreme stream parameters that ``StreamParams`` still accepts (a field it refuses
    keeps its default)."""
    choice = {
        "method": list(METHODS),
        "interleave_window": [1, 2, 5, 30, 250, bounds.MAX_WINDOW_FRAMES],
        "lookahead": [0, 1, 30, bounds.MAX_LOOKAHEAD_FRAMES],
        "syndrome_offset": [1, 15, 250, bounds.MAX_WINDOW_FRAMES],
        "syndrome_bits": [3, 24, 96, 288],
        "column_weight": [1, 3, 12],
        "max_payload": [64, 512, bounds.MAX_DATAGRAM_BYTES],
        "header_interval_s": [0.05, 1.0, 3600.0],
        "budget": [0.0, 100.0, 1e7],
        "packets_per_frame": [0, 1, 64],
        "translation_step": [0.0, 1e-12, 0.02, 9.9e5],
        "ldpc_seed": [0, 2**32 - 1],
    }
    out = StreamParams().to_dict()
    for name in rng.sample(list(choice), rng.randrange(1, len(choice) + 1)):
        trial = {**out, name: rng.choice(choice[name])}
        try:
            StreamParams(**trial)
        except Exception:  # noqa: BLE001 - keep only what passes StreamParams
            continue
        out = trial
    return out


class ForgedStreams:
    """A pool of forged streams: header datagrams of an extreme description, and (when a real
    encoder accepts that description) real data of it to forge frame indices and ENDs from."""

    JOINTS = (1, 2, 24, 60, 85, 86, bounds.MAX_JOINTS + 1, 2000)
    FPS = (1e-6, 0.5, 30.0, 120.0, bounds.MAX_FPS, 1e6, 1e9)

    def __init__(self, rng: random.Random, size: int = 24) -> None:
        self.rng = rng
        self.pool = [self._make(i) for i in range(size)]
        self.bomb = inflation_bomb()

    def _make(self, i: int) -> dict:
        rng = self.rng
        joints = rng.choice(self.JOINTS)
        fps = rng.choice(self.FPS)
        params = forged_params(rng)
        text = forged_bvh(joints, rng)
        doc = {"fps": fps, "params": params, "skeleton": f"forged{i}", "fingerprint": "",
               "bvh": text}
        blob = zlib.compress(json.dumps(doc, separators=(",", ":")).encode(), 9)
        version = packet.COMPACT_VERSION if params["method"] in bounds.COMPACT_METHODS else 1
        data: list[bytes] = []
        try:  # real data for this header, where a real encoder takes it
            if joints <= 100 and 1e-3 < fps <= 1000:
                skeleton = parse_bvh(text).skeleton
                encoder = StreamEncoder(skeleton, min(fps, 120.0), StreamParams(**params), 1)
                zero = np.zeros(skeleton.num_channels)
                for _ in range(6):
                    data += [d for d in encoder.push(zero) if packet.is_data(d)]
                    if len(data) > 40:
                        break
        except Exception:  # noqa: BLE001 - a header no encoder makes is still sent
            data = []
        return {"blob": blob, "max_payload": params["max_payload"], "version": version,
                "data": data, "params": params}

    def header(self, stream_id: int, blob: bytes, max_payload: int, version: int,
               clock: int = 0) -> list[bytes]:
        return [packet.serialize(packet.HeaderPart(stream_id, i, clock, part, parts, crc, chunk),
                                 version=version)
                for i, (part, parts, crc, chunk) in enumerate(packet.header_parts(blob,
                                                                                   max_payload))]

    def episode(self, stream_id: int) -> list[bytes]:
        """One forged stream: its header, some data, then far frames and ENDs."""
        rng = self.rng
        if rng.random() < 0.05:
            forged = {"blob": self.bomb, "max_payload": bounds.MAX_DATAGRAM_BYTES,
                      "version": rng.choice(packet.VERSIONS), "data": []}
        else:
            forged = rng.choice(self.pool)
        out = self.header(stream_id, forged["blob"], forged["max_payload"], forged["version"])
        for d in forged["data"][:rng.randrange(0, 40)]:
            out.append(with_stream_id(d, stream_id))
        if forged["data"]:
            d = rng.choice(forged["data"])
            for ahead in rng.sample([1, 30, 600, 2400, 10_000, 100_000, 2**31], 3):
                out.append(shifted(d, stream_id, ahead))
        for _ in range(rng.randrange(0, 3)):
            out.append(packet.serialize(packet.EndOfStream(
                stream_id, 0, rng.choice([0, 10**5, 2**32 - 1]),
                rng.choice([0, 1, 2400, 100_000, 2**32 - 1])), version=forged["version"]))
        if rng.random() < 0.3:
            out += self.header(stream_id, forged["blob"], forged["max_payload"],
                               forged["version"])  # its periodic repeat
        return out


@functools.cache
def inflation_bomb() -> bytes:
    """A description inflating to 16 MiB of JSON (~16 KiB on the wire)."""
    return zlib.compress(b'{"fps":30,"pad":"' + b"0" * (16 << 20) + b'"}', 9)


def with_stream_id(datagram: bytes, stream_id: int) -> bytes:
    d = bytearray(datagram)
    d[4:8] = stream_id.to_bytes(4, "big")
    return packet.reseal(d)


def shifted(datagram: bytes, stream_id: int, ahead: int) -> bytes:
    """A data datagram moved ``ahead`` frames (v2: frame index; v1: clock and key times)."""
    p = packet.parse(datagram)
    if isinstance(p, packet.CompactPacket):
        return packet.serialize_compact(packet.CompactPacket(
            stream_id, (p.frame + ahead) % 2**32, p.index, p.tail, p.skeleton_hash, p.body))
    frags = p.fragments.copy()
    frags["key_time"] = (frags["key_time"].astype(np.int64) + ahead) % 2**32
    return packet.serialize(packet.DataPacket(stream_id, p.sequence, (p.clock + ahead) % 2**32,
                                              frags, p.syndrome_bytes))


class Episodes:
    """Datagram sequences of each class, each for a fresh stream id."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.forged = ForgedStreams(self.rng)
        self.real = {m: real_stream(m, 1) for m in ("v2", "ildpc", "v2-ldpc", "v3")}
        self.big = self.rng.randbytes(65_507)

    def make(self, kind: str, stream_id: int) -> list[bytes]:
        rng = self.rng
        if kind == "forged_header":
            return self.forged.episode(stream_id)
        if kind == "parts_disorder":
            return self.parts_disorder(stream_id)
        if kind == "end_unjoined":
            out = []
            real = self.real[rng.choice(list(self.real))]
            for d in rng.sample(real[:60], rng.randrange(0, 4)):  # data before any header
                if packet.is_data(d):
                    out.append(with_stream_id(d, stream_id))
            for _ in range(rng.randrange(1, 6)):
                out.append(packet.serialize(packet.EndOfStream(
                    stream_id, rng.randrange(2**32), rng.randrange(2**32),
                    rng.choice([0, 1, 100_000, rng.randrange(2**32)])),
                    version=rng.choice(packet.VERSIONS)))
            return out
        if kind == "oversized":
            out = []
            for _ in range(rng.randrange(1, 8)):
                size = rng.choice([bounds.MAX_DATAGRAM_BYTES + 1, 2000, 9000, 65_507])
                d = bytearray(self.big[:size])
                d[:8] = packet.HEADER.pack(packet.MAGIC, rng.choice(packet.VERSIONS),
                                           rng.choice(packet.PACKET_TYPES), stream_id, 0, 0, 0,
                                           0)[:8]
                out.append(bytes(d) if rng.random() < 0.7 else packet.reseal(d))
            return out
        if kind == "many_ids":
            # the start of a real stream under a new id each time: a header, a few frames
            real = self.real[rng.choice(list(self.real))]
            begin = rng.randrange(0, len(real) - 12)
            return [with_stream_id(d, stream_id) for d in real[begin:begin + rng.randrange(1, 12)]]
        raise ValueError(kind)

    def parts_disorder(self, stream_id: int) -> list[bytes]:
        """Header parts shuffled, repeated, conflicting, cut short; data before and after."""
        rng = self.rng
        if rng.random() < 0.5:
            real = self.real[rng.choice(list(self.real))]
            parts = [d for d in real if d[3] == packet.STREAM_HEADER][:3]
            data = [d for d in real if packet.is_data(d)][:30]
        else:
            forged = rng.choice(self.forged.pool)
            parts = self.forged.header(stream_id, forged["blob"], 64, forged["version"])
            data = forged["data"][:30]
        parts = [with_stream_id(d, stream_id) for d in parts]
        out = [with_stream_id(d, stream_id) for d in rng.sample(data, min(len(data),
                                                                            rng.randrange(4)))]
        shuffled = rng.sample(parts, len(parts))
        mode = rng.randrange(4)
        if mode == 0 and len(shuffled) > 1:
            shuffled = shuffled[:-1]  # incomplete
        elif mode == 1:
            shuffled = shuffled + rng.sample(parts, len(parts))  # repeated
        elif mode == 2:  # a part with the same blob CRC and other bytes: a conflicting blob
            bad = bytearray(rng.choice(parts))
            if len(bad) > packet.HEADER_SIZE + packet.HEADER_PART_SIZE:
                bad[-1] ^= 0xFF
            shuffled.insert(rng.randrange(len(shuffled) + 1), packet.reseal(bad))
        else:  # a claimed part count that does not match
            bad = bytearray(rng.choice(parts))
            bad[packet.HEADER_SIZE:packet.HEADER_SIZE + 2] = rng.choice(
                [1, 2, 255, 256, 65535]).to_bytes(2, "big")
            shuffled.append(packet.reseal(bad))
        out += shuffled
        out += [with_stream_id(d, stream_id) for d in data[:rng.randrange(0, 30)]]
        return out


def fuzz_class(kind: str, count: int, seed: int) -> dict:
    """``count`` datagrams of one class into fresh decoders, at most ``TABLE`` live at once
    sharing the service's byte budgets; a step = ``STEP_DATAGRAMS`` datagrams, then one grant
    of decode work to every live decoder (and the idle ones finished and retired)."""
    episodes = Episodes(seed)
    rng = episodes.rng
    buffers = ByteBudget(bounds.MAX_TOTAL_BUFFER_BYTES)
    grids = ByteBudget(bounds.MAX_TOTAL_GRID_BYTES)
    live: dict[int, StreamDecoder] = {}
    seen: dict[int, int] = {}
    drops: Counter = Counter()
    accepted: Counter = Counter()
    refused: Counter = Counter()  # stream descriptions, not datagrams
    fed = into = unaccounted = internal = escaped = decoders = frames = joined = 0
    first_escape = None
    slowest = 0.0
    step = 0
    queue: list[tuple[int, bytes]] = []

    def retire(sid: int) -> None:
        nonlocal unaccounted, into, internal, escaped, first_escape, frames, joined
        decoder = live.pop(sid)
        joined += decoder.skeleton is not None
        for reason in DESCRIPTION_REASONS:
            refused[reason] += decoder.counters.get(f"malformed_{reason}", 0)
        seen.pop(sid, None)
        try:
            frames += len(decoder.finish())
            for _ in range(64):  # its last frames, a grant at a time (as the service does)
                if decoder.caught_up:
                    break
                decoder.grant()
                frames += len(decoder.pop_ready())
        except Exception as exc:  # noqa: BLE001
            escaped += 1
            first_escape = first_escape or f"finish: {exc!r}"
        decoder.release()
        outcomes = decoder.datagram_outcomes()
        unaccounted += abs(decoder.counters["datagrams"] - sum(outcomes.values()))
        into += decoder.counters["datagrams"]
        internal += decoder.counters.get("malformed_internal", 0)
        for name, value in outcomes.items():
            if name in ("data_packets", "end_packets", "header_parts", "pending"):
                accepted[name] += value
            elif value:
                drops[name.removeprefix("malformed_")] += value

    t0 = time.perf_counter()
    while fed < count:
        began = time.perf_counter()
        for _ in range(STEP_DATAGRAMS):
            if fed >= count:
                break
            if not queue:
                sid = rng.getrandbits(32)
                queue = [(sid, d) for d in reversed(episodes.make(kind, sid))]
                if kind == "many_ids":  # several streams at once, interleaved
                    for _ in range(rng.randrange(0, 4)):
                        other = rng.getrandbits(32)
                        queue += [(other, d) for d in episodes.make(kind, other)]
                    rng.shuffle(queue)
                if not queue:
                    continue
            sid, datagram = queue.pop()
            decoder = live.get(sid)
            if decoder is None:
                if len(live) >= TABLE:
                    retire(min(seen, key=seen.get))
                decoder = live[sid] = StreamDecoder(buffers=buffers, grids=grids,
                                                    step_cells=STEP_CELLS)
                decoders += 1
            seen[sid] = step
            fed += 1
            try:
                decoder.feed(datagram)
            except Exception as exc:  # noqa: BLE001 - this is what the fuzzer looks for
                escaped += 1
                first_escape = first_escape or f"{kind}: {exc!r}"
        for sid, decoder in list(live.items()):
            try:
                decoder.grant()
                frames += len(decoder.pop_ready())
            except Exception as exc:  # noqa: BLE001
                escaped += 1
                first_escape = first_escape or f"grant: {exc!r}"
            if decoder.done or seen[sid] < step - 2:
                retire(sid)
        slowest = max(slowest, time.perf_counter() - began)
        step += 1
    for sid in list(live):
        retire(sid)
    elapsed = time.perf_counter() - t0
    unaccounted += abs(fed - into)
    return {"class": kind, "datagrams": fed, "seconds": elapsed, "rate": fed / elapsed,
            "decoders": decoders, "joined": joined, "frames_decoded": frames,
            "escaped": escaped, "first_escape": first_escape, "internal": internal,
            "unaccounted": unaccounted, "drops": dict(drops), "accepted": dict(accepted),
            "refused": {k: v for k, v in refused.items() if v}, "slowest_step_s": slowest,
            "peak_buffer_bytes": buffers.peak, "peak_grid_bytes": grids.peak,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def fuzz_classes(classes: tuple[str, ...], count: int, seed: int = 0) -> dict:
    """Every class in ``classes``, ``count`` datagrams each; errors logged count as crashes."""
    errors = ErrorCount()
    stream_log = logging.getLogger("gateway.stream")
    stream_log.addHandler(errors)
    propagate, stream_log.propagate = stream_log.propagate, False
    try:
        rows = [fuzz_class(kind, count, seed + i) for i, kind in enumerate(classes)]
    finally:
        stream_log.removeHandler(errors)
        stream_log.propagate = propagate
    return {"classes": rows, "crashes": sum(r["escaped"] + r["internal"] for r in rows)
            + errors.count, "logged_errors": errors.count, "first_error": errors.first,
            "unaccounted": sum(r["unaccounted"] for r in rows),
            "slowest_step_s": max((r["slowest_step_s"] for r in rows), default=0.0),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def print_class_table(result: dict) -> None:
    print(f"{'class':<16}{'datagrams':>11}{'per s':>8}{'crashes':>9}{'unacct':>8}"
          f"{'decoders':>10}{'joined':>8}{'RSS MB':>8}{'step s':>8}  top drops; refused")
    for r in result["classes"]:
        top = sorted(r["drops"].items(), key=lambda kv: -kv[1])[:5]
        print(f"{r['class']:<16}{r['datagrams']:>11}{r['rate']:>8.0f}"
              f"{r['escaped'] + r['internal']:>9}{r['unaccounted']:>8}{r['decoders']:>10}"
              f"{r['joined']:>8}{r['peak_rss_mb']:>8.0f}{r['slowest_step_s']:>8.3f}  "
              + ", ".join(f"{k} {v}" for k, v in top) + "; "
              + ", ".join(f"{k} {v}" for k, v in r["refused"].items()))
        if r["first_escape"]:
            print(f"  first escaped exception: {r['first_escape']}")
    if result["first_error"]:
        print(f"first logged error: {result['first_error']}")



def print_table(result: dict) -> None:
    print(f"{'method':<12}{'datagrams':>11}{'per s':>9}{'crashes':>9}{'unacct':>8}"
          f"{'frames':>9}  top drops")
    for r in result["methods"]:
        top = sorted({**r["drops"], **{f"auth:{k}": v for k, v in r["auth_drops"].items()}}
                     .items(), key=lambda kv: -kv[1])[:6]
        print(f"{r['method']:<12}{r['datagrams']:>11}{r['rate']:>9.0f}"
              f"{r['escaped'] + r['internal']:>9}{r['unaccounted']:>8}{r['frames_decoded']:>9}  "
              + ", ".join(f"{k} {v}" for k, v in top))
    print(f"{'total':<12}{result['datagrams']:>11}{result['rate']:>9.0f}{result['crashes']:>9}"
          f"{result['unaccounted']:>8}   peak RSS {result['peak_rss_mb']:.0f} MB"
          f"{', through auth.Opener' if result['authenticated'] else ''}")
    for r in result["methods"]:
        if r["first_escape"]:
            print(f"first escaped exception ({r['method']}): {r['first_escape']}")
    if result["first_error"]:
        print(f"first logged error: {result['first_error']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=1_000_000,
                    help="datagrams in all of the mutations of joined streams (0: none)")
    ap.add_argument("--key", help="key file: datagrams go through auth.Opener first")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--classes", nargs="*", choices=[*CLASSES, "all"], default=["all"],
                    help="structure-aware classes into fresh decoders (none: skip them)")
    ap.add_argument("--class-count", type=int, default=1_000_000, help="datagrams per class")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--real-every", type=int, default=REAL_EVERY,
                    help="one datagram of the real stream in this many")
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    ap.add_argument("--out", default="out", help="directory for fuzz_decoder.json")
    args = ap.parse_args(argv)
    key = auth.read_key_file(args.key) if args.key else None
    cpu0 = time.process_time()
    load0 = os.getloadavg()[0]
    result = (fuzz(args.count, tuple(args.methods), key, args.seed, max(1, args.real_every))
              if args.count > 0 else {"datagrams": 0, "crashes": 0, "unaccounted": 0,
                                      "methods": []})
    classes = CLASSES if "all" in args.classes else tuple(args.classes)
    if classes and args.class_count > 0:
        result["structure"] = fuzz_classes(classes, args.class_count, args.seed)
    result["cpu_s"] = time.process_time() - cpu0
    result["load_average"] = [load0, os.getloadavg()[0]]
    result["machine"] = (f"{platform.machine()} {os.cpu_count()} cpu, "
                         f"Python {platform.python_version()}")
    result["command"] = " ".join(["tools/fuzz_decoder.py", *(argv or sys.argv[1:])])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "fuzz_decoder.json").write_text(json.dumps(result, indent=1) + "\n")
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        if result["methods"]:
            print_table(result)
        if "structure" in result:
            print_class_table(result["structure"])
        print(f"CPU {result['cpu_s']:.1f} s, load {load0:.2f} -> {os.getloadavg()[0]:.2f}")
    structure = result.get("structure", {"crashes": 0, "unaccounted": 0})
    bad = (result["crashes"] or result["unaccounted"] or structure["crashes"]
           or structure["unaccounted"])
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
