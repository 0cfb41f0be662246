"""Pinhole (perspective) and orthographic cameras in patient millimetres (LPS).

A camera may sit anywhere, inside the volume included (fly-through): rays
start at the eye and only the part of each ray in front of it is rendered.
Image rows run top to bottom, columns left to right; pixel ``(r, c)`` looks
through its centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._volume import Volume
from .errors import CameraError

__all__ = ["Camera", "orbit_camera"]


def _vec(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise CameraError(f"{name} must be 3 finite numbers, got {v!r}")
    return a


@dataclass(frozen=True, eq=False)
class Camera:
    """A look-at camera.

    Parameters
    ----------
    position_lps_mm, look_at_lps_mm : (3,) float
        Eye and target in LPS millimetres.
    up_lps : (3,) float
        Approximate up direction; made orthogonal to the view direction.
    width, height : int
        Image size in pixels.
    projection : {"perspective", "orthographic"}
    fov_y_deg : float
        Vertical field of view (perspective).
    ortho_height_mm : float
        Height of the view in mm (orthographic).
    """

    position_lps_mm: tuple[float, float, float]
    look_at_lps_mm: tuple[float, float, float]
    up_lps: tuple[float, float, float] = (0.0, 0.0, 1.0)
    width: int = 512
    height: int = 512
    projection: str = "perspective"
    fov_y_deg: float = 30.0
    ortho_height_mm: float = 100.0

    def __post_init__(self) -> None:
        eye = _vec(self.position_lps_mm, "position_lps_mm")
        target = _vec(self.look_at_lps_mm, "look_at_lps_mm")
        up = _vec(self.up_lps, "up_lps")
        if np.linalg.norm(target - eye) < 1e-9:
            raise CameraError("look_at_lps_mm must differ from position_lps_mm")
        forward = (target - eye) / np.linalg.norm(target - eye)
        if np.linalg.norm(np.cross(forward, up)) < 1e-9 * max(np.linalg.norm(up), 1e-300):
            raise CameraError(f"up_lps {tuple(up)} is parallel to the view direction {tuple(forward)}")
        if int(self.width) < 1 or int(self.height) < 1:
            raise CameraError(f"image size must be at least 1x1, got {self.width}x{self.height}")
        if self.projection not in ("perspective", "orthographic"):
            raise CameraError(f"projection must be 'perspective' or 'orthographic', got {self.projection!r}")
        if self.projection == "perspective" and not (0 < self.fov_y_deg < 180):
            raise CameraError(f"fov_y_deg must lie in (0, 180), got {self.fov_y_deg!r}")
        if self.projection == "orthographic" and not (np.isfinite(self.ortho_height_mm) and self.ortho_height_mm > 0):
            raise CameraError(f"ortho_height_mm must be positive, got {self.ortho_height_mm!r}")
        object.__setattr__(self, "position_lps_mm", tuple(eye.tolist()))
        object.__setattr__(self, "look_at_lps_mm", tuple(target.tolist()))
        object.__setattr__(self, "up_lps", tuple(up.tolist()))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Orthonormal ``(forward, right, up)`` in LPS."""
        eye, target = np.array(self.position_lps_mm), np.array(self.look_at_lps_mm)
        forward = (target - eye) / np.linalg.norm(target - eye)
        right = np.cross(forward, np.array(self.up_lps))
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return forward, right, up

    def image_plane(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(forward, right_half, up_half)``: pixel ``(u, v)`` in [-1, 1]^2 looks along
        ``forward + u right_half + v up_half`` (perspective) or starts at
        ``eye + u right_half + v up_half`` (orthographic)."""
        forward, right, up = self.basis()
        aspect = self.width / self.height
        half_h = np.tan(np.radians(self.fov_y_deg) / 2) if self.projection == "perspective" else self.ortho_height_mm / 2
        return forward, right * half_h * aspect, up * half_h

    def pixel_uv(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised pixel-centre coordinates ``u`` (columns, right +) and ``v`` (rows, up +), each ``(H, W)``."""
        c = (np.arange(self.width) + 0.5) / self.width * 2 - 1
        r = 1 - (np.arange(self.height) + 0.5) / self.height * 2
        return np.meshgrid(c, r)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins and unit directions, each ``(H, W, 3)`` in LPS mm."""
        forward, right_half, up_half = self.image_plane()
        u, v = self.pixel_uv()
        eye = np.array(self.position_lps_mm)
        offset = u[..., None] * right_half + v[..., None] * up_half
        if self.projection == "perspective":
            d = forward + offset
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            return np.broadcast_to(eye, d.shape).copy(), d
        return eye + offset, np.broadcast_to(forward, offset.shape).copy()


def orbit_camera(
    volume: Volume,
    *,
    azimuth_deg: float = 0.0,
    elevation_deg: float = 0.0,
    zoom: float = 1.0,
    size: tuple[int, int] = (512, 512),
    projection: str = "perspective",
    fov_y_deg: float = 30.0,
) -> Camera:
    """A camera looking at the centre of the volume's box from outside.

    Azimuth 0 and elevation 0 look from anterior to posterior with superior
    up (a frontal view); azimuth turns about the superior axis towards the
    patient's left, elevation lifts the eye towards superior. At zoom 1 the
    whole box fits the view.
    """
    if not (np.isfinite(zoom) and zoom > 0):
        raise CameraError(f"zoom must be positive, got {zoom!r}")
    corners = np.array([[k, j, i] for k in (0, 1) for j in (0, 1) for i in (0, 1)]) * (np.array(volume.shape) - 1)
    corners_lps = volume.index_to_lps(corners)
    centre = corners_lps.mean(0)
    radius = max(float(np.linalg.norm(corners_lps - centre, axis=1).max()), 1e-3)
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    towards_eye = np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
    up = np.array([-np.sin(el) * np.sin(az), np.sin(el) * np.cos(az), np.cos(el)])
    width, height = size
    half_fov = np.radians(fov_y_deg) / 2 * min(1.0, width / height)
    distance = radius / np.sin(half_fov) / zoom if projection == "perspective" else 2 * radius
    return Camera(
        tuple(centre + distance * towards_eye),
        tuple(centre),
        tuple(up),
        width,
        height,
        projection,
        fov_y_deg,
        ortho_height_mm=2 * radius / zoom * max(1.0, height / width),
    )
