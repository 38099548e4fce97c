"""Reading input photos into ``[H, W, 3] uint8`` RGB arrays, with clear errors for unusable ones.

:func:`read_image` reads a file, :func:`as_rgb_image` checks an array an API user passes in;
both return a :class:`LoadedImage` whose ``notes`` say which conversions were done (grayscale to
RGB, alpha composited over white, 16-bit or float scaled to 8-bit, EXIF orientation applied).
:func:`expand_inputs` turns command-line arguments (files and folders) into a list of files and
:func:`unique_stems` names one output folder per input.

EXIF orientation: OpenCV applies a JPEG's EXIF orientation tag whenever the decode flags are not
``IMREAD_UNCHANGED`` (and lack ``IMREAD_IGNORE_ORIENTATION``), and ignores it under
``IMREAD_UNCHANGED``. JPEGs have no alpha and (for us) 8-bit samples, so they are decoded with
``IMREAD_ANYCOLOR`` -- 8-bit, grayscale kept, orientation applied, as a photo viewer shows them;
every other format is decoded with ``IMREAD_UNCHANGED`` to keep its alpha channel and 16-bit depth,
and an orientation tag in a PNG, WebP or TIFF file is not applied.

Image sizes: at most :data:`MAX_PIXELS` pixels and at least :data:`MIN_SIDE` pixels a side. For
JPEG, PNG, BMP, TIFF (the first page), WebP and GIF the size is read from the file header, so a
huge image (a small file that decodes to gigabytes) is refused before it is decoded; the other
formats OpenCV reads are checked after decoding (OpenCV itself refuses more than 2^30 pixels).
Files over :data:`MAX_FILE_BYTES` and anything but a regular file are refused unread.

Multi-page TIFF and animated WebP or GIF files give their first frame (OpenCV's ``imdecode``).
A damaged file ends in :class:`ImageError` (or, where the decoder recovers, in an image);
``tests/runtime/test_fuzz_image_io.py`` checks that on truncated, bit-flipped and mislabelled
files of every format.
"""

from __future__ import annotations

import os
import stat
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
MAX_PIXELS = 50_000_000
MIN_SIDE = 32
#: the largest file read: a 50 M pixel 16-bit RGBA TIFF, uncompressed, is 400 MB
MAX_FILE_BYTES = 1 << 30

#: what each EXIF orientation value (2..8) asks a reader to do to the stored pixels.
EXIF_ORIENTATIONS = {
    2: "mirrored left-right",
    3: "rotated 180 degrees",
    4: "mirrored top-bottom",
    5: "transposed",
    6: "rotated 90 degrees clockwise",
    7: "transversed",
    8: "rotated 90 degrees counter-clockwise",
}
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


class ImageError(ValueError):
    """An input image cannot be used (missing, unreadable, wrong size, shape or pixel type)."""


@dataclass(frozen=True)
class LoadedImage:
    """An input photo, ready for detection and fitting.

    Attributes:
        rgb: ``[H, W, 3] uint8`` RGB, C-contiguous, owned (never a view of the caller's array).
        name: the file name (``face.jpg``), or the name given to :func:`as_rgb_image`.
        notes: the conversions done, in order, e.g. ``"converted grayscale to RGB"``.
        path: the file read, or ``None`` for an in-memory array.
    """

    rgb: np.ndarray
    name: str
    notes: tuple[str, ...] = ()
    path: Path | None = None

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])


def _check_size(width: int, height: int, what: str) -> None:
    if width * height > MAX_PIXELS:
        raise ImageError(
            f"{what}: huge image, {width} x {height} = {width * height:,} pixels; the limit is {MAX_PIXELS:,} pixels"
        )
    if min(width, height) < MIN_SIDE:
        raise ImageError(f"{what}: image too small, {width} x {height} pixels; each side must be at least {MIN_SIDE}")


