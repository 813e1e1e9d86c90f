"""TEST-ONLY stand-in for the stream codec (issue 3) with its promised online API.

No interleaving, no LDPC: one datagram per frame of float32 channels, a header datagram with
the skeleton, and an end-of-stream datagram.  It lets the daemon tests run real processes over
real sockets before the stream package lands; it is never shipped in ``gateway/``.
"""
