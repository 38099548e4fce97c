"""What ``fv-runtime fit --same-person`` writes (docs/multi_view.md): ``OUT/identity/`` and
``OUT/<stem>/`` per photo.

``OUT/identity/``: the neutral identity (``exp = 0``) as ``mesh.obj`` + ``mesh.mtl`` and/or
``mesh.glb`` (:func:`~fv_runtime.fit_outputs.write_mesh`), ``texture.png`` (the photos unwrapped
onto the UV layout by :func:`~fv_runtime.fit_outputs.unwrap_texture` and blended by each
texel's visibility, the joint albedo where no photo sees it) and ``params.json`` (``shape``,
``tex``, the photos used and left out, the joint stage's report). Each photo's folder is what
``fit`` writes (:func:`~fv_runtime.fit_outputs.write_fit_outputs`), with the joint identity.
Every folder is written completely or not at all (:func:`~fv_runtime.atomic.staged_directory`).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import fit_outputs
from .atomic import staged_directory, write_text_atomic
from .fit_result import FitResult
from .fitting import Fitter
from .multi_view import SamePersonResult
from .quality import assess_quality

IDENTITY_DIR = "identity"


def identity_texture(result: SamePersonResult, fitter: Fitter) -> np.ndarray:
    """``[S, S, 3] uint8`` the photos unwrapped onto the UV layout, blended by visibility
    (``sum_k w_k T_k / sum_k w_k``); where no photo sees a texel it holds the joint albedo."""
    model, cfg = fitter.model, fitter.config
    total, weight, fallback = None, None, None
    for fit, image in zip(result.per_photo, result.images):
        if not isinstance(fit, FitResult):
            continue
        texture, vis = fit_outputs.unwrap_texture(fit, image.rgb, model.triangles, model.uv, model.tri_uv,
                                                  size=cfg.texture_size, impl=cfg.impl)
        if total is None:
            total, weight, fallback = np.zeros(texture.shape, np.float64), np.zeros(vis.shape, np.float64), texture
        total += vis[..., None] * texture
        weight += vis
    seen = weight > 1e-6
    out = fallback.astype(np.float64)
    out[seen] = total[seen] / weight[seen, None]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def identity_params(result: SamePersonResult, fitter: Fitter, outputs: list[str | None]) -> dict:
    """``identity/params.json``: the joint coefficients, the photos used (with their output
    folders) and left out, the joint report, the resolved fit config and the bundle's sha256."""
    photos, left_out = [], []
    for fit, folder in zip(result.per_photo, outputs):
        if isinstance(fit, FitResult):
            photos.append({"image": fit.image_name, "output": folder})
        else:
            left_out.append({"image": fit.image_name, "error": fit.message})
    return {"shape": [float(v) for v in result.shape], "tex": [float(v) for v in result.tex],
            "expression": "neutral (exp = 0)", "units": str(fitter.model.bundle.manifest.model.get("units", "?")),
            "photos": photos, "left_out": left_out, "same_person": result.report.to_dict(),
            "config": fitter.resolved_config(), "bundle_sha256": fitter.bundle.sha256}


def write_same_person(out: Path, result: SamePersonResult, fitter: Fitter, stems: list[str],
                      formats=fit_outputs.MESH_FORMATS, qualities: list | None = None) -> list[Path]:
    """Write ``out/identity/`` and ``out/<stem>/`` for every fitted photo (``stems`` and
    ``qualities``, the photos' :func:`~fv_runtime.quality.assess_quality` blocks where the caller
    has them, aligned with ``result.per_photo``). Returns the folders written, the identity's first."""
    out, formats = Path(out), fit_outputs.check_formats(formats)
    if len(stems) != len(result.per_photo):
        raise ValueError(f"{len(stems)} stems for {len(result.per_photo)} photos")
    model, cfg = fitter.model, fitter.config
    outputs = [stem if isinstance(fit, FitResult) else None for fit, stem in zip(result.per_photo, stems)]
    first = result.fitted[0]
    neutral = replace(first, image_name=f"the identity of {len(result.fitted)} photo(s)",
                      vertices=result.identity_vertices, colours=result.identity_colours,
                      params={**first.params, "exp": np.zeros_like(first.params["exp"])})
    units = str(model.bundle.manifest.model.get("units", "?"))
    with staged_directory(out / IDENTITY_DIR) as tmp:
        fit_outputs.write_mesh(tmp, neutral, model.triangles, model.uv, model.tri_uv, identity_texture(result, fitter),
                               formats, units)
        write_text_atomic(tmp / fit_outputs.PARAMS_JSON, json.dumps(identity_params(result, fitter, outputs), indent=2)
                          + "\n")
    written = [out / IDENTITY_DIR]
    qualities = qualities or [None] * len(outputs)
    for fit, image, folder, quality in zip(result.per_photo, result.images, outputs, qualities):
        if folder is not None:
            quality = quality if quality is not None else assess_quality(fit, image.rgb)
            written.append(fit_outputs.write_fit_outputs(out / folder, fit, image.rgb, model, cfg.impl,
                                                         cfg.texture_size, formats, quality))
    return written


def run_same_person(args, config, formats) -> int:
    """``fv-runtime fit --same-person``: fit the photos of ``args.images`` jointly and write
    ``args.out`` (:func:`write_same_person`); a photo left out is logged (and printed as a JSON
    ``{"image", "error"}`` line with ``--json``). Returns 1 when any photo was left out, else 0;
    raises :class:`~fv_runtime.multi_view.SamePersonError` when none could be used."""
    import logging

    from .cli import face_summary
    from .config import ConfigError
    from .fit_job import FittedFace
    from .image_io import expand_inputs, unique_stems
    from .multi_view import JointConfig, fit_same_person
    from .progress import FitProgress

    log = logging.getLogger("fv_runtime")
    if args.all_faces:
        raise ConfigError("--same-person fits the best face of each photo; --all-faces does not apply")
    joint = JointConfig(**({} if args.joint_iterations is None else {"iterations": args.joint_iterations}))
    paths = expand_inputs(args.images)
    stems = unique_stems([Path(IDENTITY_DIR), *paths])[1:]  # a photo called identity.jpg gets identity-2/
    fitter = Fitter(args.bundle, config)
    progress = FitProgress(f"{len(paths)} photos", enabled=not args.quiet)
    try:
        result = fit_same_person(fitter, paths, config=joint, progress=progress)
    finally:
        progress.close()
    qualities = [assess_quality(fit, image.rgb) if isinstance(fit, FitResult) else None
                 for fit, image in zip(result.per_photo, result.images)]
    written = write_same_person(Path(args.out), result, fitter, stems, formats, qualities)
    log.info("wrote %s: one identity from %d photo(s) (joint stage %.4g -> %.4g, %.1f s)", written[0],
             len(result.fitted), result.report.joint.loss_start, result.report.joint.loss_end,
             result.report.timings["total"])
    folders = iter(written[1:])
    for fit, quality, path in zip(result.per_photo, qualities, paths):
        if isinstance(fit, FitResult):
            face = FittedFace(fit, next(folders), quality)
            for warning in face.quality["warnings"]:
                log.warning("%s: %s", fit.image_name, warning)
            if args.json:
                print(json.dumps(face_summary(face)), flush=True)
        else:
            log.error("fv-runtime fit: %s: left out: %s", path, fit.message)
            if args.json:
                print(json.dumps({"image": str(path), "error": fit.message}), flush=True)
    if result.failures:
        log.error("fv-runtime fit: %d of %d photo(s) left out of the identity", len(result.failures), len(paths))
    return 1 if result.failures else 0