def _exif_orientation(tiff: bytes) -> int | None:
    """The Orientation tag (0x0112) of an EXIF block's first IFD (TIFF layout), or None."""
    try:
        order = {b"II": "<", b"MM": ">"}[tiff[:2]]
        (ifd,) = struct.unpack_from(order + "I", tiff, 4)
        (count,) = struct.unpack_from(order + "H", tiff, ifd)
        for k in range(count):
            tag, kind, _, value = struct.unpack_from(order + "HHIH", tiff, ifd + 2 + 12 * k)
            if tag == 0x0112 and kind == 3:
                return value
    except (KeyError, struct.error):
        pass
    return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` of a TIFF's (or BigTIFF's) first page, or None where the header does
    not say (the decoder then reports the damage)."""
    order = {b"II": "<", b"MM": ">"}[data[:2]]
    (version,) = struct.unpack_from(order + "H", data, 2)
    if version == 42:
        (ifd,) = struct.unpack_from(order + "I", data, 4)
        (count,) = struct.unpack_from(order + "H", data, ifd)
        entry, first, size = order + "HHI", ifd + 2, 12
    elif version == 43:
        (ifd,) = struct.unpack_from(order + "Q", data, 8)
        (count,) = struct.unpack_from(order + "Q", data, ifd)
        entry, first, size = order + "HHQ", ifd + 8, 20
    else:
        return None
    found = {}
    for k in range(min(count, 4096)):
        at = first + size * k
        tag, kind, _ = struct.unpack_from(entry, data, at)
        if tag in (256, 257) and kind in (3, 4, 16):  # SHORT, LONG, LONG8: the value is inline
            code = {3: "H", 4: "I", 16: "Q"}[kind]
            (found[tag],) = struct.unpack_from(order + code, data, at + struct.calcsize(entry))
    return (found[256], found[257]) if len(found) == 2 else None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` of a WebP file's canvas (simple lossy, lossless or extended), or None."""
    chunk = data[12:16]
    if chunk == b"VP8 " and data[23:26] == b"\x9d\x01\x2a":
        w, h = struct.unpack_from("<HH", data, 26)
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L" and data[20] == 0x2F:
        (bits,) = struct.unpack_from("<I", data, 21)
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":
        w = int.from_bytes(data[24:27], "little") + 1
        h = int.from_bytes(data[27:30], "little") + 1
        return (w, h) if len(data) >= 30 else None
    return None


def _header_info(data: bytes) -> tuple[tuple[int, int] | None, int | None]:
    """``((width, height) or None, EXIF orientation or None)`` from a JPEG, PNG, BMP, TIFF, WebP
    or GIF header; a header too short or damaged to say gives ``(None, None)``."""
    try:
        if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
            return struct.unpack_from(">II", data, 16), None
        if data[:2] == b"BM" and len(data) >= 26 and struct.unpack_from("<I", data, 14)[0] >= 40:
            w, h = struct.unpack_from("<ii", data, 18)
            return (abs(w), abs(h)), None
        if data[:2] in (b"II", b"MM"):
            return _tiff_size(data), None
        if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
            return _webp_size(data), None
        if data[:6] in (b"GIF87a", b"GIF89a"):
            return struct.unpack_from("<HH", data, 6), None
    except (IndexError, OverflowError, struct.error):  # OverflowError: an offset past any buffer
        return None, None
    if data[:3] != b"\xff\xd8\xff":
        return None, None
    size, orientation, i = None, None, 2
    try:
        while size is None:
            while data[i] == 0xFF and data[i + 1] == 0xFF:  # fill bytes
                i += 1
            if data[i] != 0xFF:
                break
            marker = data[i + 1]
            if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # standalone markers
                i += 2
                continue
            if marker == 0xDA:  # start of scan: no frame header before it
                break
            (length,) = struct.unpack_from(">H", data, i + 2)
            if marker in _JPEG_SOF:
                h, w = struct.unpack_from(">HH", data, i + 5)
                size = (w, h)
            elif marker == 0xE1 and data[i + 4 : i + 10] == b"Exif\x00\x00":
                orientation = _exif_orientation(data[i + 10 : i + 2 + length])
            i += 2 + length
    except (IndexError, struct.error):
        pass
    return size, orientation


