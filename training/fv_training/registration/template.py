"""The registration's settings (:class:`RegisterConfig`) and what it takes from a bundle: the
template mesh, its landmark sets and the detection graphs (:class:`Template`)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from fv_runtime.bundle import Bundle, load_bundle
from fv_runtime.contract import Names
from fv_runtime.detect import NoFaceError, find_faces
from fv_runtime.refine import refine_landmarks

from ..synth.identity_variation import NARROW_FACE_VERTICES
from .nonrigid_icp import NICPConfig, prepare_template
from .uv_upsampling import DetailConfig, UVGrid, build_uv_grid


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
