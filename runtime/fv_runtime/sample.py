"""``fv-runtime sample``: random faces from the base model, written as OBJ files, and with
``details`` random detail codes of the bundle's detail model over each (paper §4.2: the detail
is parameter-changeable; ``z`` and the noise maps from N(0, 1))."""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .config import SampleConfig
from .detail_outputs import write_detail_mesh
from .meshio import write_obj
from .model import FaceModel

log = logging.getLogger(__name__)


def sample_faces(model: FaceModel, config: SampleConfig) -> list[dict[str, np.ndarray]]:
    """Draw ``config.count`` coefficient sets; face ``i`` depends only on ``(seed, i)``.

    Returns a list of ``{"shape", "exp", "tex"}`` float32 arrays.
    """
    out = []
    for i in range(config.count):
        rng = np.random.default_rng([config.seed, i])
        coeffs = model.random_coefficients(rng, config.scale)
        if not config.expressions:
            coeffs["exp"][:] = 0
        out.append(coeffs)
    return out


def detailed_faces(model: FaceModel, details, coeffs: dict[str, np.ndarray], count: int, seed: int, index: int):
    """``count`` random detailed versions of the base face of ``coeffs``
    (:func:`~fv_runtime.detail_control.detailed_face` with fresh latents): yields ``(detailed face,
    {kind: latent})``; version ``k`` depends only on ``(seed, index, k)``."""
    from .detail_control import detailed_face

    for k in range(count):
        rng = np.random.default_rng([seed, index, k, 1])
        latents = {kind: details.random_latent(kind, rng) for kind in details.kinds}
        yield detailed_face(model, details, coeffs["shape"], coeffs["exp"], coeffs["tex"], latents), latents


def write_samples(model: FaceModel, config: SampleConfig, out_dir: Path) -> list[Path]:
    """Write ``face_NNN.obj`` (UVs, per-vertex colours) and ``face_NNN.json`` (coefficients)
    for each sample, plus ``sample.json`` (resolved config, bundle sha256) into ``out_dir``; with
    ``config.details``, also ``face_NNN_detail_KK.obj`` (+ ``.mtl``, ``_texture.png``: the
    UV-grid mesh of the detail model's maps) and ``face_NNN_detail_KK.json`` (its latents).

    All files are first written to a staging folder inside ``out_dir`` and moved into place
    only once every one is complete. Returns the OBJ paths.
    """
    out_dir = Path(out_dir)
    details = None
    if config.details:  # before anything is written: a bundle without a detail model is refused
        from .detail_model import DetailModel

        details = DetailModel(model.bundle)
    out_dir.mkdir(parents=True, exist_ok=True)
    samples = sample_faces(model, config)
    units = model.bundle.manifest.model.get("units", "?")
    stage = Path(tempfile.mkdtemp(prefix=".fv-sample.", dir=out_dir))
    try:
        for i, coeffs in enumerate(samples):
            face = model.evaluate(**coeffs)
            name = f"face_{i:03d}"
            write_obj(
                stage / f"{name}.obj",
                face.vertices,
                model.triangles,
                uv=model.uv,
                tri_uv=model.tri_uv,
                colours=face.colours,
                header=f"fv sample {i} (seed {config.seed}), units {units}\nbundle sha256 {model.bundle.sha256}",
            )
            coeff_lists = {k: v.tolist() for k, v in coeffs.items()}
            (stage / f"{name}.json").write_text(json.dumps(coeff_lists) + "\n", encoding="utf-8")
            if details is not None:
                for k, (detailed, latents) in enumerate(detailed_faces(model, details, coeffs, config.details,
                                                                       config.seed, i)):
                    stem = f"{name}_detail_{k:02d}"
                    write_detail_mesh(stage, stem, detailed.positions, details.layout, detailed.texture,
                                      header=f"fv sample {i}, detail {k} (seed {config.seed}), units {units}\n"
                                             f"bundle sha256 {model.bundle.sha256}")
                    (stage / f"{stem}.json").write_text(json.dumps({kind: lat.to_dict() for kind, lat in latents.items()})
                                                        + "\n", encoding="utf-8")
            log.info("face %d/%d", i + 1, config.count)
        summary = {"config": config.to_dict(), "bundle": str(model.bundle.root), "bundle_sha256": model.bundle.sha256}
        (stage / "sample.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        for f in sorted(stage.iterdir()):
            f.replace(out_dir / f.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return [out_dir / f"face_{i:03d}.obj" for i in range(config.count)]
