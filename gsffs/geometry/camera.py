"""Pinhole intrinsics. Pixel convention as COLMAP: the center of the top-left pixel is (0.5, 0.5),
so resizing an image by (sx, sy) scales fx, cx by sx and fy, cy by sy exactly."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics of one image: focal lengths and principal point in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:  # noqa: N802 (the usual name)
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> PinholeCamera:
        """The same camera for an image resized to width x height."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height)
        )

    def to_dict(self) -> dict:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }

    def at_stride(self, stride: int) -> PinholeCamera:
        """The camera of a feature grid whose cell i covers pixels [s i, s (i + 1))."""
        w = -(-self.width // stride)
        h = -(-self.height // stride)
        s = float(stride)
        return PinholeCamera(self.fx / s, self.fy / s, self.cx / s, self.cy / s, w, h)
