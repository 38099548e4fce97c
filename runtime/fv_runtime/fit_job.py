"""One photo of ``fv-runtime fit``: read it, fit it, write ``OUT/<stem>/`` atomically; and whether
such a folder is already complete (what ``fit --ray`` skips when it resumes; :mod:`fv_runtime.batch`).

The local ``fit`` loop (:mod:`fv_runtime.cli`) and every Ray actor call :func:`fit_photo`, so both
write the same files.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

from .atomic import staged_directory
from . import fit_outputs
from .fit_outputs import MESH_GLB, MESH_OBJ, PARAMS_JSON
from .fit_result import FitResult
from .fitting import Fitter, Progress
from .image_io import read_image
from .quality import assess_quality

log = logging.getLogger(__name__)

#: the mesh file each ``--formats`` name writes (a complete folder has them)
FORMAT_FILES = {"obj": MESH_OBJ, "glb": MESH_GLB}


@dataclass(frozen=True)
class FittedFace:
    """One face written by :func:`fit_photo`: the fit, its folder and its quality block."""

    result: FitResult
    directory: Path
    quality: dict


def fit_photo(fitter: Fitter, path: Path, out: Path, formats: tuple[str, ...], all_faces: bool = False,
              progress: Progress | None = None) -> tuple[list[FittedFace], list[str]]:
    """Fit the photo at ``path`` and write its outputs to ``out`` (``out/face1``, ``face2``, ...
    with ``all_faces``), all or nothing.

    Returns the faces written (best detection first) and the reader's notes on the image (EXIF
    orientation and the like, also logged as warnings). Raises what reading (``ImageError``),
    detection (``NoFaceError``), fitting or writing (``OSError``) raise; nothing of ``out`` is
    left half-written then.
    """
    image = read_image(path)
    for note in image.notes:
        log.warning("%s: %s", image.name, note)
    results = fitter.fit_image(image, all_faces=all_faces, progress=progress)
    if not all_faces:
        results = results[:1]
    config = fitter.config
    qualities = [assess_quality(r, image.rgb) for r in results]
    if all_faces:
        with staged_directory(out) as stage:
            dirs = [fit_outputs.write_fit_outputs(stage / f"face{k}", r, image.rgb, fitter.model, config.impl,
                                      config.texture_size, formats, q)
                    for k, (r, q) in enumerate(zip(results, qualities), 1)]
        dirs = [out / d.name for d in dirs]
    else:
        dirs = [fit_outputs.write_fit_outputs(out, results[0], image.rgb, fitter.model, config.impl, config.texture_size,
                                  formats, qualities[0])]
    return [FittedFace(r, d, q) for r, d, q in zip(results, dirs, qualities)], list(image.notes)


def _face_dirs(out: Path, all_faces: bool) -> list[Path]:
    if not all_faces:
        return [out]
    faces = sorted((d for d in out.glob("face*") if d.name[4:].isdigit()), key=lambda d: int(d.name[4:]))
    return faces if [d.name for d in faces] == [f"face{k}" for k in range(1, len(faces) + 1)] else []


def is_complete(out: Path, image_name: str, bundle_sha256: str, config: dict, formats: tuple[str, ...],
                all_faces: bool = False) -> bool:
    """Whether ``out`` already holds a finished fit of the photo ``image_name`` (its file name)
    with these settings: every face folder's ``params.json`` names that image, the bundle's
    ``sha256`` and the resolved ``config`` (:meth:`Fitter.resolved_config`), and the folder has the
    mesh file of every format. A folder written by another version of the options, an unreadable
    ``params.json`` or a missing file is not complete (it is fitted again)."""
    dirs = _face_dirs(Path(out), all_faces)
    if not dirs:
        return False
    config = json.loads(json.dumps(config))  # tuples -> lists, as params.json holds them
    for d in dirs:
        try:
            params = json.loads((d / PARAMS_JSON).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False
        if not isinstance(params, dict) or (params.get("image"), params.get("bundle_sha256"), params.get("config")) != (
                image_name, bundle_sha256, config):
            return False
        if not all((d / FORMAT_FILES[f]).is_file() for f in formats):
            return False
    return True
