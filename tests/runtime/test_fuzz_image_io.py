"""Fuzz test of the image reader (:func:`fv_runtime.image_io.read_image`): truncated, bit-flipped,
overwritten, mislabelled and random files of every format end in a valid ``[H, W, 3] uint8``
image or an :class:`ImageError` with a message, never another exception; plus regression tests
of the bugs the fuzzing found.

Seeds: ``image_seeds.py``; settings (bounded examples, no database): ``fuzz_settings.py``.
"""

from __future__ import annotations

import functools
import os
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fuzz_settings import fuzz
from image_seeds import seed_files
from fv_runtime.image_io import MAX_FILE_BYTES, MAX_PIXELS, MIN_SIDE, ImageError, _header_info, read_image

SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp", ".gif", ".bmp", "")
MAGICS = (b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*", b"II+\x00", b"RIFF\x00\x00\x00\x00WEBP",
          b"GIF89a", b"BM", b"")


@functools.cache
def _seeds() -> tuple[tuple[str, bytes, str], ...]:
    return tuple(seed_files())


def _nonempty() -> list[tuple[str, bytes, str]]:
    return [s for s in _seeds() if s[1]]


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_images")


def _outcome(folder: Path, name: str, data: bytes):
    """Read ``data`` saved as ``name``: the image, or None after an ImageError with a message;
    any other exception fails the test."""
    path = folder / name
    path.write_bytes(data)
    try:
        img = read_image(path)
    except ImageError as exc:
        assert str(exc).strip(), "an ImageError without a message"
        return None
    finally:
        path.unlink()
    h, w = img.rgb.shape[:2]
    assert img.rgb.dtype == np.uint8 and img.rgb.ndim == 3 and img.rgb.shape[2] == 3
    assert img.rgb.flags.c_contiguous and min(h, w) >= MIN_SIDE and h * w <= MAX_PIXELS
    return img


@pytest.mark.parametrize("seed", _seeds(), ids=lambda s: s[0])
def test_seed_files_read_as_expected(folder, seed):
    """Every seed as written: the valid ones read (with the size their header gives), the
    invalid ones (1x1, huge, empty, out-of-range float) are refused by ImageError."""
    name, data, expected = seed
    img = _outcome(folder, name, data)
    if expected == "ok":
        assert img is not None, f"{name} was refused"
        size, _ = _header_info(data)
        if size is not None:  # the pre-decode size check reads the same size the decoder gives
            assert tuple(size) == img.size
    elif expected == "error":
        assert img is None, f"{name} was read, {img.size}"


@fuzz(300)
@given(seed=st.sampled_from(_nonempty()), cut=st.floats(0.0, 1.0, exclude_max=True),
       suffix=st.sampled_from(SUFFIXES))
def test_truncated_files(folder, seed, cut, suffix):
    name, data, _ = seed
    _outcome(folder, f"cut{suffix}", data[: int(cut * len(data))])


@fuzz(300)
@given(seed=st.sampled_from(_nonempty()), data=st.data())
def test_bit_flipped_files(folder, seed, data):
    """1-16 flipped bits, mostly in the first 256 bytes (headers, chunk lengths, markers)."""
    name, raw, _ = seed
    b = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 16), label="flips")):
        top = len(b) if data.draw(st.booleans(), label="anywhere") else min(len(b), 256)
        b[data.draw(st.integers(0, top - 1), label="byte")] ^= 1 << data.draw(st.integers(0, 7), label="bit")
    _outcome(folder, name, bytes(b))


@fuzz(200)
@given(seed=st.sampled_from(_nonempty()), data=st.data())
def test_overwritten_and_spliced_files(folder, seed, data):
    """A run of bytes replaced by random ones (a header field, a length), or cut out."""
    name, raw, _ = seed
    at = data.draw(st.integers(0, len(raw) - 1), label="at")
    junk = data.draw(st.binary(min_size=0, max_size=16), label="junk")
    length = data.draw(st.integers(0, 16), label="replaced")
    _outcome(folder, name, raw[:at] + junk + raw[at + length:])


@fuzz(100)
@given(seed=st.sampled_from(_nonempty()), suffix=st.sampled_from(SUFFIXES))
def test_mislabelled_files_read_by_content(folder, seed, suffix):
    """A file under another format's name (PNG bytes named .jpg, ...) reads exactly as under its
    own name: the content decides, never the suffix."""
    name, data, _ = seed
    own, other = _outcome(folder, name, data), _outcome(folder, f"mislabelled{suffix}", data)
    assert (own is None) == (other is None)
    if own is not None:
        np.testing.assert_array_equal(own.rgb, other.rgb)
        assert own.notes == other.notes


