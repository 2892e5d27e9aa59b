"""Checked JPEG decoding: a frame whose bytes are damaged is reported, never silently turned into grey pixels.

libjpeg (inside OpenCV) decodes damaged entropy data with a warning ("Corrupt JPEG data: N extraneous bytes
before marker", "Premature end of JPEG file") printed on the process's stderr, and returns an image that is grey
from the damage on. :func:`decode_checked` catches both kinds of damage:

1. the structure, read here: SOI first, every marker segment whole, a frame header (SOF) and a scan (SOS), in the
   entropy-coded data only stuffed ``FF 00``, restart markers ``RST0..7`` in sequence, fill bytes or the next
   marker, and EOI at the end;
2. the decoder's own messages: libjpeg's warnings are read from file descriptor 2 while OpenCV decodes (and not
   let through), and any of them makes the frame bad.

Convention: the image is (H, W, 3) uint8 BGR, OpenCV's order; a problem is a short phrase without the frame's
name (the caller names file, segment, camera and timestamp).
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading

import cv2
import numpy as np

_SOI, _EOI, _SOS = 0xD8, 0xD9, 0xDA
_RST = range(0xD0, 0xD8)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_STANDALONE = {0x01, *_RST}  # TEM and RSTn carry no length
_STDERR_LOCK = threading.Lock()
#: A line captured while decoding with one of these words is the decoder's (libjpeg's messages all have one);
#: any other line (a progress bar another thread drew meanwhile) is passed on to stderr.
_DECODER_WORDS = ("jpeg", "jfif", "marker", "huffman", "corrupt", "premature", "warning", "sos", "sof", "scan")


def structure_problem(data: bytes) -> str | None:
    """What is wrong with the marker structure and entropy-coded data of a baseline or progressive JPEG.

    Returns:
        None when the structure is whole, else a short description with the byte offset.
    """
    buf = np.frombuffer(data, np.uint8)
    n = len(buf)
    if n < 4 or buf[0] != 0xFF or buf[1] != _SOI:
        return "no JPEG start marker (SOI)"
    i, frame, scans = 2, False, 0
    while True:
        if i >= n - 1:
            return "premature end of the file (no EOI marker)"
        if buf[i] != 0xFF:
            return f"no marker at byte {i} (0x{int(buf[i]):02X})"
        while i < n - 1 and buf[i + 1] == 0xFF:  # fill bytes before a marker
            i += 1
        if i >= n - 1:
            return "premature end of the file (no EOI marker)"
        marker = int(buf[i + 1])
        if marker == _EOI:
            if not frame or scans == 0:
                return "EOI before any frame or scan"
            return None
        if marker in _STANDALONE or marker == 0x00:
            return f"unexpected marker 0xFF{marker:02X} at byte {i}"
        if i + 3 >= n:
            return "premature end of the file (a marker segment is cut)"
        length = int(buf[i + 2]) << 8 | int(buf[i + 3])
        if length < 2 or i + 2 + length > n:
            return f"marker 0xFF{marker:02X} at byte {i}: length {length} runs past the end of the file"
        frame |= marker in _SOF
        i += 2 + length
        if marker != _SOS:
            continue
        if not frame:
            return f"scan at byte {i} before any frame header (SOF)"
        scans += 1
        i, problem = _entropy_end(buf, i)
        if problem:
            return problem


def _entropy_end(buf: np.ndarray, start: int) -> tuple[int, str | None]:
    """Walk the entropy-coded data from ``start`` to the marker that ends it; (its offset, a problem or None)."""
    ff = np.flatnonzero(buf[start:-1] == 0xFF) + start
    expected_rst = 0
    for j in ff:
        nxt = int(buf[j + 1])
        if nxt == 0x00 or nxt == 0xFF:  # a stuffed 0xFF, or fill bytes before a marker
            continue
        if 0xD0 <= nxt <= 0xD7:
            if nxt - 0xD0 != expected_rst:
                return int(j), f"restart marker RST{nxt - 0xD0} at byte {int(j)}, expected RST{expected_rst}"
            expected_rst = (expected_rst + 1) % 8
            continue
        if nxt in _STANDALONE or nxt < 0xC0:
            return int(j), f"corrupt entropy-coded data: 0xFF{nxt:02X} at byte {int(j)}"
        return int(j), None  # the next marker segment (EOI, DHT, SOS of the next scan ...)
    return len(buf), "premature end of the file (the scan data is cut)"


def _decode_capturing_stderr(data: bytes) -> tuple[np.ndarray | None, str]:
    """``cv2.imdecode`` with file descriptor 2 redirected to a temporary file: (image or None, what was printed)."""
    with _STDERR_LOCK, tempfile.TemporaryFile() as capture:
        sys.stderr.flush()
        saved = os.dup(2)
        try:
            os.dup2(capture.fileno(), 2)
            try:
                image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            finally:
                os.dup2(saved, 2)
        finally:
            os.close(saved)
        capture.seek(0)
        text = capture.read().decode(errors="replace")
    return image, text


def decode_checked(data: bytes) -> tuple[np.ndarray | None, str | None]:
    """Decode a JPEG, refusing damaged ones.

    Returns:
        ``(image, None)``: the (H, W, 3) uint8 BGR image of a whole JPEG; ``(None, problem)``: the structure is
        broken, the decoder failed, or it warned (libjpeg's "Corrupt JPEG data ..."), with what was wrong.
    """
    problem = structure_problem(data)
    if problem:
        return None, problem
    image, messages = _decode_capturing_stderr(data)
    lines = [line.strip() for line in messages.splitlines() if line.strip()]
    decoder = [line for line in lines if any(word in line.lower() for word in _DECODER_WORDS)]
    others = [line for line in lines if line not in decoder]
    if others:  # something else wrote to stderr meanwhile (another thread): pass it on
        print("\n".join(others), file=sys.stderr)
    if decoder:
        return None, f"the decoder warned: {decoder[0]}"
    if image is None:
        return None, f"cannot decode the JPEG ({len(data)} bytes)"
    return image, None