def _to_rgb8(a: np.ndarray, bgr: bool, what: str) -> tuple[np.ndarray, list[str]]:
    """Validate an image array and convert it to ``[H, W, 3] uint8`` RGB; returns it and notes.

    ``a``: ``[H, W]`` or ``[H, W, C]`` with C in 1 (gray), 2 (gray + alpha), 3 (colour), 4
    (colour + alpha); uint8, uint16, or float in [0, 1]. ``bgr``: colour channels in BGR order.
    """
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim not in (2, 3):
        raise ImageError(f"{what}: expected an [H, W] or [H, W, C] image array, got shape {list(a.shape)}")
    if a.ndim == 3 and a.shape[2] not in (2, 3, 4):
        hint = " (channels first? the layout is [H, W, C])" if a.shape[0] in (1, 3, 4) else ""
        raise ImageError(f"{what}: expected 1, 2, 3 or 4 channels, got shape {list(a.shape)}{hint}")
    _check_size(int(a.shape[1]), int(a.shape[0]), what)
    notes = []
    if a.dtype == np.uint8:
        top = 255.0
    elif a.dtype == np.uint16:
        top = 65535.0
        notes.append("scaled 16-bit to 8-bit")
    elif np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise ImageError(f"{what}: image holds non-finite values (NaN or infinity)")
        lo, hi = float(a.min()), float(a.max())
        if lo < 0.0 or hi > 1.0:
            raise ImageError(f"{what}: float pixel values must lie in [0, 1], got values in [{lo:g}, {hi:g}]")
        top = 1.0
        notes.append("scaled float values in [0, 1] to 8-bit")
    else:
        raise ImageError(f"{what}: unsupported pixel type {a.dtype}; expected uint8, uint16, or float in [0, 1]")
    x = a
    if a.ndim == 3 and a.shape[2] in (2, 4):
        alpha, x = a[..., -1:], a[..., :-1]
        if (alpha == top).all():
            notes.append("dropped the alpha channel (fully opaque)")
        else:
            k = alpha.astype(np.float32) / np.float32(top)
            x = x.astype(np.float32) * k + np.float32(top) * (1.0 - k)  # over white
            notes.append("dropped the alpha channel (composited over white)")
    if x.dtype != np.uint8:
        x = np.clip(np.rint(x.astype(np.float32) * np.float32(255.0 / top)), 0, 255).astype(np.uint8)
    if x.ndim == 3 and x.shape[2] == 1:
        x = x[:, :, 0]
    if x.ndim == 2:
        notes.append("converted grayscale to RGB")
        return np.repeat(x[:, :, None], 3, axis=2), notes
    out = np.ascontiguousarray(x[..., ::-1] if bgr else x)
    return (out.copy() if np.may_share_memory(out, a) else out), notes


