"""The camera mount: from the camera frame (mm; x right, y down, z forward) to the Y-up world (cm).

A level camera maps to the world by a half turn about its x axis (world X right, Y up, Z towards
the camera).  A tilted camera is corrected with the up direction an accelerometer on the mount
measures, so the skeleton's world up axis stays vertical; heading is left as the camera sees it.
"""

from __future__ import annotations

import numpy as np

#: level camera -> Y-up world
LEVEL = np.diag([1.0, -1.0, -1.0])


def _swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1 + 1e-12:  # upside down: a half turn about the camera's x axis
        return np.diag([1.0, -1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


class Mount:
    """Camera-to-world transform: ``world_cm = rotation · camera_mm / 10 + (0, height, 0)``."""

    def __init__(self, camera_height_mm: float = 0.0) -> None:
        self.rotation = LEVEL.copy()
        self.height_cm = camera_height_mm / 10.0
        self.up_camera = np.array([0.0, -1.0, 0.0])

    def set_up(self, up_camera: np.ndarray) -> None:
        """Level the world using the up direction measured in the camera frame."""
        up = np.asarray(up_camera, dtype=np.float64)
        if not np.all(np.isfinite(up)) or np.linalg.norm(up) < 1e-9:
            return
        self.up_camera = up / np.linalg.norm(up)
        # Smallest correction of the level mapping that sends the measured up to world +Y.
        self.rotation = _swing(LEVEL @ self.up_camera, np.array([0.0, 1.0, 0.0])) @ LEVEL

    def to_world_cm(self, camera_mm: np.ndarray) -> np.ndarray:
        world = np.asarray(camera_mm, dtype=np.float64) @ self.rotation.T / 10.0
        world[..., 1] += self.height_cm
        return world
