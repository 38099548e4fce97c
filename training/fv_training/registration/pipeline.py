"""Registration of the template to coarse captures, detailed scans and user scans (paper §4.1).

Every sample goes through the same steps:

1. **3-D landmarks.** The runtime's ONNX detector (MediaPipe, 468 points) runs on colour
   images of the sample: on every RGB frame of a coarse capture, each landmark lifted to 3-D
   through the frame's depth (median over a small window, moved into the cloud's frame by the
   fusion's frame pose, then the median over frames); on a frontal rendering of a scan, each
   landmark lifted through the rendering's triangle-id buffer onto the scan surface (detected
   twice per rendering, the second time with eyes and a mouth painted behind the scan's holes:
   3.77 against 4.18 mm 3-D landmark error on 8 detailed scans). Landmarks may also be given
   (user scans).
2. **Similarity alignment** of the template's embedded landmarks (:class:`LandmarkSet`: the
   bundle's ``lm_vertices``/``lm_bary``) to the 3-D landmarks: weighted Umeyama, re-solved twice without the landmarks
   whose residual exceeds three times the median.
3. **Base-model fit** (the paper's order for detailed scans, "fit the base model first with
   the 3D landmarks"; on by default for detailed scans and user scans, off for coarse captures,
   where it measured worse): shape and expression coefficients of the bundle's PCA model by ridge regression
   on the landmarks, then a few rounds on closest-point correspondences of the whole surface,
   alternating with the similarity.
4. **Non-rigid ICP** (:mod:`fv_training.registration.nonrigid_icp`) of the (fitted) template to the sample's
   points, with the landmark term.
5. **Up-sampling in UV** (detailed and user scans, :mod:`fv_training.registration.uv_upsampling`): the
   registration resampled on the UV texel grid (``uv_size``) and moved along its normals onto
   the scan, which gives the scan's fine detail as a displacement map in the template's UV.

The result is a :class:`~fv_training.synth.hybrid_dataset.Registration` in the template topology, in
the sample's frame, with colours sampled from the sample and the error against the ground
truth that synthesis kept (per-vertex distance to the true surface in the template topology, over
the narrow face, in mm).
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fv_runtime.bundle import Bundle, load_bundle
from fv_runtime.contract import Names, NoLandmarks68Error
from fv_runtime.detect import NoFaceError, find_faces
from fv_runtime.raster import rasterize
from fv_runtime.refine import refine_landmarks

from ..synth.hybrid_dataset import CoarseCapture, DetailedScan, Registration
from ..synth.identity_variation import NARROW_FACE_VERTICES
from ..models.landmark_embedding import BACKGROUND_GREY, _bary_on_surface, render_view
from ..evaluation.face_metric import umeyama
from fv_runtime.render import vertex_normals

from .nonrigid_icp import NICPConfig, SimilarityTransform, nonrigid_icp, prepare_template
from .uv_upsampling import DetailConfig, DetailResult, UVGrid, build_uv_grid, refine_detail

log = logging.getLogger(__name__)


class RegistrationError(ValueError):
    """A sample cannot be registered (no face found, too few landmarks, ...)."""


@dataclass(frozen=True)
class RegisterConfig:
    """Settings of :func:`register_capture` / :func:`register_scan` / :func:`register_points`.

    Attributes:
        min_landmarks: fewest 3-D landmarks a sample must yield.
        landmark_outlier: before NICP, landmarks farther from the aligned template than this
            many times the median distance are dropped.
        depth_window: half-size (pixels) of the window whose median depth lifts a landmark.
        max_depth_spread: a lifted landmark is dropped when the depths in its window spread
            more than this (cm; a depth edge).
        base_fit_coarse: fit the base model before NICP for coarse captures.
        base_fit_detailed: the same for detailed scans (the paper's order: 3.19 against 3.30 mm
            correspondence error and 0.48 against 0.60 mm surface error on 8 detailed scans;
            for coarse captures it measured worse, 3.75 against 2.95 mm on 12).
        base_fit_user: the same for the user's scans.
        base_fit_rounds: closest-point rounds of the base-model fit.
        base_fit_sigma: expected residual of the base-model fit (cm): the coefficients' prior
            weighs like one residual of this size.
        base_fit_landmark_share: weight of all landmarks together against the whole surface
            in the closest-point rounds.
        nicp_stiffness, nicp_landmark_weights, nicp_iterations: the NICP schedule (stiffer than
            Amberg's 50 ... 0.8, which slid further along the surface: 3.06 against 2.81 mm
            correspondence error on coarse captures).
        nicp_max_distance: NICP correspondence rejection distance, fraction of the template's
            bounding-box diagonal.
        render_size: size of the frontal rendering of a scan for landmark detection.
        colour_neighbours: sample points averaged for a registered vertex's colour.
        uv_size: side of the UV grid of step 5 (texels; 256 spaces the dense vertices about
            1.3 mm apart on the default template, like the synthesized scans); 0 skips step 5.
        detail_smoothness: membrane weight of step 5 (larger: smoother, less scanner noise).
        detail_max_mm: step 5 rejects matches farther than this along the normal.
        refine_landmarks: move the detected 2-D landmarks with the bundle's landmark refiner
            (when it has one) before lifting them.
        observed_mm: a registered vertex counts as observed (``Registration.observed``) when a
            sample point lies within this distance; the paper model predicts the others (2 mm:
            0.429 mm scan-fit error against 0.431 at 1.5 mm and 0.440 at 3 mm, 300 coarse).
    """

    min_landmarks: int = 60
    landmark_outlier: float = 2.0
    depth_window: int = 2
    max_depth_spread: float = 1.0
    base_fit_coarse: bool = False
    base_fit_detailed: bool = True
    base_fit_user: bool = True
    base_fit_rounds: int = 3
    base_fit_sigma: float = 0.1
    base_fit_landmark_share: float = 0.1
    nicp_stiffness: tuple[float, ...] = (50.0, 30.0, 20.0, 15.0, 10.0)
    nicp_landmark_weights: tuple[float, ...] = (5.0, 2.0, 0.5, 0.0, 0.0)
    nicp_iterations: int = 3
    nicp_max_distance: float = 0.05
    render_size: int = 512
    colour_neighbours: int = 4
    uv_size: int = 256
    detail_smoothness: float = 0.5
    detail_max_mm: float = 3.0
    refine_landmarks: bool = True
    observed_mm: float = 2.0

    def __post_init__(self) -> None:
        if self.min_landmarks < 3:
            raise RegistrationError(f"min-landmarks must be at least 3, got {self.min_landmarks}")
        if self.landmark_outlier <= 0:
            raise RegistrationError(f"landmark-outlier must be positive, got {self.landmark_outlier}")
        if self.depth_window < 0 or self.max_depth_spread <= 0:
            raise RegistrationError("depth-window must be >= 0 and max-depth-spread > 0")
        if self.render_size < 128:
            raise RegistrationError(f"render-size must be at least 128, got {self.render_size}")
        if self.base_fit_rounds < 0 or self.base_fit_sigma <= 0 or self.base_fit_landmark_share < 0:
            raise RegistrationError("base-fit-rounds must be >= 0, base-fit-sigma > 0, base-fit-landmark-share >= 0")
        if not self.observed_mm > 0:
            raise RegistrationError(f"observed-mm must be positive, got {self.observed_mm}")
        if self.colour_neighbours < 1:
            raise RegistrationError(f"colour-neighbours must be at least 1, got {self.colour_neighbours}")
        try:
            self.nicp_config()
        except ValueError as exc:
            raise RegistrationError(f"NICP schedule: {exc}") from None
        if self.uv_size != 0 and not 8 <= self.uv_size <= 4096:
            raise RegistrationError(f"uv-size must be 0 (no up-sampling) or in [8, 4096], got {self.uv_size}")
        try:
            self.detail_config()
        except ValueError as exc:
            raise RegistrationError(str(exc)) from None

    @staticmethod
    def from_options(**options) -> RegisterConfig:
        """Build from CLI options, where ``None`` means "not given" (keeps the default)."""
        return RegisterConfig(**{k: v for k, v in options.items() if v is not None})

    def nicp_config(self) -> NICPConfig:
        return NICPConfig(stiffness=self.nicp_stiffness, landmark_weights=self.nicp_landmark_weights,
                          iterations=self.nicp_iterations, max_distance=self.nicp_max_distance)

    def detail_config(self) -> DetailConfig:
        return DetailConfig(smoothness=self.detail_smoothness, max_height_mm=self.detail_max_mm)


@dataclass(frozen=True)
class LandmarkSet:
    """Landmarks as points on the template surface.

    Attributes:
        corners: ``[k, 3] int64`` vertex indices of the triangle each landmark lies in.
        bary: ``[k, 3] float64`` its barycentric coordinates there.
        weight: ``[k] float64`` reliability in [0, 1].
    """

    corners: np.ndarray
    bary: np.ndarray
    weight: np.ndarray

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """The landmark points ``[k, 3]`` of a template-topology mesh ``[n, 3]``."""
        return (np.asarray(vertices, np.float64)[self.corners] * self.bary[..., None]).sum(1)


#: what registration reads from a bundle: the template's arrays and the detection graphs
TEMPLATE_ARRAYS = (Names.MEAN_SHAPE, Names.TRIANGLES, Names.UV, Names.TRI_UV, Names.LANDMARKS_68, Names.LM_VERTICES,
                   Names.LM_BARY, Names.LM_WEIGHT, Names.SHAPE_BASIS, Names.SHAPE_STD, Names.EXP_BASIS, Names.EXP_STD)
TEMPLATE_GRAPHS = (Names.FACE_DETECTOR, Names.FACE_LANDMARKS, Names.LANDMARK_REFINER)


def template_sha256(bundle: Bundle) -> str:
    """sha256 over the files of ``bundle`` that registration reads (:data:`TEMPLATE_ARRAYS`,
    :data:`TEMPLATE_GRAPHS`, by the hashes its manifest lists): a registered folder resumes
    across bundle changes that leave them alone (re-traced gradient graphs, say)."""
    m = bundle.manifest
    files = sorted([m.arrays[n].file for n in TEMPLATE_ARRAYS if n in m.arrays]
                   + [m.graphs[g].file for g in TEMPLATE_GRAPHS if g in m.graphs])
    return hashlib.sha256("".join(f"{f} {m.files[f]}\n" for f in files).encode()).hexdigest()


class Template:
    """The template the samples are registered to: a bundle's mean face, its landmark embedding,
    its PCA bases (for the base-model fit) and its face detector.

    Attributes:
        vertices: ``[n, 3] float64`` the mean face, cm.
        triangles: ``[t, 3] int64``.
        mediapipe: :class:`LandmarkSet` of the 468 MediaPipe landmarks (the bundle's embedding).
        multipie: :class:`LandmarkSet` of the 68 Multi-PIE landmark vertices, ``None`` for a
            bundle without them (its source model had none, a FaceVerse v3 import).
        basis: ``[k, 3n] float64`` shape and expression directions scaled by their std.
    """

    def __init__(self, bundle: Bundle | str | None = None):
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        a = self.bundle.array
        missing = [n for n in (Names.LM_VERTICES, Names.LM_BARY, Names.LM_WEIGHT) if n not in self.bundle.manifest.arrays]
        missing += [g for g in (Names.FACE_DETECTOR, Names.FACE_LANDMARKS) if g not in self.bundle.manifest.graphs]
        if missing:
            raise RegistrationError(f"bundle {self.bundle.root} lacks {', '.join(missing)} (export it with --mediapipe)")
        self.vertices = a(Names.MEAN_SHAPE).astype(np.float64)
        self.triangles = a(Names.TRIANGLES).astype(np.int64)
        self.mediapipe = LandmarkSet(a(Names.LM_VERTICES).astype(np.int64), a(Names.LM_BARY).astype(np.float64),
                                     a(Names.LM_WEIGHT).astype(np.float64))
        self.multipie = None
        if Names.LANDMARKS_68 in self.bundle.manifest.arrays:
            lm68 = a(Names.LANDMARKS_68).astype(np.int64)
            self.multipie = LandmarkSet(np.repeat(lm68[:, None], 3, 1), np.tile([1.0, 0.0, 0.0], (len(lm68), 1)),
                                        np.ones(len(lm68)))
        shape = a(Names.SHAPE_BASIS).astype(np.float64) * a(Names.SHAPE_STD).astype(np.float64)[:, None]
        exp = a(Names.EXP_BASIS).astype(np.float64) * a(Names.EXP_STD).astype(np.float64)[:, None]
        self.basis = np.concatenate([shape, exp])
        self.n_shape = len(shape)
        # the face area (ICT's narrow face, the first vertices) where a template has it
        self.face_region = np.arange(self.n_vertices) < min(NARROW_FACE_VERTICES, self.n_vertices)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def nicp_prepared(self, config: NICPConfig):
        """The NICP deformation graph and orderings of this topology for ``config`` (cached)."""
        key = (config.impl, config.graph_nodes, config.graph_neighbours, config.vertex_stages)
        cache = self.__dict__.setdefault("_nicp", {})
        if key not in cache:
            cache[key] = prepare_template(self.vertices, self.triangles, config)
        return cache[key]

    def uv_grid(self, size: int) -> UVGrid:
        """The dense UV-grid mesh of the face area at ``size`` texels (cached)."""
        cache = self.__dict__.setdefault("_uv_grid", {})
        if size not in cache:
            a = self.bundle.array
            cache[size] = build_uv_grid(self.vertices, self.triangles, a(Names.UV), a(Names.TRI_UV), size,
                                        self.face_region)
        return cache[size]

    def detect(self, rgb: np.ndarray, name: str, refine: bool = True) -> np.ndarray:
        """468 landmarks ``[468, 2] float64`` in continuous pixel coordinates (pixel centres at
        +0.5) of the best face in ``rgb``, moved by the bundle's landmark refiner when it has one
        and ``refine``; raises RegistrationError when there is no face."""
        try:
            face = find_faces(rgb, self.bundle.session(Names.FACE_DETECTOR),
                              self.bundle.session(Names.FACE_LANDMARKS), image_name=name)[0]
        except NoFaceError as exc:
            raise RegistrationError(str(exc)) from None
        if refine and Names.LANDMARK_REFINER in self.bundle.manifest.graphs:
            face = refine_landmarks(rgb, face, self.bundle.session(Names.LANDMARK_REFINER))
        return face.target[:, :2].astype(np.float64) + 0.5


# ------------------------------------------------------------------ 3-D landmarks
def lift_with_depth(lm_xy: np.ndarray, depth: np.ndarray, rgb_intrinsics, depth_intrinsics,
                    window: int = 2, max_spread: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Lift image landmarks to camera-frame 3-D points through a registered depth frame.

    Args:
        lm_xy: ``[k, 2]`` continuous pixel coordinates in the colour frame.
        depth: ``[h, w]`` depth in cm along the view axis, 0 = no data.
        rgb_intrinsics, depth_intrinsics: ``(f, cx, cy)`` of the two frames (one camera centre).
        window: half-size of the depth window; the median of its valid depths is used.
        max_spread: drop a landmark whose window's valid depths spread more than this (cm).

    Returns:
        (``[k, 3] float64`` camera-frame points (camera looks down -z, y up), ``[k] bool`` valid).
    """
    f, cx, cy = (float(c) for c in rgb_intrinsics)
    fd, cxd, cyd = (float(c) for c in depth_intrinsics)
    rays = np.stack([(lm_xy[:, 0] - cx) / f, -(lm_xy[:, 1] - cy) / f], axis=1)  # X/d, Y/d
    u = rays[:, 0] * fd + cxd
    v = -rays[:, 1] * fd + cyd
    h, w = depth.shape
    out = np.zeros((len(lm_xy), 3))
    valid = np.zeros(len(lm_xy), bool)
    for k, (x, y) in enumerate(zip(u, v)):
        j, i = int(np.floor(x)), int(np.floor(y))
        if not (0 <= i < h and 0 <= j < w):
            continue
        patch = depth[max(i - window, 0):i + window + 1, max(j - window, 0):j + window + 1]
        vals = patch[patch > 0]
        if not len(vals) or vals.max() - vals.min() > max_spread:
            continue
        d = float(np.median(vals))
        out[k] = (rays[k, 0] * d, rays[k, 1] * d, -d)
        valid[k] = True
    return out, valid


def _median_landmarks(per_view: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-landmark median of ``[k, 3]`` estimates (NaN = not seen) over views: (``[k, 3]``,
    ``[k] bool`` seen at least once)."""
    stack = np.stack(per_view)
    valid = np.isfinite(stack[..., 0]).any(0)
    out = np.zeros((stack.shape[1], 3))
    out[valid] = np.nanmedian(stack[:, valid], axis=0)
    return out, valid


def capture_landmarks(capture: CoarseCapture, template: Template, config: RegisterConfig) -> tuple[np.ndarray, np.ndarray]:
    """3-D landmarks of a coarse capture in its cloud's frame: the per-landmark median over the
    frames where it was detected and lifted. Returns (``[468, 3]``, ``[468] bool`` valid)."""
    per_frame = []
    for j in range(len(capture.rgb)):
        try:
            xy = template.detect(capture.rgb[j], f"{capture.name} frame {j}", config.refine_landmarks)
        except RegistrationError:
            continue
        pts, ok = lift_with_depth(xy, capture.depth[j], capture.rgb_intrinsics, capture.depth_intrinsics,
                                  config.depth_window, config.max_depth_spread)
        pose = np.asarray(capture.frame_poses[j], np.float64)
        pts = pts @ pose[:3, :3].T + pose[:3, 3]
        pts[~ok] = np.nan
        per_frame.append(pts)
    if not per_frame:
        raise RegistrationError(f"{capture.name}: no face found in any of its {len(capture.rgb)} frames")
    return _median_landmarks(per_frame)


SCAN_VIEWS = ((0.0, 0.0), (-15.0, 0.0), (15.0, 0.0), (0.0, -10.0), (0.0, 10.0))
"""(yaw, pitch) degrees of the renderings a scan's landmarks are detected on."""


def mesh_landmarks(vertices: np.ndarray, triangles: np.ndarray, colours: np.ndarray, template: Template,
                   name: str, size: int = 512, views=SCAN_VIEWS, impl: str = "egl",
                   paint_holes: bool = True, refine: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """3-D landmarks of a coloured mesh facing +z: detected on renderings from a few views
    around the front, each lifted through its triangle-id buffer onto the surface, then the
    per-landmark median over the views (``impl``: the rasterizer, ``"egl"`` falling back to
    ``"numpy"``). With ``paint_holes``, each view is detected twice: the second time with eyes
    and a mouth interior painted behind the mesh where the first detection put them (a scan's
    eyes and mouth are holes, which the detector has never seen on a face). ``refine``: the
    bundle's landmark refiner moves the final detections (:meth:`Template.detect`). Returns
    (``[468, 3]``, ``[468] bool`` valid)."""
    from fv_runtime.detect import EYE_CONTOURS, INNER_LIPS

    from ..synth.synthetic_faces import paint_eyes_and_mouth

    v = np.asarray(vertices, np.float64)
    extent = float(np.linalg.norm(v.max(0) - v.min(0)))
    distance = 3.0 * extent  # the face fills about half the image at focal 1.4 size
    per_view = []
    for yaw, pitch in views:
        rgb, screen, _, _ = render_view(v.astype(np.float32), colours, triangles, yaw, pitch, size=size,
                                        focal=1.4 * size, distance=distance)
        label = f"{name} (yaw {yaw:g}, pitch {pitch:g})"
        try:
            xy = template.detect(rgb, label, refine and not paint_holes)
            if paint_holes:
                background = paint_eyes_and_mouth(np.full_like(rgb, BACKGROUND_GREY),
                                                  [xy[list(e)] for e in EYE_CONTOURS], xy[list(INNER_LIPS)],
                                                  np.random.default_rng(0))
                rgb, _, _, _ = render_view(v.astype(np.float32), colours, triangles, yaw, pitch, size=size,
                                           focal=1.4 * size, distance=distance, background=background)
                xy = template.detect(rgb, label, refine)
        except RegistrationError:
            continue
        raster = rasterize(screen, triangles.astype(np.int32), size, size, impl=impl)
        out = np.full((len(xy), 3), np.nan)
        for k, (x, y) in enumerate(xy):
            i, j = int(np.floor(y)), int(np.floor(x))
            if 0 <= i < size and 0 <= j < size and raster.tri_id[i, j] >= 0:
                t = int(raster.tri_id[i, j])
                out[k] = _bary_on_surface((x, y), t, screen, triangles) @ v[triangles[t]]
        per_view.append(out)
    if not per_view:
        raise RegistrationError(f"no face found on any rendering of {name}")
    return _median_landmarks(per_view)


# ------------------------------------------------------------------ alignment and base fit
def robust_similarity(src: np.ndarray, dst: np.ndarray, weights: np.ndarray, rounds: int = 2):
    """Similarity taking ``src [k, 3]`` onto ``dst [k, 3]`` (weighted by ``weights [k]``), re-solved
    ``rounds`` times without the points whose residual exceeds three times the median.
    Returns (:class:`~fv_training.registration.nonrigid_icp.SimilarityTransform`, ``[k] bool`` inliers)."""
    keep = weights > 0
    for _ in range(rounds + 1):
        scale, rotation, translation = umeyama(src[keep], dst[keep], weights=weights[keep])
        sim = SimilarityTransform(scale, rotation, translation)
        res = np.linalg.norm(sim.apply(src) - dst, axis=1)
        new_keep = (weights > 0) & (res <= 3.0 * np.median(res[weights > 0]))
        if (new_keep == keep).all():
            break
        keep = new_keep
    return sim, keep


def fit_base_model(template: Template, points: np.ndarray, normals: np.ndarray | None, lm_target: np.ndarray,
                   lm_keep: np.ndarray, config: RegisterConfig, landmark_set: LandmarkSet | None = None) -> tuple[np.ndarray, object, dict]:
    """Fit the template's PCA model (shape + expression) and a similarity to a sample.

    MAP estimate with unit-variance coefficients: ``min sum r^2 / sigma^2 + |c|^2`` where the
    residuals ``r`` are the landmarks' (first round: landmarks only) and then, each round, every
    vertex's point-to-plane distance (point-to-point without normals) to its nearest sample
    point, with the landmarks kept at ``base_fit_landmark_share`` of the surface's weight;
    ``sigma = base_fit_sigma`` cm. The similarity is re-solved on the landmarks after each round.

    Args:
        points: ``[m, 3]`` the sample's points; ``normals [m, 3]`` or None.
        lm_target: ``[k, 3]`` 3-D landmarks; ``lm_keep [k] bool`` those to use.
        landmark_set: where those landmarks lie on the template (default: MediaPipe's 468).

    Returns:
        (model-frame vertices ``[n, 3]``, similarity model -> sample, record with the
        coefficients and the landmark RMS per round).
    """
    from scipy.spatial import cKDTree

    n = template.n_vertices
    lms = landmark_set or template.mediapipe
    w = lms.weight * lm_keep
    basis = template.basis.reshape(len(template.basis), n, 3)
    lm_basis = (basis[:, lms.corners] * lms.bary[None, ..., None]).sum(2)  # [n_basis, k, 3]
    lm_mean = lms.points(template.vertices)
    inv_sigma2 = 1.0 / config.base_fit_sigma ** 2
    verts = template.vertices.copy()
    sim, keep = robust_similarity(lms.points(verts), lm_target, w)
    tree = cKDTree(points)
    record: dict = {"landmark_rms_cm": []}
    coeffs = np.zeros(len(basis))
    flat = basis.reshape(len(basis), -1)
    lm_flat = lm_basis.reshape(len(basis), -1)
    idx = ok = None  # closest-point correspondences, set at the end of each round
    for r in range(config.base_fit_rounds + 1):
        def to_model(x, sim=sim):
            return (x - sim.translation) @ sim.rotation / sim.scale
        lw = w * keep
        lw3 = np.repeat(lw, 3)
        gram_lm = (lm_flat * lw3) @ lm_flat.T
        rhs_lm = lm_flat @ (lw3 * (to_model(lm_target) - lm_mean).reshape(-1))
        if r == 0:
            scale_lm = n / max(lw.sum(), 1e-9)
            gram, rhs = scale_lm * gram_lm, scale_lm * rhs_lm
        else:
            target = to_model(points[idx[ok]]) - template.vertices[ok]
            if normals is not None:
                nrm = normals[idx[ok]] @ sim.rotation  # into the model frame
                rows = (basis[:, ok] * nrm[None]).sum(2)  # [k, n_ok] point-to-plane rows
                rhs = rows @ (target * nrm).sum(1)
            else:
                rows = basis[:, ok].reshape(len(basis), -1)
                rhs = rows @ target.reshape(-1)
            scale_lm = config.base_fit_landmark_share * ok.sum() / max(lw.sum(), 1e-9)
            gram = rows @ rows.T + scale_lm * gram_lm
            rhs = rhs + scale_lm * rhs_lm
        coeffs = np.linalg.solve(inv_sigma2 * gram + np.eye(len(basis)), inv_sigma2 * rhs)
        verts = template.vertices + (coeffs @ flat).reshape(n, 3)
        # the similarity: landmarks plus (after the first round) every vertex's closest point
        sim, keep = robust_similarity(lms.points(verts), lm_target, w)
        for _ in range(2):
            dist, idx = tree.query(sim.apply(verts))
            ok = dist < 3.0 * np.median(dist)
            lm_share = config.base_fit_landmark_share * ok.sum() / max((w * keep).sum(), 1e-9)
            src = np.concatenate([lms.points(verts)[keep], verts[ok]])
            dst = np.concatenate([lm_target[keep], points[idx[ok]]])
            wts = np.concatenate([lm_share * w[keep], np.ones(int(ok.sum()))])
            sim = SimilarityTransform(*umeyama(src, dst, weights=wts))
        res = np.linalg.norm(sim.apply(lms.points(verts)) - lm_target, axis=1)[keep]
        record["landmark_rms_cm"].append(float(np.sqrt((res ** 2).mean())))
    record["shape"] = coeffs[: template.n_shape].tolist()
    record["exp"] = coeffs[template.n_shape:].tolist()
    return verts, sim, record


# ------------------------------------------------------------------ the pipeline
def sample_colours(points: np.ndarray, colours: np.ndarray, vertices: np.ndarray, k: int = 4) -> np.ndarray:
    """Colour of each vertex: inverse-distance mean of its ``k`` nearest points: ``[n, 3] float32``."""
    from scipy.spatial import cKDTree

    k = max(1, min(k, len(points)))
    dist, idx = cKDTree(points).query(vertices, k=k)
    dist, idx = dist.reshape(len(vertices), k), idx.reshape(len(vertices), k)
    wt = 1.0 / np.maximum(dist, 1e-6)
    return ((colours[idx] * wt[..., None]).sum(1) / wt.sum(1, keepdims=True)).astype(np.float32)


def observed_vertices(vertices: np.ndarray, points: np.ndarray, max_mm: float) -> np.ndarray:
    """``[n] bool``: the registered ``vertices [n, 3]`` with a sample point (``points [m, 3]``, cm)
    within ``max_mm``; the others were extrapolated by the registration."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(points).query(vertices)
    return dist * 10.0 < max_mm


def surface_distance_mm(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``[k]`` distance (mm) of ``points [k, 3]`` to a mesh: point-to-plane at the nearest vertex."""
    from scipy.spatial import cKDTree

    _, j = cKDTree(vertices).query(points)
    return 10.0 * np.abs(np.einsum("ij,ij->i", points - vertices[j], vertex_normals(vertices, triangles, dtype=np.float64)[j]))


def ground_truth_error(vertices: np.ndarray, gt_vertices: np.ndarray,
                       triangles: np.ndarray | None = None) -> tuple[float, float, np.ndarray]:
    """Registration error over the narrow face, mm: the distance of every registered vertex to
    its ground-truth correspondence (the same vertex of the true surface in the template
    topology). Returns (mean, 95th percentile, ``[NARROW_FACE_VERTICES]`` distances).

    With the template ``triangles``, the distance to the true *surface* instead (insensitive to
    sliding along it): point-to-plane at the nearest true vertex, which is exact on flat parts
    and cheap (an exact point-to-triangle query costs more than the registration)."""
    v = np.asarray(vertices, np.float64)[:NARROW_FACE_VERTICES]
    gt = np.asarray(gt_vertices, np.float64)
    if triangles is None:
        d = 10.0 * np.linalg.norm(v - gt[:NARROW_FACE_VERTICES], axis=1)
    else:
        d = surface_distance_mm(v, gt, triangles)
    return float(d.mean()), float(np.percentile(d, 95)), d


def _error_meta(vertices: np.ndarray, gt_vertices: np.ndarray, triangles: np.ndarray) -> dict:
    mean, p95, _ = ground_truth_error(vertices, gt_vertices, triangles)
    return {"surface_error_mean_mm": mean, "surface_error_p95_mm": p95}


def register_points(template: Template, points: np.ndarray, normals: np.ndarray | None, lm_target: np.ndarray,
                    lm_valid: np.ndarray, config: RegisterConfig, base_fit: bool,
                    triangles: np.ndarray | None = None,
                    landmark_set: LandmarkSet | None = None) -> tuple[np.ndarray, dict]:
    """Steps 2–4 of the module docstring for a sample given as points ``[m, 3]`` (and optional
    normals ``[m, 3]`` or triangles ``[f, 3]``) with its 3-D landmarks ``lm_target [k, 3]``
    (``lm_valid [k] bool``) of ``landmark_set`` (default: MediaPipe's 468).
    Returns (``[n, 3]`` registered vertices, record)."""
    lms = landmark_set or template.mediapipe
    t0 = time.perf_counter()
    if int(lm_valid.sum()) < config.min_landmarks:
        raise RegistrationError(f"only {int(lm_valid.sum())} landmarks could be placed in 3-D "
                                f"(at least {config.min_landmarks} needed)")
    record: dict = {"landmarks_valid": int(lm_valid.sum())}
    if base_fit:
        verts, sim, record["base_fit"] = fit_base_model(template, points, normals, lm_target, lm_valid, config, lms)
    else:
        verts = template.vertices
        sim, _ = robust_similarity(lms.points(verts), lm_target, lms.weight * lm_valid)
    start = sim.apply(verts)
    record["similarity_scale"] = float(sim.scale)
    # landmarks far from the aligned template (detection or lifting errors) would pull NICP astray
    res = np.linalg.norm(lms.points(start) - lm_target, axis=1)
    inlier = lm_valid & (res <= config.landmark_outlier * np.median(res[lm_valid]))
    record["landmarks_inlier"] = int(inlier.sum())
    t1 = time.perf_counter()
    use = inlier & (lms.weight > 0)
    nicp = config.nicp_config()
    result = nonrigid_icp(start, template.triangles, points, normals, nicp, target_landmarks=lm_target[use],
                          target_triangles=triangles, template_landmark_bary=(lms.corners[use], lms.bary[use]),
                          landmark_point_weights=lms.weight[use] / lms.weight[use].mean(),
                          prepared=template.nicp_prepared(nicp))
    record.update(nicp_residuals_cm=list(result.stage_residuals), nicp_valid=list(result.stage_valid),
                  seconds_align=t1 - t0, seconds_nicp=time.perf_counter() - t1)
    return result.vertices, record


def add_detail(template: Template, registered: np.ndarray, points: np.ndarray, normals: np.ndarray,
               config: RegisterConfig) -> tuple[DetailResult | None, dict]:
    """Step 5: up-sample ``registered [n, 3]`` in UV and move it onto the scan (``points [k, 3]``,
    unit ``normals [k, 3]``). Returns the result (``None`` when ``uv_size`` is 0) and a record
    with the scan's distance to the registration before and after (over the scan points within
    two grid spacings of a matched dense vertex)."""
    if not config.uv_size:
        return None, {}
    from scipy.spatial import cKDTree

    t0 = time.perf_counter()
    grid = template.uv_grid(config.uv_size)
    detail = refine_detail(grid, registered, points, normals, config.detail_config())
    base = grid.upsample(registered)
    dist, j = cKDTree(detail.vertices).query(points)
    near = points[detail.matched[j] & (dist < 2.0 * grid.spacing(base))]  # the scan where the dense mesh is
    record = {"uv_size": config.uv_size, "detail_vertices": grid.n_vertices,
              "detail_matched": float(detail.matched.mean()),
              "scan_distance_mm": float(surface_distance_mm(near, base, grid.triangles).mean()) if len(near) else np.nan,
              "scan_distance_detail_mm": (float(surface_distance_mm(near, detail.vertices, grid.triangles).mean())
                                          if len(near) else np.nan),
              "seconds_detail": time.perf_counter() - t0}
    return detail, record


def displacement_map(template: Template, detail: DetailResult | None, size: int) -> np.ndarray:
    """``[R, R] float16`` the displacement map of ``detail`` (``[0, 0]`` without one)."""
    if detail is None:
        return np.zeros((0, 0), np.float16)
    return template.uv_grid(size).to_map(detail.displacement_mm).astype(np.float16)


def register_capture(capture: CoarseCapture, template: Template, config: RegisterConfig) -> Registration:
    """Register the template to a coarse capture's fused cloud."""
    t0 = time.perf_counter()
    lm, valid = capture_landmarks(capture, template, config)
    t1 = time.perf_counter()
    verts, record = register_points(template, capture.points.astype(np.float64), capture.normals.astype(np.float64),
                                    lm, valid, config, config.base_fit_coarse)
    record["seconds_landmarks"] = t1 - t0
    mean, p95, _ = ground_truth_error(verts, capture.gt_vertices)
    record.update(_error_meta(verts, capture.gt_vertices, template.triangles))
    return Registration(name=capture.name, source_kind="coarse", vertices=verts.astype(np.float32),
                        colours=sample_colours(capture.points, capture.colours, verts, config.colour_neighbours),
                        landmarks=lm.astype(np.float32), identity=capture.name, error_mean=mean, error_p95=p95,
                        meta={**record, "config": asdict(config)},
                        observed=observed_vertices(verts, capture.points, config.observed_mm))


def texture_colours(uv: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """Per-vertex colours ``[m, 3] float32`` in [0, 1] sampled (bilinear) from ``texture [T, T, 3]
    uint8`` at ``uv [m, 2]`` (v up, row 0 = top)."""
    import cv2

    h, w = texture.shape[:2]
    x = (uv[:, 0] * w - 0.5).astype(np.float32).reshape(1, -1)
    y = ((1.0 - uv[:, 1]) * h - 0.5).astype(np.float32).reshape(1, -1)
    out = cv2.remap(texture, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return (out.reshape(-1, 3).astype(np.float32) / 255.0)


def register_scan(scan: DetailedScan, template: Template, config: RegisterConfig) -> Registration:
    """Register the template to a detailed scan (base-model fit first, then NICP)."""
    t0 = time.perf_counter()
    colours = texture_colours(scan.uv, scan.texture)
    lm, valid = mesh_landmarks(scan.vertices, scan.triangles.astype(np.int64), colours, template, scan.name,
                               config.render_size, refine=config.refine_landmarks)
    t1 = time.perf_counter()
    v = scan.vertices.astype(np.float64)
    normals = vertex_normals(v, scan.triangles, dtype=np.float64)
    verts, record = register_points(template, v, normals, lm, valid, config, config.base_fit_detailed,
                                    triangles=scan.triangles)
    record["seconds_landmarks"] = t1 - t0
    detail, detail_record = add_detail(template, verts, v, normals, config)
    record.update(detail_record)
    mean, p95, _ = ground_truth_error(verts, scan.gt_vertices)
    record.update(_error_meta(verts, scan.gt_vertices, template.triangles))
    return Registration(name=scan.name, source_kind="detailed", vertices=verts.astype(np.float32),
                        colours=sample_colours(v, colours, verts, config.colour_neighbours),
                        landmarks=lm.astype(np.float32), identity=scan.identity, expression=int(scan.expression),
                        split=scan.split, error_mean=mean, error_p95=p95, meta={**record, "config": asdict(config)},
                        displacement=displacement_map(template, detail, config.uv_size),
                        observed=observed_vertices(verts, v, config.observed_mm))


# ------------------------------------------------------------------ user scans
MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")


def read_landmark_file(path) -> np.ndarray:
    """3-D landmarks from a ``.json`` (a list of ``[x, y, z]``) or a text file (one ``x y z`` per
    line): ``[k, 3] float64`` with k = 468 (MediaPipe order) or 68 (Multi-PIE order)."""
    import json

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        pts = np.asarray(json.loads(text) if path.suffix.lower() == ".json" else
                         [line.split() for line in text.splitlines() if line.strip() and not line.startswith("#")],
                         np.float64)
    except (OSError, ValueError, TypeError) as exc:
        raise RegistrationError(f"cannot read landmarks from {path}: {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) not in (468, 68) or not np.isfinite(pts).all():
        raise RegistrationError(f"{path}: expected 468 (MediaPipe) or 68 (Multi-PIE) finite x y z rows, "
                                f"got shape {pts.shape}")
    return pts


def read_scan(path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A user's scan through trimesh: (vertices ``[m, 3]``, triangles ``[f, 3]`` or None for a
    point cloud, colours ``[m, 3]`` in [0, 1] or None)."""
    import trimesh

    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many types for bad files
        raise RegistrationError(f"cannot read {path} as a mesh or point cloud: {exc}") from None
    if isinstance(geom, trimesh.Scene):
        geoms = list(geom.geometry.values())
        if len(geoms) != 1:
            raise RegistrationError(f"{path} holds {len(geoms)} objects; give a file with one mesh or cloud")
        geom = geoms[0]
    vertices = np.asarray(geom.vertices, np.float64)
    if vertices.ndim != 2 or len(vertices) < 100 or not np.isfinite(vertices).all():
        raise RegistrationError(f"{path}: need at least 100 finite vertices, got {len(vertices)}")
    triangles = np.asarray(geom.faces, np.int64) if isinstance(geom, trimesh.Trimesh) and len(geom.faces) else None
    colours = None
    visual = getattr(geom, "visual", None)
    if isinstance(geom, trimesh.PointCloud):
        raw = getattr(geom, "colors", None)
    elif visual is not None and getattr(visual, "kind", None) == "vertex":
        raw = visual.vertex_colors
    elif visual is not None and getattr(visual, "kind", None) == "texture":
        try:
            raw = visual.to_color().vertex_colors
        except Exception:  # noqa: BLE001 - a texture trimesh cannot sample: treat as uncoloured
            raw = None
    else:
        raw = None
    raw = None if raw is None else np.asarray(raw)
    if raw is not None and raw.ndim == 2 and raw.shape[0] == len(vertices) and raw.shape[1] >= 3:
        colours = raw[:, :3].astype(np.float64) / 255.0
    return vertices, triangles, colours


def register_user_scan(path, template: Template, config: RegisterConfig,
                       landmarks: np.ndarray | None = None) -> Registration:
    """Register the template to a user's scan (PLY/OBJ/OFF/STL mesh or PLY point cloud).

    Landmarks: given (``[468, 3]`` MediaPipe or ``[68, 3]`` Multi-PIE order, in the scan's frame),
    or detected on a frontal rendering, which needs a coloured mesh whose face looks along +z
    with y up.
    """
    name = Path(path).stem
    vertices, triangles, colours = read_scan(path)
    lm_set = template.mediapipe
    if landmarks is not None:
        lm = np.asarray(landmarks, np.float64)
        valid = np.ones(len(lm), bool)
        if len(lm) == 68:
            if template.multipie is None:
                raise RegistrationError(f"{NoLandmarks68Error.of(template.bundle.root)}: give the scan's 468 "
                                        "MediaPipe landmarks instead of 68")
            lm_set = template.multipie
    elif triangles is None or colours is None:
        what = "a point cloud" if triangles is None else "a mesh without colours"
        raise RegistrationError(f"{path} is {what}: landmarks cannot be detected on it; give them with --landmarks")
    else:
        lm, valid = mesh_landmarks(vertices, triangles, colours, template, name, config.render_size,
                                   refine=config.refine_landmarks)
    normals = vertex_normals(vertices, triangles, dtype=np.float64) if triangles is not None else None
    verts, record = register_points(template, vertices, normals, lm, valid, config, config.base_fit_user,
                                    triangles=triangles,
                                    landmark_set=lm_set)
    detail = None
    if normals is not None:  # a point cloud has no normals to move the dense mesh along
        detail, detail_record = add_detail(template, verts, vertices, normals, config)
        record.update(detail_record)
    return Registration(name=name, source_kind="user", vertices=verts.astype(np.float32),
                        colours=(sample_colours(vertices, colours, verts, config.colour_neighbours) if colours is not None
                                else np.zeros_like(verts, np.float32)),
                        landmarks=lm.astype(np.float32), identity=name, meta={**record, "source": str(path),
                                                                               "config": asdict(config)},
                        displacement=displacement_map(template, detail, config.uv_size),
                        observed=observed_vertices(verts, vertices, config.observed_mm))


#: the displacement PNG: uint16, DISPLACEMENT_ZERO means 0, one step is DISPLACEMENT_STEP_MM.
DISPLACEMENT_ZERO, DISPLACEMENT_STEP_MM = 32768, 0.001


def write_detail_files(folder: Path, reg: Registration, template: Template, source: str) -> None:
    """``folder/NAME_detail.obj`` (the up-sampled, displaced registration with its UV-grid
    texture coordinates) and ``folder/NAME_displacement.png`` (16-bit grey in the template's UV
    layout: DISPLACEMENT_ZERO + mm / DISPLACEMENT_STEP_MM; mid-grey where there is none)."""
    import cv2

    from fv_runtime.atomic import write_bytes_atomic, write_text_atomic
    from fv_runtime.meshio import obj_text

    grid = template.uv_grid(reg.displacement.shape[0])
    dense = grid.displace(reg.vertices, reg.displacement)
    uv = grid.uv()
    write_text_atomic(folder / f"{reg.name}_detail.obj",
                      obj_text(dense, grid.triangles, uv=uv, tri_uv=grid.triangles,
                               header=f"fv registration of {source}, up-sampled in UV with its detail"))
    d = np.nan_to_num(reg.displacement.astype(np.float64))
    png = np.clip(np.round(DISPLACEMENT_ZERO + d / DISPLACEMENT_STEP_MM), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", png)
    if not ok:
        raise RegistrationError("could not PNG-encode the displacement map")
    write_bytes_atomic(folder / f"{reg.name}_displacement.png", buf.tobytes())


def register_scan_files(paths, out_dir, config: RegisterConfig, bundle=None, landmark_files=None) -> dict:
    """Register the template to each of the user's scan files; write the registrations as a
    "registered" dataset in ``out_dir`` and each as ``out_dir/meshes/NAME.obj`` (template
    topology, vertex colours), with its detail files (:func:`write_detail_files`) when the scan is a
    mesh. A scan that fails is reported and skipped; nothing half-written is left. Returns the summary of :func:`register_dataset` (no ground truth: errors NaN)."""
    import json

    from fv_runtime.atomic import write_text_atomic
    from fv_runtime.meshio import obj_text

    from ..synth.hybrid_dataset import DatasetWriter

    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.is_file():
            raise RegistrationError(f"{p}: no such file")
        if p.suffix.lower() not in MESH_SUFFIXES:
            raise RegistrationError(f"{p}: not a scan file (expected {', '.join(MESH_SUFFIXES)})")
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        raise RegistrationError("two scans share a file name; their outputs would collide")
    if landmark_files is not None and len(landmark_files) != len(paths):
        raise RegistrationError(f"--landmarks: give one file per scan ({len(paths)}), got {len(landmark_files)}")
    landmarks = [read_landmark_file(f) for f in landmark_files] if landmark_files else [None] * len(paths)
    template = Template(bundle)
    writer = DatasetWriter(out_dir, "registered", {"source": "user scans",
                                                   "template_sha256": template_sha256(template.bundle),
                                                   "register": asdict(config)})
    (Path(out_dir) / "meshes").mkdir(exist_ok=True)
    failures = {}
    for path, lm in zip(paths, landmarks):
        try:
            reg = register_user_scan(path, template, config, lm)
        except RegistrationError as exc:
            failures[str(path)] = str(exc)
            log.error("register %s: %s", path, exc)
            continue
        write_text_atomic(Path(out_dir) / "meshes" / f"{reg.name}.obj",
                          obj_text(reg.vertices, template.triangles, colours=reg.colours,
                                   header=f"fv registration of {path.name} (template topology)"))
        if reg.displacement.size:
            write_detail_files(Path(out_dir) / "meshes", reg, template, path.name)
        writer.write(reg)
        log.info("registered %s: %d landmarks, NICP residual %.3f mm", path, reg.meta["landmarks_valid"],
                 10 * reg.meta["nicp_residuals_cm"][-1])
    summary = summarize_registrations(out_dir)
    summary["failures"] = failures
    write_text_atomic(Path(out_dir) / "summary.json", json.dumps(summary, indent=1) + "\n")
    return summary


# ------------------------------------------------------------------ datasets
_WORKER: dict = {}


def _worker_init(bundle_root, config) -> None:
    import os

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    _WORKER["template"] = Template(bundle_root)
    _WORKER["config"] = config


def _register_one(args) -> tuple[str, Registration | None, str | None]:
    kind, path = args
    from ..synth.hybrid_dataset import load_sample

    sample = load_sample(path, kind)
    try:
        fn = register_capture if kind == "coarse" else register_scan
        return sample.name, fn(sample, _WORKER["template"], _WORKER["config"]), None
    except RegistrationError as exc:
        return sample.name, None, str(exc)


def register_dataset(in_dir, out_dir, config: RegisterConfig, bundle=None, workers: int = 1,
                     limit: int | None = None) -> dict:
    """Register every sample of a coarse or detailed dataset folder into a "registered" dataset
    folder (resumable: samples already registered are skipped; the settings and what
    registration reads from the bundle, :func:`template_sha256`, must match).

    Returns the summary also written to ``out_dir/summary.json``: counts, failures (name ->
    reason), and the error statistics against the ground truth (mm over the narrow face: the
    mean over samples of each sample's mean, and the 95th percentile over all vertices of all
    samples), per split for detailed data.
    """
    import json
    import multiprocessing as mp

    from fv_runtime.atomic import write_text_atomic

    from ..synth.hybrid_dataset import DatasetWriter, _duration, open_dataset

    src = open_dataset(in_dir)
    if src.kind not in ("coarse", "detailed"):
        raise RegistrationError(f"{in_dir} holds a {src.kind} dataset; register coarse or detailed data")
    bundle_obj = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
    writer = DatasetWriter(out_dir, "registered", {"source": str(Path(in_dir).resolve()), "source_kind": src.kind,
                                                   "template_sha256": template_sha256(bundle_obj),
                                                   "register": asdict(config)})
    names = src.names()[:limit] if limit else src.names()
    todo = [n for n in names if not writer.has(n)]
    log.info("register %s: %d samples, %d to do, %d worker(s)", src.kind, len(names), len(todo), workers)
    failures_path = Path(out_dir) / "failures.json"
    failures = json.loads(failures_path.read_text()) if failures_path.exists() else {}
    jobs = [(src.kind, src.sample_path(n)) for n in todo if n not in failures]
    t0 = last = time.monotonic()
    done = 0
    if workers > 1:
        pool = mp.get_context("fork").Pool(workers, _worker_init, (bundle_obj.root, config))
        results = pool.imap(_register_one, jobs)
    else:
        _worker_init(bundle_obj.root, config)
        pool, results = None, map(_register_one, jobs)
    try:
        for name, reg, err in results:
            done += 1
            if reg is None:
                failures[name] = err
                write_text_atomic(failures_path, json.dumps(failures, indent=1) + "\n")
                log.warning("register %s: %s", name, err)
            else:
                writer.write(reg)
            now = time.monotonic()
            if now - last >= 10 or done == len(jobs):
                rate = done / max(now - t0, 1e-9)
                log.info("register: %d/%d (%.2f/s, %s left)", done, len(jobs), rate, _duration((len(jobs) - done) / rate))
                last = now
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    summary = summarize_registrations(out_dir)
    summary["failures"] = failures
    write_text_atomic(Path(out_dir) / "summary.json", json.dumps(summary, indent=1) + "\n")
    return summary


def summarize_registrations(reg_dir) -> dict:
    """Error statistics of a registered dataset (see :func:`register_dataset`)."""
    from ..synth.hybrid_dataset import open_dataset

    reg = open_dataset(reg_dir, "registered")
    groups: dict[str, list] = {}
    for r in reg:
        groups.setdefault(r.split, []).append((r.error_mean, r.error_p95, r.meta.get("seconds_nicp", 0.0),
                                               r.meta.get("surface_error_mean_mm", np.nan),
                                               r.meta.get("surface_error_p95_mm", np.nan),
                                               r.meta.get("scan_distance_mm", np.nan),
                                               r.meta.get("scan_distance_detail_mm", np.nan)))
    out = {"samples": sum(len(g) for g in groups.values()), "splits": {}}
    for split, rows in sorted(groups.items()):
        a = np.asarray(rows, np.float64)
        out["splits"][split] = {"n": len(a), "error_mean_mm": float(np.nanmean(a[:, 0])),
                                "error_p95_mm_median": float(np.nanmedian(a[:, 1])),
                                "error_p95_mm_max": float(np.nanmax(a[:, 1])),
                                "surface_error_mean_mm": float(np.nanmean(a[:, 3])),
                                "surface_error_p95_mm_median": float(np.nanmedian(a[:, 4])),
                                "seconds_nicp_mean": float(a[:, 2].mean())}
        if np.isfinite(a[:, 5]).any():  # step 5 ran: how far the scan is from the registration, before and after
            out["splits"][split].update(scan_distance_mm=float(np.nanmean(a[:, 5])),
                                        scan_distance_detail_mm=float(np.nanmean(a[:, 6])))
    return out