@fuzz(200)
@given(magic=st.sampled_from(MAGICS), body=st.binary(max_size=512), suffix=st.sampled_from(SUFFIXES))
def test_random_bytes_behind_a_magic_number(folder, magic, body, suffix):
    _outcome(folder, f"random{suffix}", magic + body)


# regression tests of what the fuzzing found, and the refusals it cannot reach


@pytest.mark.parametrize("length", range(16, 24))
def test_png_cut_inside_its_size_field(tmp_path, length):
    """Found by the truncation fuzzing: a PNG cut between its IHDR tag and the end of its size
    raised struct.error."""
    ok, buf = cv2.imencode(".png", np.zeros((40, 40), np.uint8))
    (tmp_path / "cut.png").write_bytes(buf.tobytes()[:length])
    with pytest.raises(ImageError, match=r"cut\.png is not an image OpenCV can read"):
        read_image(tmp_path / "cut.png")


def _tiff(width: int, height: int, big: bool = False) -> bytes:
    """A TIFF (or BigTIFF) header alone that declares ``width x height`` pixels."""
    if big:
        entries = b"".join(struct.pack("<HHQQ", tag, 16, 1, v) for tag, v in ((256, width), (257, height)))
        return b"II+\x00" + struct.pack("<HHQ", 8, 0, 16) + struct.pack("<Q", 2) + entries + bytes(8)
    entries = b"".join(struct.pack("<HHII", tag, 4, 1, v) for tag, v in ((256, width), (257, height)))
    return b"II*\x00" + struct.pack("<IH", 8, 2) + entries + bytes(4)


def _webp_vp8x(width: int, height: int) -> bytes:
    chunk = b"VP8X" + struct.pack("<I", 10) + bytes(4) + (width - 1).to_bytes(3, "little") + (height - 1).to_bytes(3, "little")
    return b"RIFF" + struct.pack("<I", 4 + len(chunk)) + b"WEBP" + chunk


@pytest.mark.parametrize("name, data", [
    ("bomb.tif", _tiff(30_000, 30_000)),
    ("bomb_big.tif", _tiff(30_000, 30_000, big=True)),
    ("bomb.webp", _webp_vp8x(16_000, 16_000)),
    ("bomb.gif", b"GIF89a" + struct.pack("<HH", 65_000, 65_000) + bytes(7)),
])
def test_huge_tiff_webp_gif_refused_before_decoding(tmp_path, monkeypatch, name, data):
    """A small file whose header declares gigabytes of pixels is refused from its header, as
    JPEG, PNG and BMP already were (OpenCV would allocate the whole image first)."""
    (tmp_path / name).write_bytes(data)
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("decoded a huge image"))
    with pytest.raises(ImageError, match=r"huge image, \d+ x \d+ = [\d,]+ pixels; the limit is"):
        read_image(tmp_path / name)


def test_header_sizes_of_tiff_webp_gif_match_the_decoder():
    """The pre-decode sizes of the formats that gained one, on real files of another size."""
    from PIL import Image

    img = np.zeros((37, 53, 3), np.uint8)
    for ext, params in ((".tif", ()), (".webp", (cv2.IMWRITE_WEBP_QUALITY, 80)), (".webp", (cv2.IMWRITE_WEBP_QUALITY, 101))):
        ok, buf = cv2.imencode(ext, img, list(params))
        assert _header_info(buf.tobytes())[0] == (53, 37), (ext, params)
    import io

    for fmt, kw in (("GIF", {}), ("WEBP", {"save_all": True, "append_images": [Image.new("RGB", (53, 37))]}),
                    ("TIFF", {"save_all": True, "append_images": [Image.new("RGB", (20, 10))]})):
        out = io.BytesIO()
        Image.new("RGB", (53, 37)).save(out, fmt, **kw)
        assert _header_info(out.getvalue())[0] == (53, 37), fmt


def test_not_a_regular_file(tmp_path):
    if not hasattr(os, "mkfifo"):
        pytest.skip("no named pipes here")
    os.mkfifo(tmp_path / "pipe.jpg")  # reading it would block for ever
    with pytest.raises(ImageError, match=r"pipe\.jpg is not a regular file"):
        read_image(tmp_path / "pipe.jpg")


def test_file_too_large_is_refused_unread(tmp_path):
    path = tmp_path / "large.png"
    with open(path, "wb") as fh:
        fh.truncate(MAX_FILE_BYTES + 1)  # sparse: no disk used
    with pytest.raises(ImageError, match=r"large\.png: file too large, [\d,]+ bytes; the limit is"):
        read_image(path)


@pytest.mark.parametrize("name", ["a\x00b.png", "x" * 5000 + ".png"])
def test_unusable_names(tmp_path, name):
    """A NUL in the name raised ValueError, a name too long OSError; both are ImageErrors now."""
    with pytest.raises(ImageError, match="cannot be read"):
        read_image(tmp_path / name)
