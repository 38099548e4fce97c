"""Tests of fv_runtime.image_io: reading photos, conversions and their notes, input expansion."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from fv_runtime.image_io import (
    IMAGE_SUFFIXES,
    MAX_PIXELS,
    ImageError,
    as_rgb_image,
    expand_inputs,
    read_image,
    unique_stems,
)


def _write(path: Path, img: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), img)
    return path


def _jpeg_with_orientation(img_bgr: np.ndarray, orientation: int) -> bytes:
    """A JPEG of ``img_bgr`` with an EXIF APP1 segment holding only the Orientation tag."""
    ok, buf = cv2.imencode(".jpg", img_bgr, [cv2.IMWRITE_JPEG_QUALITY, 100])
    assert ok
    ifd = struct.pack(">H", 1) + struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(">I", 0)
    app1 = b"Exif\x00\x00" + b"MM\x00\x2a" + struct.pack(">I", 8) + ifd
    data = buf.tobytes()
    return data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:]


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(ImageError, match=r"nope\.jpg does not exist"):
        read_image(tmp_path / "nope.jpg")
    with pytest.raises(ImageError, match="is a folder, not an image file"):
        read_image(tmp_path)


@pytest.mark.parametrize("content", [b"", b"hello, not a picture", b"\xff\xd8\xff\xe0 truncated jpeg"])
def test_not_an_image(tmp_path, content):
    (tmp_path / "bad.png").write_bytes(content)
    with pytest.raises(ImageError, match=r"bad\.png is not an image OpenCV can read"):
        read_image(tmp_path / "bad.png")


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".webp"])
def test_too_small(tmp_path, ext):
    path = _write(tmp_path / f"tiny{ext}", np.zeros((20, 40, 3), np.uint8))
    with pytest.raises(ImageError, match=r"tiny.*too small, 40 x 20 pixels; each side must be at least 32"):
        read_image(path)


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp"])
def test_huge_image_refused_from_header(tmp_path, ext, monkeypatch):
    path = _write(tmp_path / f"big{ext}", np.zeros((100, 120, 3), np.uint8))
    monkeypatch.setattr("fv_runtime.image_io.MAX_PIXELS", 10_000)
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("decoded a huge image"))
    with pytest.raises(ImageError, match=r"huge image, 120 x 100 = 12,000 pixels; the limit is 10,000"):
        read_image(path)


def test_huge_image_message_names_the_real_limit():
    with pytest.raises(ImageError, match=f"limit is {MAX_PIXELS:,} pixels"):
        as_rgb_image(np.broadcast_to(np.uint8(0), (8000, 7000)))


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".tiff", ".webp"])
def test_bgr_file_becomes_rgb(tmp_path, ext):
    bgr = np.zeros((40, 50, 3), np.uint8)
    bgr[..., 2] = 255  # pure red in OpenCV's BGR order
    img = read_image(_write(tmp_path / f"red{ext}", bgr))
    assert img.rgb.shape == (40, 50, 3) and img.rgb.dtype == np.uint8
    assert (img.rgb[..., 0] >= 250).all() and (img.rgb[..., 1:] <= 5).all()
    assert img.name == f"red{ext}" and img.path == tmp_path / f"red{ext}" and img.notes == ()


def test_grayscale(tmp_path):
    gray = np.arange(40 * 50, dtype=np.uint8).reshape(40, 50)
    img = read_image(_write(tmp_path / "g.png", gray))
    np.testing.assert_array_equal(img.rgb, np.repeat(gray[..., None], 3, axis=2))
    assert img.notes == ("converted grayscale to RGB",)


def test_rgba_composited_over_white(tmp_path):
    bgra = np.zeros((40, 40, 4), np.uint8)
    bgra[..., 0] = 200  # blue
    bgra[:20, :, 3] = 255  # top half opaque, bottom half transparent
    bgra[20:30, :, 3] = 51  # 20 % opaque
    img = read_image(_write(tmp_path / "a.png", bgra))
    assert (img.rgb[0, 0] == (0, 0, 200)).all()
    assert (img.rgb[35, 0] == 255).all()
    assert tuple(img.rgb[25, 0]) == (204, 204, 244)  # 0.2 * 200 + 0.8 * 255 = 244
    assert img.notes == ("dropped the alpha channel (composited over white)",)


def test_16_bit(tmp_path):
    bgr = np.zeros((40, 40, 3), np.uint16)
    bgr[..., 0] = 65535
    bgr[..., 1] = np.arange(40, dtype=np.uint16) * 1000  # varies along x
    bgr[..., 2] = 257 * 100 + 128  # rounds down to 100
    img = read_image(_write(tmp_path / "deep.png", bgr))
    assert (img.rgb[..., 2] == 255).all() and (img.rgb[..., 0] == 100).all()
    np.testing.assert_array_equal(img.rgb[0, :, 1], np.round(np.arange(40) * 1000 / 257))
    assert img.notes == ("scaled 16-bit to 8-bit",)


def test_16_bit_rgba_composited_over_white(tmp_path):
    # colour (1, 0.5, 0) at alpha 0, 1/4, 3/4 and 1 (16-bit), over white: c * a + (1 - a)
    rgba = np.zeros((40, 40, 4), np.uint16)
    rgba[..., 0], rgba[..., 1] = 65535, 128 * 257  # 0.50196 = 128 / 255
    rgba[:10, :, 3], rgba[10:20, :, 3], rgba[20:30, :, 3], rgba[30:, :, 3] = 0, 16384, 49151, 65535
    expected = {0: (255, 255, 255),
                10: (255, 223, 191),  # g: 128 * 0.25 + 255 * 0.75 = 223.25; b: 255 * 0.75 = 191.25
                20: (255, 160, 64),  # g: 128 * 0.75 + 255 * 0.25 = 159.75; b: 255 * 0.25 = 63.75
                30: (255, 128, 0)}
    img = as_rgb_image(rgba)
    assert img.notes == ("scaled 16-bit to 8-bit", "dropped the alpha channel (composited over white)")
    read = read_image(_write(tmp_path / "deep.png", rgba[..., [2, 1, 0, 3]]))  # BGRA on disk
    for got in (img.rgb, read.rgb):
        for row, colour in expected.items():
            assert (got[row:row + 10] == colour).all(), (row, got[row, 0])


def test_float_tiff(tmp_path):
    img = read_image(_write(tmp_path / "f.tiff", np.full((40, 40, 3), 0.5, np.float32)))
    assert (img.rgb == 128).all() and img.notes == ("scaled float values in [0, 1] to 8-bit",)
    _write(tmp_path / "hdr.tiff", np.full((40, 40, 3), 2.0, np.float32))
    with pytest.raises(ImageError, match=r"hdr\.tiff: float pixel values must lie in \[0, 1\], got values in \[2, 2\]"):
        read_image(tmp_path / "hdr.tiff")


@pytest.mark.parametrize(
    "orientation, shape, red_at",
    [(1, (40, 60), (0, 0)), (3, (40, 60), (-1, -1)), (6, (60, 40), (0, -1)), (8, (60, 40), (-1, 0))],
)
def test_jpeg_exif_orientation_is_applied(tmp_path, orientation, shape, red_at):
    bgr = np.zeros((40, 60, 3), np.uint8)
    bgr[:20, :30, 2] = 255  # red block in the stored image's top-left corner
    (tmp_path / "o.jpg").write_bytes(_jpeg_with_orientation(bgr, orientation))
    img = read_image(tmp_path / "o.jpg")
    assert img.rgb.shape[:2] == shape and img.rgb[red_at][0] > 240
    assert [n for n in img.notes if "EXIF" in n] == ([] if orientation == 1 else [img.notes[0]])
    if orientation == 6:
        assert img.notes == ("applied the EXIF orientation 6 (rotated 90 degrees clockwise)",)


def test_unicode_path(tmp_path):
    img = read_image(_write(tmp_path / "x.png", np.zeros((40, 40, 3), np.uint8)).rename(tmp_path / "visage-é-顔.png"))
    assert img.name == "visage-é-顔.png"


def test_as_rgb_image_keeps_rgb_order_and_copies():
    a = np.zeros((40, 40, 3), np.uint8)
    a[..., 0] = 255
    img = as_rgb_image(a, name="frame")
    assert (img.rgb[..., 0] == 255).all() and img.name == "frame" and img.path is None and img.notes == ()
    assert not np.shares_memory(img.rgb, a)


def test_as_rgb_image_conversions():
    gray = as_rgb_image(np.full((40, 40), 1.0))
    assert (gray.rgb == 255).all()
    assert gray.notes == ("scaled float values in [0, 1] to 8-bit", "converted grayscale to RGB")
    rgba = np.zeros((40, 40, 4), np.uint16)
    rgba[..., 3] = 65535
    img = as_rgb_image(rgba)
    assert (img.rgb == 0).all() and img.notes == ("scaled 16-bit to 8-bit", "dropped the alpha channel (fully opaque)")
    la = np.zeros((40, 40, 2), np.uint8)  # black, fully transparent -> white
    assert (as_rgb_image(la).rgb == 255).all()


@pytest.mark.parametrize(
    "array, message",
    [
        (np.zeros((40,), np.uint8), r"expected an \[H, W\] or \[H, W, C\] image array, got shape \[40\]"),
        (np.zeros((40, 40, 5), np.uint8), r"expected 1, 2, 3 or 4 channels, got shape \[40, 40, 5\]$"),
        (np.zeros((3, 40, 40), np.uint8), r"got shape \[3, 40, 40\] \(channels first\?"),
        (np.zeros((40, 40, 3), np.int32), r"unsupported pixel type int32"),
        (np.zeros((40, 40, 3), bool), r"unsupported pixel type bool"),
        (np.full((40, 40, 3), np.nan, np.float32), r"non-finite values"),
        (np.full((40, 40, 3), -0.5), r"must lie in \[0, 1\], got values in \[-0.5, -0.5\]"),
        (np.zeros((40, 31, 3), np.uint8), r"too small, 31 x 40 pixels"),
    ],
)
def test_as_rgb_image_errors(array, message):
    with pytest.raises(ImageError, match=r"^cam0: .*" + message):
        as_rgb_image(array, name="cam0")


def test_expand_inputs(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    for name in ["b.JPG", "a.png", "c.webp", "notes.txt", ".hidden.jpg", "z.Tiff"]:
        (d / name).write_bytes(b"x")
    (d / "sub.jpg").mkdir()  # a folder with an image suffix is not a file
    odd = tmp_path / "odd.xyz"
    odd.write_bytes(b"x")
    got = expand_inputs([d, str(odd), d / "a.png", tmp_path / "photos" / ".." / "photos" / "b.JPG"])
    assert got == [d / "a.png", d / "b.JPG", d / "c.webp", d / "z.Tiff", odd]
    assert expand_inputs([]) == []


def test_expand_inputs_errors(tmp_path):
    with pytest.raises(ImageError, match=r"input .*missing does not exist"):
        expand_inputs([tmp_path / "missing"])
    (tmp_path / "readme.txt").write_text("hi")
    message = f"folder {tmp_path} holds no images (looked for {', '.join(IMAGE_SUFFIXES)})"
    with pytest.raises(ImageError, match=re.escape(message)):
        expand_inputs([tmp_path])


def test_unique_stems():
    got = unique_stems(["a/face.jpg", "b/face.png", "c/face-2.jpg", "d/Face.bmp", "e/x.png"])
    assert got == ["face", "face-3", "face-2", "Face-4", "x"]
    assert unique_stems([]) == []
