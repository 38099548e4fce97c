"""Detailed scan synthesis (paper §3.2): dense textured scans of many people in 21 expressions.

Each person (identity ``i``) is a face beyond the ICT span (:mod:`fv_training.synth.identity_variation`)
with a procedural albedo (:mod:`fv_training.synth.albedo`) and fine detail (:mod:`fv_training.synth.scan_detail`),
all drawn from ``SeedSequence([seed, i, 0])``, so the 21 scans of a person share them. Each of
the 21 expressions of :mod:`fv_training.synth.expressions` (per-person varied weights, deformation
transfer) gives the smooth surface ``S`` in the template topology, which is then *scanned*:

1. cylindrical grid: ``S`` is rasterized in ``(theta, height)`` around the head's vertical axis
   (``theta = atan2(x, z - z_axis)``, the radius as depth so the outermost surface wins), on a
   ``grid_width x grid_height`` grid over ``|theta| <= theta_deg`` and the face's height. Every
   covered cell is a scan vertex whose source point lies on a template triangle with known
   barycentrics (the ground truth ``gt_triangle``, ``gt_bary``);
2. like a multi-view stereo scan, cells seen at a grazing angle (normal more than ``grazing_deg``
   from the radial direction: under the nose and chin, the nostrils) are dropped, and a few
   random holes are cut (hair of the brows, specular nose tip, random spots); the eyes and the
   mouth interior are holes of the template's face area already;
3. the source points are displaced along the surface normal by the person's detail (pores,
   static and expression wrinkles, the latter deepened where the surface is compressed against
   the neutral face) and by scanner noise (white, ``noise_mm``);
4. the grid is triangulated over valid neighbours (the shorter diagonal of each quad; edges
   far longer than the grid spacing, i.e. depth discontinuities, are dropped); uv are the grid
   coordinates and the texture is the albedo resampled into that grid at ``texture_size``^2;
5. a random rigid pose (rotations up to ``rotation_deg`` about each axis, translation up to
   ``translation_cm``) moves the scan and its ground truth, so registration cannot rely on
   the template frame.

By construction ``scan_vertex = R (sum_k bary_k S[tri_k] + (detail + noise) n) + t``, with
``gt_vertices = R S + t``: the distance of a scan vertex to its ground-truth point is the
detail displacement plus the noise. Units are centimetres.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import cv2
import numpy as np
from fv_runtime.camera import euler_to_matrix
from fv_runtime.raster import IMPLS, barycentrics, rasterize

from .albedo import layout_from_landmarks, render_albedo_uv, sample_albedo_params
from .expressions import EXPRESSION_NAMES, expression_weight_dict, offsets_from_weights, transfer_jacobians
from .hybrid_dataset import DatasetWriter, DetailedScan, build_samples
from ..models.ict_prior import FacePrior
from .identity_variation import sample_extended_identity
from fv_runtime.render import vertex_normals
from .scan_detail import PersonDetail, darken_pores, pore_map, sample_detail_params, uv_scale, wrinkle_activations

log = logging.getLogger(__name__)

N_EXPRESSIONS = len(EXPRESSION_NAMES)
MAX_EDGE_FACTOR = 4.0
"""Scan edges longer than this many grid spacings (at their radius) are depth discontinuities."""
GRID_MARGIN_CM = 2.0
"""Margin of the grid's height range around the prior's neutral face."""
AXIS_DEPTH_FRACTION = 0.38
"""The cylinder's axis lies this far from the back of the face area's depth range (about 3 cm
on ICT): far enough back to see the front of the neck, near enough to see the cheeks' sides."""
_HOLE_SPOTS = (19, 24, 30, 33, 8)  # landmarks: brows (hair), nose tip (specular), columella, chin


class DetailedConfigError(ValueError):
    """A detailed-scan synthesis option is out of range."""


