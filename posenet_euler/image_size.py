"""An image's size from its header, before anything decodes it.

A 40,000 x 40,000 PNG of one colour is 1.5 MB on disk and 4.5 GB decoded; OpenCV allocates
first and fails (or not) later, with a traceback.  PNG (IHDR), JPEG (the SOF marker) and BMP
give their width and height in the first bytes; :func:`check_image_pixels` refuses more than
:data:`MAX_IMAGE_PIXELS` in one line naming the file.  Other formats are left to OpenCV, whose
own bound (CV_IO_MAX_IMAGE_PIXELS, 2**30) still applies.
"""
from __future__ import annotations

import os
import struct

# 2**28 pixels (16,384 x 16,384; 768 MiB as BGR bytes): 870 times a 640 x 480 7-Scenes frame,
# 128 times a 1920 x 1080 Cambridge one.
MAX_IMAGE_PIXELS = 1 << 28
_HEAD = 1 << 16


def image_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) from a PNG, JPEG or BMP header; None for another format or a header
    this cannot read (the decoder then says what is wrong)."""
    try:
        with open(path, "rb") as f:
            head = f.read(_HEAD)
    except OSError:
        return None
    return header_size(head)


def header_size(head: bytes) -> tuple[int, int] | None:
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR" and len(head) >= 24:
        return struct.unpack(">II", head[16:24])
    if head[:2] == b"BM" and len(head) >= 26:
        w, h = struct.unpack("<ii", head[18:26])
        return abs(w), abs(h)
    if head[:2] == b"\xff\xd8":
        i = 2
        while i + 9 <= len(head):
            if head[i] != 0xFF:
                return None
            marker = head[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:    # no length
                i += 2
                continue
            (length,) = struct.unpack(">H", head[i + 2:i + 4])
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                h, w = struct.unpack(">HH", head[i + 5:i + 9])
                return w, h
            i += 2 + length
    return None


def check_image_pixels(path, error, limit: int = MAX_IMAGE_PIXELS) -> None:
    """Refuse an image whose header declares more than ``limit`` pixels, before decoding."""
    size = image_size(path)
    if size is not None and size[0] * size[1] > limit:
        raise error(f"{path}: the image header declares {size[0]} x {size[1]} pixels, more than "
                    f"the {limit:,} an image may have here (2**28); refusing to decode it")
