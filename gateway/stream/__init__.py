"""Robust transmission: the wire format, interleaving, LDPC syndromes, UDP transport."""
