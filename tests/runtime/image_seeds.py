"""Seed image files for the image reader's fuzz test (``test_fuzz_image_io.py``): valid files of
every format, depth and layout the reader meets, written with OpenCV, and with Pillow where
OpenCV cannot write them (CMYK, palette, multi-frame TIFF / WebP / GIF).

Each seed is ``(name, bytes, expected)``: ``expected`` is ``"ok"`` (must decode to an image),
``"error"`` (must be refused with :class:`~fv_runtime.image_io.ImageError`) or ``"any"``.
"""

from __future__ import annotations

import io

import cv2
import numpy as np

SIDE = 48  # above the reader's 32-pixel minimum, small enough to decode fast


def _cv(ext: str, img: np.ndarray, params: tuple[int, ...] = ()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    assert ok, ext
    return buf.tobytes()


def _pil(frames, fmt: str, **kw) -> bytes:
    out = io.BytesIO()
    first, *rest = frames
    if rest:
        kw.update(save_all=True, append_images=rest)
    first.save(out, fmt, **kw)
    return out.getvalue()


def _tiff_header(width: int, height: int, photometric: int = 2, spp: int = 3) -> bytes:
    """A little-endian TIFF whose first IFD declares ``width x height`` pixels of 8 bits, with
    one strip of 8 zero bytes: a header that claims a huge image but holds no pixels."""
    entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 8), (259, 3, 1, 1),
               (262, 3, 1, photometric), (273, 4, 1, 0), (277, 3, 1, spp), (278, 4, 1, height),
               (279, 4, 1, 8)]
    n = len(entries)
    ifd_end = 8 + 2 + 12 * n + 4
    body = b"II*\x00" + (8).to_bytes(4, "little") + n.to_bytes(2, "little")
    for tag, kind, count, value in entries:
        if tag == 273:
            value = ifd_end
        body += tag.to_bytes(2, "little") + kind.to_bytes(2, "little") + count.to_bytes(4, "little")
        body += value.to_bytes(4, "little") if kind == 4 else value.to_bytes(2, "little") + b"\x00\x00"
    return body + b"\x00\x00\x00\x00" + b"\x00" * 8


def seed_files() -> list[tuple[str, bytes, str]]:
    """Every seed file (see the module docstring)."""
    from PIL import Image

    rng = np.random.default_rng(0)
    colour = rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8)
    gray = colour[..., 0].copy()
    bgra = np.dstack([colour, rng.integers(0, 256, (SIDE, SIDE), dtype=np.uint8)])
    deep = rng.integers(0, 65536, (SIDE, SIDE, 3), dtype=np.uint16)
    deep_alpha = rng.integers(0, 65536, (SIDE, SIDE, 4), dtype=np.uint16)
    unit = rng.random((SIDE, SIDE, 3), dtype=np.float32)
    rgb_pil = Image.fromarray(colour[..., ::-1])
    frames = [Image.fromarray(np.roll(colour, k, axis=1)) for k in range(3)]
    seeds = [
        ("colour.jpg", _cv(".jpg", colour), "ok"),
        ("progressive.jpg", _cv(".jpg", colour, (cv2.IMWRITE_JPEG_PROGRESSIVE, 1)), "ok"),
        ("gray.jpg", _cv(".jpg", gray), "ok"),
        ("cmyk.jpg", _pil([rgb_pil.convert("CMYK")], "JPEG"), "ok"),
        ("colour.png", _cv(".png", colour), "ok"),
        ("gray.png", _cv(".png", gray), "ok"),
        ("alpha.png", _cv(".png", bgra), "ok"),
        ("deep.png", _cv(".png", deep), "ok"),
        ("deep_alpha.png", _cv(".png", deep_alpha), "ok"),
        ("palette.png", _pil([rgb_pil.convert("P")], "PNG"), "ok"),
        ("gray_alpha.png", _pil([rgb_pil.convert("LA")], "PNG"), "ok"),
        ("colour.bmp", _cv(".bmp", colour), "ok"),
        ("colour.tif", _cv(".tif", colour), "ok"),
        ("deep.tif", _cv(".tif", deep), "ok"),
        ("alpha.tif", _cv(".tif", bgra), "ok"),
        ("float.tif", _cv(".tif", unit), "ok"),
        ("float_out_of_range.tif", _cv(".tif", unit * 4.0 - 1.0), "error"),
        ("cmyk.tif", _pil([rgb_pil.convert("CMYK")], "TIFF"), "ok"),
        ("pages.tif", _pil(frames, "TIFF"), "ok"),
        ("lossy.webp", _cv(".webp", colour, (cv2.IMWRITE_WEBP_QUALITY, 80)), "ok"),
        ("lossless.webp", _cv(".webp", colour, (cv2.IMWRITE_WEBP_QUALITY, 101)), "ok"),
        ("alpha.webp", _cv(".webp", bgra, (cv2.IMWRITE_WEBP_QUALITY, 101)), "ok"),
        ("animated.webp", _pil(frames, "WEBP", duration=100, loop=0), "any"),
        ("animated.gif", _pil(frames, "GIF", duration=100, loop=0), "any"),
        ("one_pixel.png", _cv(".png", colour[:1, :1]), "error"),
        ("one_pixel.jpg", _cv(".jpg", colour[:1, :1]), "error"),
        ("one_pixel.webp", _cv(".webp", colour[:1, :1]), "error"),
        ("one_pixel.tif", _cv(".tif", colour[:1, :1]), "error"),
        ("wide.png", _cv(".png", np.zeros((SIDE, 60_000), np.uint8)), "ok"),  # 2.9 M pixels
        ("wide_huge.png", _cv(".png", np.zeros((1_000, 60_000), np.uint8)), "error"),  # 60 M pixels
        ("wide_huge.jpg", _cv(".jpg", np.zeros((1_000, 60_000), np.uint8)), "error"),
        ("wide_huge.tif", _tiff_header(60_000, 1_000), "error"),
        ("bomb.tif", _tiff_header(30_000, 30_000), "error"),  # 2.7 GB if it were decoded
        ("empty.png", b"", "error"),
    ]
    return seeds
