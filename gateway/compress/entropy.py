"""Entropy coding of quantised clip symbols: an adaptive binary range coder of our own.

The coder is the carry-less-by-cache range coder of LZMA (32-bit range, 11-bit probabilities
adapting by 1/32 per bit), written in pure Python because ``constriction`` ships no aarch64
wheel.  Integers are binarised Exp-Golomb style (zero flag, sign, unary bit length, mantissa)
and every binary decision has its own adaptive probability, so one :class:`IntModel` learns the
distribution of one kind of symbol (knot gaps, coefficient residuals...) across all channels.
"""

from __future__ import annotations

from gateway.errors import FormatError

_PROB_BITS = 11
_PROB_ONE = 1 << _PROB_BITS
_PROB_INIT = _PROB_ONE // 2
_MOVE_BITS = 5
_TOP = 1 << 24
_MASK32 = 0xFFFFFFFF

#: Longest unary bit-length prefix an integer may have (|value| < 2**40).
MAX_BITS = 40


class RangeEncoder:
    """Writes binary decisions with adaptive probabilities into a byte string."""

    def __init__(self) -> None:
        self.low = 0
        self.range = _MASK32
        self.cache = 0
        self.cache_size = 1
        self.out = bytearray()

    def _shift_low(self) -> None:
        low = self.low
        if low < 0xFF000000 or low > _MASK32:
            carry = low >> 32
            temp = self.cache
            while True:
                self.out.append((temp + carry) & 0xFF)
                temp = 0xFF
                self.cache_size -= 1
                if self.cache_size == 0:
                    break
            self.cache = (low >> 24) & 0xFF
        self.cache_size += 1
        self.low = (low & 0x00FFFFFF) << 8

    def encode_bit(self, probs: list[int], index: int, bit: int) -> None:
        p = probs[index]
        bound = (self.range >> _PROB_BITS) * p
        if bit:
            self.low += bound
            self.range -= bound
            probs[index] = p - (p >> _MOVE_BITS)
        else:
            self.range = bound
            probs[index] = p + ((_PROB_ONE - p) >> _MOVE_BITS)
        while self.range < _TOP:
            self.range = (self.range << 8) & _MASK32
            self._shift_low()

    def encode_direct(self, value: int, nbits: int) -> None:
        """``nbits`` equiprobable bits, most significant first (no model)."""
        for shift in range(nbits - 1, -1, -1):
            self.range >>= 1
            if (value >> shift) & 1:
                self.low += self.range
            while self.range < _TOP:
                self.range = (self.range << 8) & _MASK32
                self._shift_low()

    def finish(self) -> bytes:
        for _ in range(5):
            self._shift_low()
        # The first byte the LZMA scheme emits is always the initial cache (0): drop it.
        return bytes(self.out[1:])


class RangeDecoder:
    """Reads what :class:`RangeEncoder` wrote; running past the end is a :class:`FormatError`.

    ``base_offset`` is where the coded bytes start in the file, so errors name a file offset.
    """

    def __init__(self, data: bytes | memoryview, path=None, base_offset: int = 0) -> None:
        self.data = bytes(data)
        self.path = path
        self.base = base_offset
        self.pos = 0
        self.range = _MASK32
        self.code = 0
        for _ in range(4):
            self.code = (self.code << 8) | self._byte()

    def _byte(self) -> int:
        if self.pos >= len(self.data):
            raise FormatError(self.path, "coded channel data ends early (truncated clip?)",
                              offset=self.base + self.pos)
        b = self.data[self.pos]
        self.pos += 1
        return b

    @property
    def offset(self) -> int:
        """File offset of the next byte the decoder will read."""
        return self.base + self.pos

    def decode_bit(self, probs: list[int], index: int) -> int:
        p = probs[index]
        bound = (self.range >> _PROB_BITS) * p
        if self.code < bound:
            self.range = bound
            probs[index] = p + ((_PROB_ONE - p) >> _MOVE_BITS)
            bit = 0
        else:
            self.code -= bound
            self.range -= bound
            probs[index] = p - (p >> _MOVE_BITS)
            bit = 1
        while self.range < _TOP:
            self.range = (self.range << 8) & _MASK32
            self.code = ((self.code << 8) | self._byte()) & _MASK32
        return bit

    def decode_direct(self, nbits: int) -> int:
        value = 0
        for _ in range(nbits):
            self.range >>= 1
            bit = 1 if self.code >= self.range else 0
            if bit:
                self.code -= self.range
            value = (value << 1) | bit
            while self.range < _TOP:
                self.range = (self.range << 8) & _MASK32
                self.code = ((self.code << 8) | self._byte()) & _MASK32
        return value