def read_image(path: str | os.PathLike[str]) -> LoadedImage:
    """Read an image file as ``[H, W, 3] uint8`` RGB (see the module docstring for EXIF).

    Raises:
        ImageError: the file does not exist, is a folder or not a regular file, cannot be read
            or decoded, is too large or too small, or has a pixel type other than 8/16-bit or
            float in [0, 1].
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ImageError(f"image {p} does not exist") from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the name
        raise ImageError(f"image {p} cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ImageError(f"{p} is a folder, not an image file")
    if not stat.S_ISREG(st.st_mode):
        raise ImageError(f"{p} is not a regular file (a device, pipe or socket), not an image file")
    if st.st_size > MAX_FILE_BYTES:
        raise ImageError(f"{p}: file too large, {st.st_size:,} bytes; the limit is {MAX_FILE_BYTES:,} bytes")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ImageError(f"image {p} cannot be read: {exc.strerror or exc}") from None
    if not data:
        raise ImageError(f"{p} is not an image OpenCV can read: the file is empty")
    size, orientation = _header_info(data)
    if size is not None:
        _check_size(int(size[0]), int(size[1]), str(p))
    is_jpeg = data[:3] == b"\xff\xd8\xff"
    try:
        a = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYCOLOR if is_jpeg else cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        detail = str(exc).strip().splitlines()[-1]
        raise ImageError(f"{p} is not an image OpenCV can read ({detail})") from None
    if a is None:
        raise ImageError(f"{p} is not an image OpenCV can read")
    rgb, notes = _to_rgb8(a, bgr=True, what=str(p))
    if is_jpeg and orientation in EXIF_ORIENTATIONS:
        notes.insert(0, f"applied the EXIF orientation {orientation} ({EXIF_ORIENTATIONS[orientation]})")
    return LoadedImage(rgb=rgb, name=p.name, notes=tuple(notes), path=p)


def as_rgb_image(array: np.ndarray, name: str = "image") -> LoadedImage:
    """Check and convert an in-memory image as :func:`read_image` does a file.

    ``array``: ``[H, W]`` gray, ``[H, W, 1]``, ``[H, W, 2]`` gray + alpha, ``[H, W, 3]`` RGB or
    ``[H, W, 4]`` RGBA (RGB channel order, not OpenCV's BGR); uint8, uint16, or float in [0, 1].
    The result never shares memory with ``array``.

    Raises:
        ImageError: wrong number of dimensions or channels, unsupported dtype, non-finite or
            out-of-range float values, or an image too large or too small; the message starts
            with ``name``.
    """
    rgb, notes = _to_rgb8(np.asarray(array), bgr=False, what=name)
    return LoadedImage(rgb=rgb, name=name, notes=tuple(notes), path=None)


def load_image(image: LoadedImage | str | os.PathLike[str] | np.ndarray, name: str = "image") -> LoadedImage:
    """A photo as the fitting API takes it: a :class:`LoadedImage` as it is, a path through
    :func:`read_image`, an array through :func:`as_rgb_image` (called ``name``).

    Raises:
        ImageError: the file or array is unusable (see those functions), or ``image`` is none of
            the three.
    """
    if isinstance(image, LoadedImage):
        return image
    if isinstance(image, (str, os.PathLike)):
        return read_image(image)
    if isinstance(image, np.ndarray):
        return as_rgb_image(image, name)
    raise ImageError(f"expected an image file path, an [H, W, C] array or a LoadedImage, got {type(image).__name__}")


def expand_inputs(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """The image files named by command-line arguments, in order, each resolved path once.

    A file is kept as given, whatever its suffix (:func:`read_image` reports a non-image). A
    folder gives the files directly in it whose suffix (any case) is in :data:`IMAGE_SUFFIXES`,
    sorted by name, hidden (dot) files skipped. No arguments give an empty list.

    Raises:
        ImageError: an argument does not exist, or a folder holds no images.
    """
    out: list[Path] = []
    seen: set[Path] = set()
    for arg in paths:
        p = Path(arg)
        if not p.exists():
            raise ImageError(f"input {p} does not exist")
        if p.is_dir():
            files = sorted(
                (f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and not f.name.startswith(".")),
                key=lambda f: f.name,
            )
            files = [f for f in files if f.is_file()]
            if not files:
                raise ImageError(f"folder {p} holds no images (looked for {', '.join(IMAGE_SUFFIXES)})")
        else:
            files = [p]
        for f in files:
            key = f.resolve()
            if key not in seen:
                seen.add(key)
                out.append(f)
    return out


def unique_stems(paths: Sequence[str | os.PathLike[str]]) -> list[str]:
    """One output-folder name per input, in order: the file stem, made unique by ``-2``, ``-3``, ...

    The first file with a stem keeps it; later ones get the lowest free suffix, never one that
    another input's own stem takes (``a/face.jpg b/face.png c/face-2.jpg`` -> ``face face-3
    face-2``). Names are compared case-insensitively, for case-insensitive file systems.
    """
    stems = [Path(p).stem for p in paths]
    taken = {s.casefold() for s in stems}
    used: set[str] = set()
    out = []
    for stem in stems:
        name, n = stem, 2
        while name.casefold() in used or (name != stem and name.casefold() in taken):
            name, n = f"{stem}-{n}", n + 1
        used.add(name.casefold())
        out.append(name)
    return out
