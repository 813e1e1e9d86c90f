"""mocap-gateway: stream, store and recognise human motion from an embedded sensor gateway."""

__version__ = "0.1.0"
