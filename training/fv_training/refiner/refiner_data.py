"""Training data of the landmark refiner: synthetic photos, MediaPipe's landmarks, the truth.

The refiner (:mod:`fv_training.refiner.landmark_refiner`) corrects MediaPipe's 468 landmarks towards
the bundle's landmark embedding on the true surface, which is what the fit needs (the embedding
is where the fit looks for each landmark). One sample is:

- ``patch``: ``[192, 192, 3] uint8`` the crop MediaPipe's second landmark pass saw
  (:func:`fv_runtime.detect.find_faces`), the refiner's input;
- ``detected``: ``[468, 3] float32`` MediaPipe's landmarks in that crop's pixels (x, y as
  OpenCV indices, z its relative depth scaled like x and y);
- ``truth``: ``[468, 3] float32`` the embedding's points on the true surface projected with the
  true pose into the same crop, with the relative depth in MediaPipe's convention plus the
  embedding's per-landmark depth offset (the same ground truth as ``fit_accuracy.py
  --landmarks oracle``).

The photos follow :func:`fv_training.synth.synthetic_faces.make_test_face`'s distribution (identity,
expression, albedo, pose, light, background), several views per identity to save time: one
identity, expression and albedo, then per view a new pose, light, and the identity's background
flipped, shifted and with its channels permuted. Randomness comes from
``default_rng([SEED_TAG, seed, identity])``, which no benchmark seed (a plain integer) meets.

Samples are written in shards (``shard_00000.npz`` ...) so that a build resumes; each shard holds
``patch``, ``detected``, ``truth``, ``identity`` ``[n] int32`` and ``pose`` ``[n, 6]``;
``config.json`` records the settings and the sha256 of the embedding and detector files, and a
resumed build must match them.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from fv_runtime.bundle import load_bundle
from fv_runtime.camera import model_to_camera, model_to_screen
from fv_runtime.contract import Names
from fv_runtime.detect import (LEFT_EYE_OUTER, RIGHT_EYE_OUTER, NoFaceError, find_faces, image_to_crop_points,
                               warp_crop)

from ..synth.albedo import generate_vertex_albedo
from ..models.ict_prior import load_face_prior
from ..synth.synthetic_faces import render_photo_like, sample_background, sample_geometry, sample_pose

LOG = logging.getLogger(__name__)
SEED_TAG = 20261216  # first entropy word of every refiner sample's generator
SHARD_FILE = "shard_{:05d}.npz"
CONFIG_FILE = "config.json"  # the settings the shards were made with (a resumed build must match)


@dataclass(frozen=True)
class RefinerDataConfig:
    """What :func:`build_refiner_data` makes.

    Attributes:
        identities: number of random identities.
        views: photos per identity.
        shard_identities: identities per shard file.
        size: photo side in pixels (the benchmark's 512).
        seed: second entropy word of the generators (a new seed gives new faces).
        workers: processes.
        impl: renderer, ``"egl"`` or ``"numpy"``.
    """

    identities: int = 4000
    views: int = 4
    shard_identities: int = 50
    size: int = 512
    seed: int = 0
    workers: int = 2
    impl: str = "egl"

    def __post_init__(self) -> None:
        for name in ("identities", "views", "shard_identities", "size", "workers"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")

    @property
    def n_shards(self) -> int:
        return -(-self.identities // self.shard_identities)


def truth_landmarks(vertices: np.ndarray, pose: np.ndarray, camera: np.ndarray, lm_vertices: np.ndarray,
                    lm_bary: np.ndarray, lm_depth_offset: np.ndarray) -> np.ndarray:
    """``[468, 3] float64`` the embedding's points on ``vertices [n, 3]`` in image pixels: x, y
    as OpenCV indices (MediaPipe's convention), z the relative depth in pixels (negative towards
    the camera) plus ``lm_depth_offset [468]`` times the inter-ocular distance."""
    points = (vertices[lm_vertices] * lm_bary[..., None]).sum(1)
    xy = model_to_screen(points, pose, camera)[:, :2]
    depth = -model_to_camera(points, pose)[:, 2]
    iod = float(np.linalg.norm(xy[RIGHT_EYE_OUTER] - xy[LEFT_EYE_OUTER]))
    z = camera[0] * (depth - depth.mean()) / depth.mean() + lm_depth_offset * iod
    return np.c_[xy - 0.5, z]


def _vary_background(background: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The identity's background flipped, rolled and with permuted channels, ``[S, S, 3]``."""
    img = background[:, ::-1] if rng.random() < 0.5 else background
    img = np.roll(img, tuple(rng.integers(0, img.shape[0], 2)), axis=(0, 1))
    return np.ascontiguousarray(img[..., rng.permutation(3)])


def _make_shard(args: tuple) -> int:
    """Render, detect and write one shard; returns its sample count."""
    out, shard, cfg, bundle_dir, prior_dir = args
    path = Path(out) / SHARD_FILE.format(shard)
    if path.exists():
        return -1
    prior = load_face_prior(prior_dir)
    bundle = load_bundle(bundle_dir)
    det, lms = bundle.session(Names.FACE_DETECTOR), bundle.session(Names.FACE_LANDMARKS)
    a = bundle.array
    lm_vertices, lm_bary = a(Names.LM_VERTICES), a(Names.LM_BARY)
    lm_offset = a(Names.LM_DEPTH_OFFSET)
    vuv = prior.vertex_uv()
    rows: dict[str, list] = {"patch": [], "detected": [], "truth": [], "identity": [], "pose": []}
    first = shard * cfg.shard_identities
    for ident in range(first, min(first + cfg.shard_identities, cfg.identities)):
        rng = np.random.default_rng([SEED_TAG, cfg.seed, ident])
        vertices, _, _ = sample_geometry(prior, rng)
        albedo = generate_vertex_albedo(vuv, vuv[prior.landmarks], 1, int(rng.integers(0, 2**31 - 1)))[0]
        background = sample_background(rng, cfg.size)
        for _ in range(cfg.views):
            pose, camera = sample_pose(vertices, rng, cfg.size)
            image, _ = render_photo_like(vertices, albedo, prior.triangles, prior.landmarks, pose, camera, cfg.size,
                                         rng, cfg.impl, _vary_background(background, rng))
            try:
                face = find_faces(image, det, lms)[0]
            except NoFaceError:
                continue
            truth = truth_landmarks(vertices, pose, camera, lm_vertices, lm_bary, lm_offset)
            rows["patch"].append(warp_crop(image, face.crop))
            rows["detected"].append(image_to_crop_points(face.landmarks, face.crop))
            rows["truth"].append(image_to_crop_points(truth, face.crop))
            rows["identity"].append(ident)
            rows["pose"].append(pose)
    arrays = {"patch": np.asarray(rows["patch"], np.uint8).reshape(-1, 192, 192, 3),
              "detected": np.asarray(rows["detected"], np.float32).reshape(-1, 468, 3),
              "truth": np.asarray(rows["truth"], np.float32).reshape(-1, 468, 3),
              "identity": np.asarray(rows["identity"], np.int32), "pose": np.asarray(rows["pose"], np.float32).reshape(-1, 6)}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return len(arrays["identity"])


def build_refiner_data(out: Path | str, prior_dir: Path | str, bundle_dir: Path | str | None = None,
                       config: RefinerDataConfig | None = None, progress=None) -> list[Path]:
    """Write (or complete) the shards of ``config`` under ``out``; returns every shard path.

    Args:
        out: folder of the shards (made if needed; shards already there are kept when the
            settings match, else :class:`ValueError`).
        prior_dir: the ICT FaceKit folder.
        bundle_dir: the bundle whose detector and landmark embedding are used (``None``: the
            default bundle).
        progress: ``callable(done, total)`` called after each shard.
    """
    cfg = config or RefinerDataConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bundle = load_bundle(bundle_dir)
    settings = {k: v for k, v in asdict(cfg).items() if k not in ("workers", "impl")}
    m = bundle.manifest  # what the samples depend on: the embedding and the detector, not the rest
    settings["sources_sha256"] = {n: m.files[m.arrays[n].file] for n in (Names.LM_VERTICES, Names.LM_BARY,
                                                                          Names.LM_DEPTH_OFFSET)}
    settings["sources_sha256"].update({n: m.files[m.graphs[n].file] for n in (Names.FACE_DETECTOR, Names.FACE_LANDMARKS)})
    stamp = out / CONFIG_FILE
    if stamp.exists():
        before = json.loads(stamp.read_text(encoding="utf-8"))
        if before != settings:
            changed = sorted(k for k in settings.keys() | before.keys() if settings.get(k) != before.get(k))
            raise ValueError(f"{out} holds refiner data made with other settings ({', '.join(changed)}): "
                             "use another folder")
    else:
        stamp.write_text(json.dumps(settings, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    bundle_dir = str(bundle.root)
    jobs = [(str(out), s, cfg, bundle_dir, str(prior_dir)) for s in range(cfg.n_shards)
            if not (out / SHARD_FILE.format(s)).exists()]
    t0, done = time.perf_counter(), cfg.n_shards - len(jobs)
    if jobs:
        with get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
            for n in pool.imap_unordered(_make_shard, jobs):
                done += 1
                LOG.info("refiner data: shard %d/%d (%d samples), %.0f s", done, cfg.n_shards, n,
                         time.perf_counter() - t0)
                if progress:
                    progress(done, cfg.n_shards)
    return [out / SHARD_FILE.format(s) for s in range(cfg.n_shards)]


def load_refiner_data(shards: list[Path]) -> dict[str, np.ndarray]:
    """Concatenate shard files into one dict of arrays (see the module docstring)."""
    parts = [dict(np.load(p)) for p in shards]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


__all__ = ["RefinerDataConfig", "build_refiner_data", "load_refiner_data", "truth_landmarks"]
