"""``rp2build.sources.jpeg``: damaged JPEGs are refused with what is wrong; libjpeg's warnings never leak."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rp2build.sources.jpeg import decode_checked, structure_problem


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), (5, 5), 0)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return data.tobytes()


def test_a_whole_jpeg_decodes(jpeg):
    image, problem = decode_checked(jpeg)
    assert problem is None and image.shape == (240, 320, 3) and image.dtype == np.uint8


def test_a_broken_start_marker(jpeg):
    assert decode_checked(b"\x00" + jpeg[1:]) == (None, "no JPEG start marker (SOI)")


def test_a_cut_file(jpeg):
    image, problem = decode_checked(jpeg[: len(jpeg) // 2])
    assert image is None and "premature end" in problem


def test_a_decoder_warning_is_caught_and_not_printed(jpeg, capfd):
    """Scan data cut short but closed by EOI: the structure is whole, libjpeg warns; the warning is the result."""
    damaged = jpeg[: len(jpeg) // 2] + b"\xff\xd9"
    assert structure_problem(damaged) is None
    image, problem = decode_checked(damaged)
    assert image is None and "Corrupt JPEG data" in problem
    assert capfd.readouterr().err == ""


def test_flipped_bytes(jpeg):
    rng = np.random.default_rng(1)
    caught = 0
    for _ in range(20):
        data = bytearray(jpeg)
        for q in rng.choice(np.arange(700, len(data) - 2), size=500, replace=False):
            data[q] ^= 0xFF
        caught += decode_checked(bytes(data))[0] is None
    assert caught == 20


def test_restart_markers_out_of_sequence():
    rng = np.random.default_rng(2)
    image = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_RST_INTERVAL, 1])
    data = bytearray(data.tobytes())
    rst = [i for i in range(len(data) - 1) if data[i] == 0xFF and 0xD0 <= data[i + 1] <= 0xD7]
    assert ok and len(rst) > 2 and decode_checked(bytes(data))[1] is None
    data[rst[1] + 1] = 0xD5
    assert "restart marker" in structure_problem(bytes(data))