@dataclass(frozen=True)
class DetailedConfig:
    """Options of ``fv-train synth detailed``.

    Attributes:
        n_train, n_test: identities of each split (paper: 110 and 18); test identities follow
            the training ones.
        seed: master seed.
        grid_width, grid_height: cylindrical scan grid (angular x vertical samples).
        theta_deg: half of the grid's angular range, degrees.
        texture_size: side of the scan texture (and of the albedo it is resampled from), pixels.
        pore_resolution: side of the per-person pore map in template UV, pixels.
        pore_depth_mm: mean depth of a pore, mm.
        wrinkle_depth_mm: mean depth of a fully activated forehead line, mm.
        noise_mm: standard deviation of the scanner noise along the normal, mm.
        max_holes: at most this many random holes per scan.
        grazing_deg: cells whose normal is more than this far from the radial direction are dropped.
        rotation_deg: largest rotation of the random pose about each axis, degrees.
        translation_cm: largest translation of the random pose along each axis, cm.
        expression_jitter: per-person variation of the expression weights (0 = none).
        raster_impl: ``"numpy"`` or ``"egl"`` (same results up to ties at triangle edges).
    """

    n_train: int = 110
    n_test: int = 18
    seed: int = 0
    grid_width: int = 160
    grid_height: int = 192
    theta_deg: float = 105.0
    texture_size: int = 512
    pore_resolution: int = 2048
    pore_depth_mm: float = 0.05
    wrinkle_depth_mm: float = 0.4
    noise_mm: float = 0.03
    max_holes: int = 4
    grazing_deg: float = 78.0
    rotation_deg: float = 15.0
    translation_cm: float = 3.0
    expression_jitter: float = 0.1
    raster_impl: str = "numpy"

    def __post_init__(self) -> None:
        def bad(name: str, need: str) -> DetailedConfigError:
            return DetailedConfigError(f"{name.replace('_', '-')} must be {need}, got {getattr(self, name)!r}")

        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("int", int) and (isinstance(v, bool) or not isinstance(v, (int, np.integer))):
                raise bad(f.name, "an integer")
            if f.type in ("float", float) and (isinstance(v, bool) or not isinstance(v, (int, float))
                                               or not math.isfinite(v)):
                raise bad(f.name, "a number")
        lower = {"n_train": 0, "n_test": 0, "seed": 0, "grid_width": 8, "grid_height": 8,
                 "texture_size": 16, "pore_resolution": 16, "max_holes": 0}
        for name, lo in lower.items():
            if getattr(self, name) < lo:
                raise bad(name, f"at least {lo}")
        if self.n_train + self.n_test < 1:
            raise DetailedConfigError("n-train + n-test must be at least 1")
        for name in ("pore_depth_mm", "wrinkle_depth_mm", "noise_mm", "rotation_deg", "translation_cm",
                     "expression_jitter"):
            if getattr(self, name) < 0:
                raise bad(name, "non-negative")
        if not 10.0 <= self.theta_deg <= 175.0:
            raise bad("theta_deg", "between 10 and 175")
        if not 30.0 <= self.grazing_deg <= 90.0:
            raise bad("grazing_deg", "between 30 and 90")
        if self.rotation_deg > 90:
            raise bad("rotation_deg", "at most 90")
        if self.raster_impl not in IMPLS:
            raise bad("raster_impl", f"one of {', '.join(IMPLS)}")

    @staticmethod
    def from_options(**options) -> DetailedConfig:
        """Build from CLI options (``None`` = not given = the default); unknown names raise
        :class:`DetailedConfigError`."""
        known = {f.name for f in fields(DetailedConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise DetailedConfigError(f"unknown detailed-synthesis option(s): {', '.join(unknown)}")
        return DetailedConfig(**{k: v for k, v in options.items() if v is not None})

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def n_identities(self) -> int:
        return self.n_train + self.n_test

    def names(self) -> list[str]:
        """Every sample name in build order: ``id0000_exp00`` ... (identity-major)."""
        return [sample_name(i, e) for i in range(self.n_identities) for e in range(N_EXPRESSIONS)]


def sample_name(identity: int, expression: int) -> str:
    return f"id{identity:04d}_exp{expression:02d}"


# --------------------------------------------------------------------------- per identity


@dataclass(frozen=True)
class Person:
    """One synthetic person of the detailed set (what their 21 scans share).

    Attributes:
        identity: ``[n, 3] float32`` the neutral face in the template topology (cm).
        jacobians: ``[n, 3, 3] float32`` the deformation-transfer Jacobians of the expressions.
        neutral_area: ``[n] float64`` one-ring areas of the neutral face.
        albedo: ``[T, T, 3] float32`` sRGB albedo in the template's UV (row 0 at v = 1), pores darkened.
        detail: the fine detail (:class:`~fv_training.synth.scan_detail.PersonDetail`).
        record: JSON-friendly record of the draws.
    """

    identity: np.ndarray
    jacobians: np.ndarray
    neutral_area: np.ndarray
    albedo: np.ndarray
    detail: PersonDetail
    record: dict


_PERSON_CACHE: dict = {}


def _ring_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``[n] float64``: the area of the triangles around each vertex."""
    v = vertices.astype(np.float64)[triangles]
    a = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    return np.bincount(triangles.ravel(), np.repeat(a, 3), minlength=len(vertices))


def synth_person(prior: FacePrior, identity: int, config: DetailedConfig) -> Person:
    """The identity-level synthesis of ``identity`` (cached: the last person only)."""
    key = (identity, config.seed, config.texture_size, config.pore_resolution, config.pore_depth_mm,
           config.wrinkle_depth_mm)
    cached = _PERSON_CACHE.get(key)
    if cached is not None and cached[0] is prior:  # the cache holds the prior, so ids are not reused
        return cached[1]
    r_shape, r_albedo, r_detail = (np.random.default_rng(s) for s in
                                   np.random.SeedSequence([config.seed, identity, 0]).spawn(3))
    shape, shape_record = sample_extended_identity(prior, r_shape)
    vuv = prior.vertex_uv()
    layout = layout_from_landmarks(vuv[prior.landmarks])
    a_params = sample_albedo_params(r_albedo)
    d_params = sample_detail_params(r_detail, a_params.age, config.pore_depth_mm, config.wrinkle_depth_mm)
    cm_per_uv = uv_scale(prior)
    pores = pore_map(d_params, layout, cm_per_uv, config.pore_resolution)
    albedo = darken_pores(render_albedo_uv(a_params, layout, config.texture_size), pores, d_params.pore_depth)
    a_record = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(a_params).items()}
    person = Person(
        identity=shape,
        jacobians=transfer_jacobians(prior, shape),
        neutral_area=_ring_areas(shape, prior.triangles),
        albedo=albedo,
        detail=PersonDetail(d_params, layout, cm_per_uv, pores),
        record={"shape": shape_record, "albedo": a_record, "detail": d_params.to_dict()},
    )
    _PERSON_CACHE.clear()
    _PERSON_CACHE[key] = (prior, person)
    return person


# --------------------------------------------------------------------------- scanning


@dataclass(frozen=True)
class CylinderGrid:
    """The scan grid: column ``j`` at ``theta = -theta_max + (j + 0.5) * 2 theta_max / W``,
    row ``i`` at ``y = y_top - (i + 0.5) (y_top - y_bottom) / H`` (cm), around the vertical
    axis ``x = 0, z = z_axis``."""

    width: int
    height: int
    theta_max: float  # radians
    y_top: float
    y_bottom: float
    z_axis: float

    @property
    def d_theta(self) -> float:
        return 2.0 * self.theta_max / self.width

    @property
    def d_y(self) -> float:
        return (self.y_top - self.y_bottom) / self.height


def cylinder_grid(prior: FacePrior, config: DetailedConfig) -> CylinderGrid:
    """The grid of ``config`` around the prior's neutral face: its height range plus
    :data:`GRID_MARGIN_CM`, the axis at :data:`AXIS_DEPTH_FRACTION` of its depth range."""
    v = prior.neutral
    return CylinderGrid(int(config.grid_width), int(config.grid_height), math.radians(config.theta_deg),
                        float(v[:, 1].max()) + GRID_MARGIN_CM, float(v[:, 1].min()) - GRID_MARGIN_CM,
                        float(v[:, 2].min() + AXIS_DEPTH_FRACTION * np.ptp(v[:, 2])))


def surface_to_grid(points: np.ndarray, grid: CylinderGrid) -> np.ndarray:
    """``[n, 3]`` cm -> ``[n, 3]`` (column, row, depth) screen coordinates of the grid; the
    depth grows inwards (the outermost surface is nearest)."""
    p = np.asarray(points, np.float64)
    dz = p[:, 2] - grid.z_axis
    theta = np.arctan2(p[:, 0], dz)
    radius = np.hypot(p[:, 0], dz)
    col = (theta + grid.theta_max) / grid.d_theta
    row = (grid.y_top - p[:, 1]) / grid.d_y
    return np.stack([col, row, 1000.0 - radius], 1)


def _triangulate(valid: np.ndarray, pos: np.ndarray, radius: np.ndarray, grid: CylinderGrid) -> np.ndarray:
    """Triangles ``[f, 3]`` (flat cell indices, counter-clockwise seen from outside) over the
    valid cells of an ``[H, W]`` grid; ``pos [H*W, 3]`` and ``radius [H*W]`` per cell."""
    h, w = valid.shape
    idx = np.arange(h * w).reshape(h, w)
    tl, tr, bl, br = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    vf = valid.ravel()
    a, b, c, d = vf[tl], vf[tr], vf[bl], vf[br]
    # in (right, up) coordinates bl=(0,0), br=(1,0), tr=(1,1), tl=(0,1); each option is CCW
    full = a & b & c & d
    diag1 = np.linalg.norm(pos[bl] - pos[tr], axis=1) <= np.linalg.norm(pos[br] - pos[tl], axis=1)
    cands = [
        (bl, br, tr, (full & diag1) | (~a & b & c & d)),
        (bl, tr, tl, (full & diag1) | (a & b & c & ~d)),
        (bl, br, tl, (full & ~diag1) | (a & ~b & c & d)),
        (br, tr, tl, (full & ~diag1) | (a & b & ~c & d)),
    ]
    tris = np.concatenate([np.stack([p, q, r], 1)[m] for p, q, r, m in cands])
    if not len(tris):
        return tris.reshape(0, 3)
    e = np.stack([np.linalg.norm(pos[tris[:, i]] - pos[tris[:, (i + 1) % 3]], axis=1) for i in range(3)], 1)
    nominal = np.hypot(radius[tris].mean(1) * grid.d_theta, grid.d_y)
    return tris[e.max(1) <= MAX_EDGE_FACTOR * nominal]


def _texture(albedo: np.ndarray, cell_uv: np.ndarray, covered: np.ndarray, size: int) -> np.ndarray:
    """Resample the template-UV ``albedo`` into the scan grid's UV square: ``[size, size, 3] uint8``.

    ``cell_uv [H, W, 2]`` is the template UV seen at each covered cell; it is upsampled by
    normalised bilinear interpolation (so uncovered cells do not bleed in), then the albedo is
    looked up; pixels outside the covered area are black."""
    m = covered.astype(np.float32)
    num = cv2.resize(cell_uv.astype(np.float32) * m[..., None], (size, size), interpolation=cv2.INTER_LINEAR)
    den = cv2.resize(m, (size, size), interpolation=cv2.INTER_LINEAR)
    uv = num / np.maximum(den, 1e-6)[..., None]
    ta_h, ta_w = albedo.shape[:2]
    map_x = (uv[..., 0] * ta_w - 0.5).astype(np.float32)
    map_y = ((1.0 - uv[..., 1]) * ta_h - 0.5).astype(np.float32)
    img = cv2.remap(albedo, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    img = np.where((den > 0.25)[..., None], img, 0.0)
    return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)


def expression_surface(prior: FacePrior, person: Person, identity: int, expression: int,
                       config: DetailedConfig) -> tuple[np.ndarray, dict, np.ndarray]:
    """The smooth surface of ``person`` (identity number ``identity``) in ``expression``:
    (``[n, 3]`` vertices in the template topology and frame, cm; the expression's blendshape
    weights; ``[n] float64`` the wrinkle gate per vertex, 1 + the local compression against the
    neutral face over 0.1, clipped to [0.5, 1.5]). Deterministic like the scans."""
    r_weights = np.random.default_rng(np.random.SeedSequence([config.seed, identity, expression + 1]).spawn(4)[0])
    weights = expression_weight_dict(expression, r_weights, config.expression_jitter)
    surface = person.identity + offsets_from_weights(prior, person.identity, weights, person.jacobians)
    area = _ring_areas(surface, prior.triangles)
    compression = 1.0 - np.sqrt(area / np.maximum(person.neutral_area, 1e-12))  # > 0: compressed
    return surface, weights, 1.0 + np.clip(compression / 0.1, -0.5, 0.5)


def make_detailed_scan(prior: FacePrior, index: int, config: DetailedConfig) -> DetailedScan:
    """Synthesize sample ``index`` of ``config.names()`` (identity ``index // 21``, expression
    ``index % 21``); deterministic for given (seed, identity, expression) and settings."""
    if not 0 <= index < config.n_identities * N_EXPRESSIONS:
        raise DetailedConfigError(f"sample index {index} outside 0..{config.n_identities * N_EXPRESSIONS - 1}")
    ident, expr = divmod(int(index), N_EXPRESSIONS)
    person = synth_person(prior, ident, config)
    _, r_pose, r_noise, r_holes = (np.random.default_rng(s) for s in
                                   np.random.SeedSequence([config.seed, ident, expr + 1]).spawn(4))
    surface, weights, gate_v = expression_surface(prior, person, ident, expr, config)
    tris = prior.triangles

    # 1. cylindrical grid
    grid = cylinder_grid(prior, config)
    screen = surface_to_grid(surface, grid)
    kept_ids = np.flatnonzero(np.ptp(screen[tris, 0], axis=1) * grid.d_theta < math.pi)  # no wrap at the back
    kept = tris[kept_ids]
    raster = rasterize(screen, kept, grid.width, grid.height, impl=config.raster_impl)
    flat = np.ones_like(screen)
    flat[:, :2] = screen[:, :2]
    bary_img = barycentrics(flat, kept, raster.tri_id)  # affine in the grid = exact on the triangle
    covered = raster.mask
    cells = np.flatnonzero(covered.ravel())
    t_local = raster.tri_id.ravel()[cells]
    bary = bary_img.reshape(-1, 3)[cells].astype(np.float64)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(1, keepdims=True)
    t_id = kept_ids[t_local]
    corners = tris[t_id]
    point = np.einsum("mk,mkc->mc", bary, surface.astype(np.float64)[corners])
    normals = vertex_normals(surface, tris, dtype=np.float64)
    normal = np.einsum("mk,mkc->mc", bary, normals[corners])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    tuv = np.einsum("mk,mkc->mc", bary, prior.uv.astype(np.float64)[prior.tri_uv[t_id]])

    # 2. grazing cells and holes
    radial = np.stack([point[:, 0], np.zeros(len(point)), point[:, 2] - grid.z_axis], 1)
    radius = np.linalg.norm(radial, axis=1)
    facing = np.einsum("mc,mc->m", normal, radial) / np.maximum(radius, 1e-9)
    keep = facing >= math.cos(math.radians(config.grazing_deg))
    holes = []
    for _ in range(int(r_holes.integers(0, config.max_holes + 1))):
        if r_holes.random() < 0.5:
            centre = surface[prior.landmarks[int(r_holes.choice(_HOLE_SPOTS))]].astype(np.float64)
        else:
            centre = point[int(r_holes.integers(0, len(point)))]
        rad = float(r_holes.uniform(0.2, 0.9))
        keep &= np.linalg.norm(point - centre, axis=1) > rad
        holes.append({"centre": [round(float(c), 4) for c in centre], "radius_cm": round(rad, 4)})

    # 3. detail and noise along the normal
    gate = np.einsum("mk,mk->m", bary, gate_v[corners])
    detail = person.detail.displacement(tuv, wrinkle_activations(weights), gate).astype(np.float64)
    noise = r_noise.normal(0.0, config.noise_mm / 10.0, len(point))
    scanned = point + (detail + noise)[:, None] * normal

    # 4. triangulate the grid, keep the vertices in use
    h, w = grid.height, grid.width
    valid = np.zeros(h * w, bool)
    valid[cells[keep]] = True
    pos = np.zeros((h * w, 3))
    pos[cells] = scanned
    rad_cell = np.zeros(h * w)
    rad_cell[cells] = radius
    faces = _triangulate(valid.reshape(h, w), pos, rad_cell, grid)
    used = np.zeros(h * w, bool)
    used[faces.ravel()] = True
    cell_of = np.full(h * w, -1, np.int64)
    cell_of[cells] = np.arange(len(cells))
    used_cells = np.flatnonzero(used)
    remap = np.full(h * w, -1, np.int64)
    remap[used_cells] = np.arange(len(used_cells))
    rows, cols = np.divmod(used_cells, w)
    scan_uv = np.stack([(cols + 0.5) / w, 1.0 - (rows + 0.5) / h], 1)
    src = cell_of[used_cells]

    # 5. texture in the scan's own uv, then the random pose
    cell_uv = np.zeros((h * w, 2))
    cell_uv[cells] = tuv
    texture = _texture(person.albedo, cell_uv.reshape(h, w, 2), covered, config.texture_size)
    rot_deg = r_pose.uniform(-config.rotation_deg, config.rotation_deg, 3)
    trans = r_pose.uniform(-config.translation_cm, config.translation_cm, 3)
    rot = euler_to_matrix(np.radians(rot_deg))
    verts = pos[used_cells] @ rot.T + trans
    gt = surface.astype(np.float64) @ rot.T + trans

    d_used = detail[src]
    meta = {
        "seed": config.seed, "identity_index": ident, "expression_name": EXPRESSION_NAMES[expr],
        "expression_weights": weights, "person": person.record,
        "pose": {"rotation_deg": rot_deg.tolist(), "translation_cm": trans.tolist(),
                 "matrix": rot.tolist()},
        "holes": holes, "grid": asdict(grid), "noise_mm": config.noise_mm,
        "detail_mm": {"min": float(d_used.min() * 10) if len(d_used) else 0.0,
                      "max": float(d_used.max() * 10) if len(d_used) else 0.0,
                      "rms": float(np.sqrt(np.mean(d_used ** 2)) * 10) if len(d_used) else 0.0},
        "counts": {"vertices": len(used_cells), "triangles": len(faces), "covered_cells": len(cells)},
        "units": "cm",
    }
    return DetailedScan(
        name=sample_name(ident, expr), identity=f"id{ident:04d}", expression=expr,
        split="train" if ident < config.n_train else "test",
        vertices=verts.astype(np.float32), triangles=remap[faces].astype(np.int32),
        uv=scan_uv.astype(np.float32), texture=texture, gt_vertices=gt.astype(np.float32),
        gt_triangle=t_id[src].astype(np.int32), gt_bary=bary[src].astype(np.float32), meta=meta,
    )


def synth_detailed(out_dir: Path | str, prior: FacePrior, config: DetailedConfig,
                   ray_address: str | None = None) -> dict:
    """Build (or resume) the detailed dataset in ``out_dir`` (on Ray with ``ray_address``, ``""`` for
    a local instance); returns the stats of
    :func:`~fv_training.synth.hybrid_dataset.build_samples` plus ``"identities"`` and ``"expressions"``."""
    writer = DatasetWriter(out_dir, "detailed", config.to_dict())
    names = config.names()
    log.info("detailed scans: %d identities (%d train, %d test) x %d expressions -> %s",
             config.n_identities, config.n_train, config.n_test, N_EXPRESSIONS, writer.root)
    stats = build_samples(writer, names, lambda i, _name: make_detailed_scan(prior, i, config),
                          label="detailed scans", ray_address=ray_address, person=lambda i: i // N_EXPRESSIONS)
    stats.pop("notes")
    return {**stats, "identities": config.n_identities, "expressions": N_EXPRESSIONS}
