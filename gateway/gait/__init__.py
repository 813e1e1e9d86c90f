"""Gait recognition (thesis chapter 4): flexion angles → gait cycles → templates → matches."""

from gateway.errors import GatewayError


class GaitError(GatewayError):
    """A recording or gallery the gait analyser cannot use (too short, no walking, bad file)."""
