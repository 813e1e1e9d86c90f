"""Stream parameters both ends share (the stream header carries them to the decoder)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from gateway.errors import GatewayError

#: The thesis's methods (wire version 1) and the compact v2 family (quantised keyframes,
#: implicit layout): ``v2`` protects them with side-information syndromes, ``repetition``
#: with plain copies and ``erasure`` with a Reed–Solomon code over packets (baselines);
#: ``v2-ldpc`` with LDPC syndromes of channel groups decoded by belief propagation.
#: ``v3`` sends only layered coset copies (``layered``): coarse cells and syndromes.
THESIS_METHODS = ("simple", "interleaved", "ildpc")
COMPACT_METHODS = ("v2", "repetition", "erasure", "v2-ldpc", "v3")
METHODS = THESIS_METHODS + COMPACT_METHODS
#: The wire format an encoder uses when nothing names one (``[stream] method``,
#: ``simulate --method``, the ``default`` preset).  Decoders decode every method whatever it is:
#: the stream header names the method, so streams of gateways still on ``v2`` decode as before.
DEFAULT_METHOD = "v3"
#: The automatic budget of the compact methods: bytes per channel per frame, headers included.
#: 10 is what ``ildpc`` spends per channel (a float32 value, its float32 syndrome and the
#: fragment's share of ids, key time and datagram header): v2 at the thesis's bytes.
AUTO_BYTES_PER_CHANNEL = 10.0
VALUE_BITS = 96  # three float32 values per fragment

# -- bounds on what a network may make a decoder hold or do (the README's "Bounds") -----------
#: The largest datagram of the wire: an Ethernet MTU less the IPv4 and UDP headers. Encoders
#: never send more (``max_payload``); decoders drop anything larger, before parsing it.
MAX_DATAGRAM_BYTES = 1472
#: A stream description (the STREAM_HEADER blob): compressed and inflated sizes; inflating
#: stops at the bound, so a small forged blob cannot expand into memory.
MAX_DESCRIPTION_BYTES = 64 * 1024
MAX_INFLATED_BYTES = 256 * 1024
#: What a description may announce, checked before anything is allocated from it.
MAX_JOINTS = 256          # joints and end sites
MAX_CHANNELS = 512
MAX_FPS = 1000.0
MAX_WINDOW_FRAMES = 600   # interleave window (and syndrome offset)
MAX_LOOKAHEAD_FRAMES = 600
#: Bytes one stream's decoding grid may take (the largest real one, v2-ldpc on a 57-joint,
#: 132-channel skeleton at 120 fps, takes 2.8 MB), and all streams' grids together.
MAX_STREAM_GRID_BYTES = 8 * 1024 * 1024
MAX_TOTAL_GRID_BYTES = 96 * 1024 * 1024
#: Datagrams held per stream before its header arrives, and stream-description parts being
#: reassembled per stream, in bytes; and both over all streams.
MAX_PENDING_BYTES = 256 * 1024
MAX_PARTS_BYTES = 2 * MAX_DESCRIPTION_BYTES
MAX_TOTAL_BUFFER_BYTES = 16 * 1024 * 1024
#: Frames a decoder interpolates across a gap, or a session holds over one, at most: this many
#: seconds at the stream's rate capped at ``BOUND_FPS`` (a forged fps cannot stretch it).
MAX_INVENTED_S = 10.0
BOUND_FPS = 120.0


def bound_frames(seconds: float, fps: float | None) -> int:
    """``seconds`` of frames at ``fps`` capped at ``BOUND_FPS`` (30 fps when unknown)."""
    rate = min(float(fps), BOUND_FPS) if fps and fps > 0 else 30.0
    return int(seconds * rate)


#: Each numeric parameter's range, declared once: :class:`StreamParams` enforces it (so a
#: decoder enforces it on every stream header it reads) and ``[stream]`` in the daemon config
#: reads it from here.  Rules between parameters and per method are in ``__post_init__``.
LIMITS: dict[str, tuple[float, float]] = {
    "interleave_window": (1, MAX_WINDOW_FRAMES),
    "syndrome_offset": (0, MAX_WINDOW_FRAMES),  # ildpc: 1..interleave_window
    "syndrome_bits": (1, 4 * VALUE_BITS),
    "ldpc_seed": (0, 0xFFFFFFFF),
    "column_weight": (1, 12),
    "max_payload": (64, MAX_DATAGRAM_BYTES),  # bytes of UDP payload
    "header_interval_s": (0.05, 60.0),
    "lookahead": (0, MAX_LOOKAHEAD_FRAMES),
    "budget": (0.0, 10_000_000.0),        # bytes per second; 0 = automatic
    "packets_per_frame": (0, 64),         # 0 = from the budget
}


class StreamParamsError(GatewayError, ValueError):
    """A stream parameter out of range; the message names the field and the value."""


@dataclass(frozen=True)
class StreamParams:
    """How a stream is protected.

    ``interleave_window`` (D_I) frames: fragments are sent in random order within it.
    ``syndrome_offset`` (D_L): the fragment of time t carries the syndrome of time t + D_L.
    ``syndrome_bits``: rows of the Gallager parity-check matrix (96 = as many as value bits);
    for ``v2-ldpc`` the rows of each repair copy of a 6-channel group (96 code bits).
    ``lookahead``: frames a decoder waits after a frame's window closed, so the spline fill of a
    missing keyframe has received neighbours on both sides.

    The compact methods (``v2``, ``repetition``, ``erasure``) spread each frame over packets
    sent during ``interleave_window`` frames, send ``budget`` bytes per second (0 = automatic:
    ``AUTO_BYTES_PER_CHANNEL`` per channel per frame at the stream's rate, about what ``ildpc``
    sends for the same skeleton) in
    ``packets_per_frame`` datagrams per frame (0 = chosen from the budget), quantise channels
    to ``quant_bits`` (rotations over ±180°, translations in steps of ``translation_step``
    skeleton units; 0 = 0.02 cm from the skeleton's unit, resolved by the encoder).
    """

    method: str = DEFAULT_METHOD
    interleave_window: int = 30
    syndrome_offset: int = 15
    syndrome_bits: int = 96
    ldpc_seed: int = 1
    column_weight: int = 3
    max_payload: int = 512
    header_interval_s: float = 1.0
    lookahead: int = 30
    budget: float = 0.0
    packets_per_frame: int = 0
    quant_bits: int = 16
    translation_step: float = 0.0

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> StreamParamsError:
            return StreamParamsError(f"stream parameter {name}={getattr(self, name)!r}: {why}")

        if self.method not in METHODS:
            raise bad("method", f"expected one of {', '.join(METHODS)}")
        for name, (low, high) in LIMITS.items():
            if not low <= getattr(self, name) <= high:
                raise bad(name, f"expected {low:g}..{high:g}")
        if self.uses_ldpc and not 1 <= self.syndrome_offset <= self.interleave_window:
            raise bad("syndrome_offset", "expected 1..interleave_window (D_L <= D_I)")
        if self.uses_ldpc or self.method == "v2-ldpc":
            m, w = self.syndrome_bits, self.column_weight
            if m % w or (VALUE_BITS * w) % m:
                raise bad("syndrome_bits", f"a regular Gallager matrix of 96 columns and column "
                          f"weight {w} needs rows divisible by {w} that divide {VALUE_BITS * w}")
        if self.compact:
            if not 2 <= self.interleave_window <= 250:
                raise bad("interleave_window", "compact methods need 2..250 frames")
            if 0 < self.budget < 100:
                raise bad("budget", "expected 0 (automatic) or 100..1e7 bytes per second")
            if self.quant_bits != 16:
                raise bad("quant_bits", "only 16-bit keyframes are implemented")
            if not (self.translation_step >= 0 and self.translation_step < 1e6):
                raise bad("translation_step", "expected >= 0 (0 = from the skeleton's unit)")

    @property
    def compact(self) -> bool:
        """Wire version 2: quantised keyframes in an implicit packet layout."""
        return self.method in COMPACT_METHODS

    @classmethod
    def preset(cls, name: str, **overrides) -> StreamParams:
        """Named settings: ``default`` (``DEFAULT_METHOD``, 2 s added delay at 30 fps, like
        ildpc) and ``low-latency`` (v2, 6 frames = 200 ms added delay at 30 fps: 4 frames of
        spreading, 2 of lookahead; the decoder then decodes frame by frame)."""
        if name not in PRESETS:
            raise StreamParamsError(f"unknown preset {name!r}; expected one of "
                                    f"{', '.join(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    @property
    def uses_ldpc(self) -> bool:
        return self.method == "ildpc"

    @property
    def syndrome_bytes(self) -> int:
        return (self.syndrome_bits + 7) // 8 if self.uses_ldpc else 0

    @property
    def send_offset(self) -> int:
        """First frame slot after a frame's time at which its fragments may be sent."""
        return self.syndrome_offset if self.uses_ldpc else 0

    @property
    def send_spread(self) -> int:
        """Number of frame slots a fragment's send time is drawn from (1 = no interleaving)."""
        if self.method == "simple":
            return 1
        return max(1, self.interleave_window - self.send_offset)

    @property
    def span(self) -> int:
        """A frame's fragments are all sent within this many slots after its time."""
        return self.send_offset + self.send_spread

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> StreamParams:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise StreamParamsError(f"unknown stream parameter(s): {', '.join(unknown)}")
        return cls(**data)


#: Keyword sets of :meth:`StreamParams.preset`.
PRESETS = {
    "default": {"method": DEFAULT_METHOD},
    # v2: at this window and its automatic budget v3 was not measured to win (README, "Latency")
    "low-latency": {"method": "v2", "interleave_window": 5, "lookahead": 2},
}
