"""Saving rendered images as PNG (no extra dependency: zlib and struct suffice)."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

from .files import write_atomically

__all__ = ["to_rgb8", "save_png"]


def to_rgb8(image: np.ndarray, background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Composite a premultiplied RGBA float image over ``background``; uint8 ``(H, W, 3)``."""
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 3 or img.shape[2] != 4:
        raise ValueError(f"expected an (H, W, 4) RGBA image, got shape {img.shape}")
    rgb = img[..., :3] + (1.0 - img[..., 3:4]) * np.asarray(background, dtype=np.float64)
    return np.round(np.clip(np.nan_to_num(rgb), 0.0, 1.0) * 255.0).astype(np.uint8)


def _chunk(tag: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", zlib.crc32(tag + payload) & 0xFFFFFFFF)


def png_bytes(image: np.ndarray, *, background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
    """An RGBA float image (premultiplied) or a uint8 RGB image encoded as an 8-bit RGB PNG."""
    arr = np.asarray(image)
    rgb = arr if (arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] == 3) else to_rgb8(arr, background)
    h, w, _ = rgb.shape
    if h == 0 or w == 0:
        raise ValueError(f"cannot save an empty image of shape {rgb.shape}")
    raw = b"".join(b"\x00" + rgb[r].tobytes() for r in range(h))
    data = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    return data + _chunk(b"IDAT", zlib.compress(raw, 6)) + _chunk(b"IEND", b"")


def save_png(image: np.ndarray, path: str | os.PathLike, *, background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Path:
    """Write an RGBA float image (premultiplied) or a uint8 RGB image as an 8-bit RGB PNG, atomically."""
    data = png_bytes(image, background=background)
    return write_atomically(path, lambda tmp: tmp.write_bytes(data))
