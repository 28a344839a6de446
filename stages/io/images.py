"""Panorama frame files: PNG / JPEG, size-checked from the header before decoding."""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from schemas.errors import DatasetError

MAX_PIXELS = 100_000_000  # per panorama
MAX_IMAGE_BYTES = 1 << 30


def encoded_image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header without decoding; None when not recognised."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    if data[:2] == b"\xff\xd8":
        pos = 2
        while pos + 9 < len(data):
            if data[pos] != 0xFF:
                return None
            marker = data[pos + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                pos += 2
                continue
            seg_len = struct.unpack(">H", data[pos + 2: pos + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                h, w = struct.unpack(">HH", data[pos + 5: pos + 9])
                return w, h
            pos += 2 + seg_len
    return None


def read_image(path: Path) -> np.ndarray:
    import cv2

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # a failed decode is reported below, once
    size = path.stat().st_size
    if size > MAX_IMAGE_BYTES:
        raise DatasetError(f"image file of {size} bytes is over the limit", where=path)
    data = path.read_bytes()
    dims = encoded_image_size(data)
    if dims is not None and dims[0] * dims[1] > MAX_PIXELS:
        raise DatasetError(f"image of {dims[0]}x{dims[1]} pixels is over the limit of {MAX_PIXELS}", where=path)
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.size == 0:
        raise DatasetError("unreadable or corrupt image", where=path)
    h, w = bgr.shape[:2]
    if h * w > MAX_PIXELS:
        raise DatasetError(f"image of {w}x{h} pixels is over the limit of {MAX_PIXELS}", where=path)
    if w <= h:
        raise DatasetError(f"image is {w}x{h}: an equirectangular panorama must be wider than tall", where=path)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
