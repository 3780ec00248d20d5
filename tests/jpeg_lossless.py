"""A minimal lossless JPEG encoder (ITU T.81 Annex H, process 14), for tests only.

No Python package writes lossless JPEG, the syntax most PACS exports use (JPEG Lossless SV1,
1.2.840.10008.1.2.4.70: process 14 with predictor 1). One grey component, one Huffman table
(every difference category 5 bits long), no point transform, no restart markers.
"""

from __future__ import annotations

import struct

import numpy as np


def _predict(image: np.ndarray, predictor: int, precision: int) -> np.ndarray:
    """The prediction of every sample (T.81 H.1.2.1), int64 of the image's shape."""
    x = image.astype(np.int64)
    ra = np.roll(x, 1, axis=1)           # left
    rb = np.roll(x, 1, axis=0)           # above
    rc = np.roll(ra, 1, axis=0)          # above left
    pred = {1: ra, 2: rb, 3: rc, 4: ra + rb - rc, 5: ra + ((rb - rc) >> 1),
            6: rb + ((ra - rc) >> 1), 7: (ra + rb) >> 1}[predictor].copy()
    pred[0, :] = ra[0, :]                # first line: the left neighbour
    pred[1:, 0] = rb[1:, 0]              # first column: the sample above
    pred[0, 0] = 1 << (precision - 1)
    return pred


def _bits(differences: np.ndarray) -> tuple[list, list]:
    """(category, additional bits) of each difference (T.81 H.1.2.2, modulo 2^16)."""
    d = ((differences + 32768) % 65536) - 32768
    d[d == -32768] = 32768
    cats = np.where(d == 0, 0, np.floor(np.log2(np.abs(d) + 0.5)).astype(np.int64) + 1)
    cats = np.minimum(cats, 16)
    extra = np.where(d >= 0, d, d + (1 << cats) - 1)
    return cats.ravel().tolist(), extra.ravel().tolist()


def encode(image: np.ndarray, predictor: int = 1, precision: int | None = None) -> bytes:
    """A lossless JPEG stream of a 2-D unsigned image (uint8 or uint16)."""
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype.kind != "u":
        raise ValueError("a 2-D unsigned image")
    precision = precision or 8 * image.itemsize
    rows, cols = image.shape
    cats, extra = _bits(image.astype(np.int64) - _predict(image, predictor, precision))
    # one Huffman table: categories 0-16, each code 5 bits (codes 0..16 of length 5)
    out = bytearray(b"\xff\xd8")
    out += b"\xff\xc3" + struct.pack(">HBHHB", 11, precision, rows, cols, 1) + b"\x01\x11\x00"
    counts = [0] * 16
    counts[4] = 17
    out += b"\xff\xc4" + struct.pack(">HB", 3 + 16 + 17, 0x00) + bytes(counts) + bytes(range(17))
    out += b"\xff\xda" + struct.pack(">HB", 8, 1) + b"\x01\x00" + bytes([predictor, 0, 0])
    acc, n = 0, 0
    data = bytearray()
    for cat, bits in zip(cats, extra):
        acc = (acc << 5) | cat
        n += 5
        if 0 < cat < 16:
            acc = (acc << cat) | (bits & ((1 << cat) - 1))
            n += cat
        while n >= 8:
            n -= 8
            byte = (acc >> n) & 0xFF
            data.append(byte)
            if byte == 0xFF:
                data.append(0x00)
        acc &= (1 << n) - 1
    if n:
        byte = ((acc << (8 - n)) | ((1 << (8 - n)) - 1)) & 0xFF   # pad with 1-bits
        data.append(byte)
        if byte == 0xFF:
            data.append(0x00)
    return bytes(out + data + b"\xff\xd9")