class IntModel:
    """Adaptive model of one kind of integer symbol.

    Binarisation: ``value == 0`` flag; sign (when ``signed``); bit length ``n`` of ``|value|``
    in unary; then the ``n − 1`` bits below the leading one, the top ``context_bits`` of them
    modelled per length, the rest sent as direct bits.
    """

    def __init__(self, signed: bool = True, context_bits: int = 2) -> None:
        self.signed = signed
        self.context_bits = context_bits
        self.zero = [_PROB_INIT]
        self.sign = [_PROB_INIT]
        self.length = [_PROB_INIT] * (MAX_BITS + 1)
        # mantissa contexts: one binary tree of depth context_bits per bit length
        self.mantissa = [_PROB_INIT] * ((MAX_BITS + 1) << context_bits)

    def encode(self, enc: RangeEncoder, value: int) -> None:
        value = int(value)
        if not self.signed and value < 0:
            raise ValueError(f"unsigned model cannot code {value}")
        enc.encode_bit(self.zero, 0, 1 if value else 0)
        if not value:
            return
        if self.signed:
            enc.encode_bit(self.sign, 0, 1 if value < 0 else 0)
        mag = -value if value < 0 else value
        n = mag.bit_length()
        if n > MAX_BITS:
            raise ValueError(f"integer {value} too large for the clip coder")
        for k in range(1, n):
            enc.encode_bit(self.length, k, 1)
        if n < MAX_BITS:
            enc.encode_bit(self.length, n, 0)
        rest = n - 1
        modelled = min(rest, self.context_bits)
        node = 1
        base = n << self.context_bits
        for shift in range(rest - 1, rest - 1 - modelled, -1):
            bit = (mag >> shift) & 1
            enc.encode_bit(self.mantissa, base + node, bit)
            node = (node << 1) | bit
        direct = rest - modelled
        if direct:
            enc.encode_direct(mag & ((1 << direct) - 1), direct)

    def decode(self, dec: RangeDecoder) -> int:
        if not dec.decode_bit(self.zero, 0):
            return 0
        negative = dec.decode_bit(self.sign, 0) if self.signed else 0
        n = 1
        while n < MAX_BITS and dec.decode_bit(self.length, n):
            n += 1
        rest = n - 1
        modelled = min(rest, self.context_bits)
        node = 1
        base = n << self.context_bits
        for _ in range(modelled):
            node = (node << 1) | dec.decode_bit(self.mantissa, base + node)
        mag = node
        direct = rest - modelled
        if direct:
            mag = (mag << direct) | dec.decode_direct(direct)
        # the leading one is the top bit of ``node`` already
        return -mag if negative else mag


def encode_ints(values, signed: bool = True) -> bytes:
    """Range-code a sequence of integers with one adaptive model (used by the benchmark)."""
    enc = RangeEncoder()
    model = IntModel(signed=signed)
    for v in values:
        model.encode(enc, v)
    return enc.finish()


def decode_ints(data: bytes, count: int, signed: bool = True, path=None) -> list[int]:
    dec = RangeDecoder(data, path)
    model = IntModel(signed=signed)
    return [model.decode(dec) for _ in range(count)]
