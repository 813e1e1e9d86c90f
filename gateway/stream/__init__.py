"""Loss-protected streaming of skeleton keyframes: packets, interleaving, LDPC syndromes, repair."""

from gateway.stream.params import METHODS, StreamParams

__all__ = ["METHODS", "StreamParams"]
