"""Detail control (paper §4.2, Fig. "detail transfer"): the detailed face of any base parameters
and any detail codes, and ``fv-runtime transfer``, which puts the detail codes of one fit onto
the base face of another.

A detailed face: ``G_detail`` over the neutral base face (shape and albedo) with a detail latent,
then, where the bundle has it and a latent is given, ``G_exp`` over ``[S_detail + E_base,
E_base]`` with the base's expression offset ``E_base``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import staged_directory, write_text_atomic
from .config import ConfigError
from .detail_model import DetailModel, Latent
from .detail_outputs import write_detail_mesh
from .model import FaceModel


@dataclass(frozen=True)
class DetailedFace:
    """``positions [m, 3] float32`` (the UV-grid mesh, cm), ``texture [R, R, 3] uint8`` (sRGB),
    and the maps: ``detail_maps [1, 6, R, R]``, ``geometry_map [1, 3, R, R]`` (network units)."""

    positions: np.ndarray
    texture: np.ndarray
    detail_maps: np.ndarray
    geometry_map: np.ndarray


def detailed_face(model: FaceModel, details: DetailModel, shape: np.ndarray, exp: np.ndarray, tex: np.ndarray,
                  latents: dict[str, Latent]) -> DetailedFace:
    """The detailed face of base coefficients ``shape``, ``exp``, ``tex`` and ``latents``
    (``"detail"``, and ``"exp"`` for ``G_exp``; without it, or without ``G_exp`` in the bundle, the
    geometry is ``S_detail + E_base``)."""
    neutral = model.evaluate(shape, None, tex)
    exp_offset = model.evaluate(shape, exp).vertices - neutral.vertices
    maps = details.generate("detail", details.detail_condition(neutral.vertices, neutral.colours), latents["detail"])
    if "exp" in latents and details.has("exp"):
        geometry = details.generate("exp", details.exp_condition(maps, exp_offset), latents["exp"])
    else:
        geometry = maps[:, :3] + details.offset_map(exp_offset)
    return DetailedFace(details.texel_positions(geometry), details.texture_image(maps), maps, geometry)


def read_fit(path: Path | str) -> dict:
    """The ``params.json`` of a fit (a fit folder or the file itself).

    Raises:
        ConfigError: it does not exist or is not a fit's parameters.
    """
    p = Path(path)
    p = p / "params.json" if p.is_dir() else p
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        data["params"]["shape"], data["params"]["exp"], data["params"]["tex"]  # noqa: B018
    except FileNotFoundError:
        raise ConfigError(f"{p} does not exist (give a fit folder of fv-runtime fit or its params.json)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{p} is not the params.json of a fit ({exc})") from None
    return data


def latents_of(fit: dict, details: DetailModel, what: str) -> dict[str, Latent]:
    """The latents in a fit's ``params.json``, checked against the bundle's generators."""
    section = fit.get("detail")
    found = section.get("latents") if isinstance(section, dict) else None
    if not found or not isinstance(found, dict):
        raise ConfigError(f"{what} has no detail codes: fit it with a bundle that has a detail model")
    out = {}
    for kind, lat in found.items():
        if not details.has(kind):
            continue
        spec = details.generators[kind]
        try:
            z = np.asarray(lat["z"], np.float32).reshape(1, -1)
            noise = tuple(np.asarray(n, np.float32).reshape(1, 1, *np.shape(n)) for n in lat["noise"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{what}: its {kind} codes are not a latent's z and noise maps ({exc!r})") from None
        if z.shape[1] != spec["z_dim"] or [n.shape[1:] for n in noise] != [tuple(s) for s in spec["noise_shapes"]]:
            raise ConfigError(f"{what}: its {kind} codes do not fit this bundle's generator (another bundle's fit?)")
        out[kind] = Latent(z, noise)
    if "detail" not in out:
        raise ConfigError(f"{what} has no G_detail codes")
    return out


def transfer(base_fit: Path | str, detail_fit: Path | str, out_dir: Path | str, bundle=None) -> Path:
    """Write ``OUT/mesh_detail.obj`` (+ texture) and ``OUT/transfer.json``: the base face of
    ``base_fit`` (its shape, expression and albedo) with the detail codes of ``detail_fit``.
    Returns the OBJ's path.

    Raises:
        ConfigError: a fit folder is missing, has no detail codes or malformed ones, is another
            bundle's, or lies inside ``out_dir`` (which is replaced as a whole).
        BundleError: the bundle has no detail model.
    """
    from .bundle import load_bundle

    out = Path(out_dir)
    for given in (base_fit, detail_fit):
        folder = Path(given).resolve() if Path(given).is_dir() else Path(given).resolve().parent
        if out.resolve() == folder or out.resolve() in folder.parents:
            raise ConfigError(f"the output folder {out} holds the fit {given}, which writing it would replace: "
                              "give another -o")
    b = load_bundle(bundle)
    model, details = FaceModel(b), DetailModel(b)
    base, detail = read_fit(base_fit), read_fit(detail_fit)
    try:
        coeffs = {k: np.asarray(base["params"][k], np.float32).reshape(-1) for k in ("shape", "exp", "tex")}
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{base_fit}: its coefficients are not lists of numbers ({exc})") from None
    if any(len(coeffs[k]) != model.dims[k] for k in coeffs):
        raise ConfigError(f"{base_fit}: its coefficients do not fit this bundle's model (another bundle's fit?)")
    face = detailed_face(model, details, coeffs["shape"], coeffs["exp"], coeffs["tex"],
                         latents_of(detail, details, str(detail_fit)))
    units = b.manifest.model.get("units", "?")
    with staged_directory(out) as tmp:
        write_detail_mesh(tmp, "mesh_detail", face.positions, details.layout, face.texture,
                          header=f"fv detail transfer: base of {base.get('image')}, details of {detail.get('image')}\n"
                                 f"model frame, {units}; bundle sha256 {b.sha256}")
        write_text_atomic(tmp / "transfer.json", json.dumps({
            "base_fit": str(base_fit), "detail_fit": str(detail_fit), "base_image": base.get("image"),
            "detail_image": detail.get("image"), "bundle_sha256": b.sha256}, indent=2) + "\n")
    return out / "mesh_detail.obj"
