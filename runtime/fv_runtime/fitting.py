"""Fitting the base model to one photo (paper §4.3, first phase), driven by the bundle's
exported gradient graphs (docs/design.md §4, §5); Adam runs in numpy.

Steps for each face found by :mod:`fv_runtime.detect`:

1. a square crop around the landmarks the fit matches (the refiner's, else MediaPipe's) is
   resampled to ``render_size`` pixels (:mod:`fv_runtime.crop`); the fit works in that crop's
   pixels (the camera is the photo's pinhole, scaled and shifted);
2. the pose starts from ``cv2.solvePnP`` between the landmark embedding on the mean face and
   the landmarks (:func:`frontal_pose` where solvePnP fails);
3. stage ``fit_landmarks``: pose only for ``rigid_iterations`` steps, then shape, expression
   and pose, on the 2-D landmarks and their relative depth (MediaPipe's z);
4. stage ``fit_photo``: every step rasterizes the current mesh (triangle ids, outside the
   graph), keeps the covered pixels inside the face outline and samples up to ``max_pixels``
   of them; the graph shades them (albedo x SH light) and returns the photometric + landmark +
   regularisation loss and its gradients.

Each stage returns the best parameters it evaluated, and stops early (with the reason in its
report) when the loss or a gradient is not finite, when the loss stays above
``divergence_factor`` times its first value, or when too few face pixels are covered.

Pixel coordinates here and in :class:`~fv_runtime.fit_result.FitResult` are continuous: the
image's top-left corner is (0, 0) and pixel (row i, column j) has its centre at (j + 0.5, i + 0.5)
(the rasterizer's convention; OpenCV's pixel indices are these minus 0.5).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .adam import Adam
from .arkit import fit_weights
from .bundle import Bundle, load_bundle
from .camera import matrix_to_euler, model_to_screen
from .contract import BundleError, Names
from .crop import WorkCrop, crop_box, make_crop
from .detect import FACE_OVAL, LEFT_EYE_OUTER, RIGHT_EYE_OUTER, FaceLandmarks, find_faces
from .eyes import eye_model_of
from .fit_config import FitConfig
from .fit_result import FitResult, StageReport
from .gaze import fit_gaze, with_eye_look
from .image_io import LoadedImage, load_image
from .iris import available as iris_available
from .model import FaceModel
from .raster import rasterize
from .refine import refine_landmarks
from .sh import ambient_light

log = logging.getLogger(__name__)

MIN_PIXELS = 50
DIVERGED_STEPS = 3  # steps in a row above the divergence threshold (Adam's first steps may overshoot)
FIT_GRAPHS = (Names.FIT_LANDMARKS, Names.FIT_PHOTO)
DETECTION_GRAPHS = (Names.FACE_DETECTOR, Names.FACE_LANDMARKS)

Progress = Callable[[str, int, int, float], None]
#: ``backend(graph_name, feeds) -> outputs``: runs one gradient-graph step; outputs in the
#: manifest's order (loss, gradients, auxiliary outputs).
Backend = Callable[[str, dict[str, np.ndarray]], list[np.ndarray]]


class OnnxBackend:
    """The gradient graphs of a bundle, run by onnxruntime (the runtime's only backend; the
    torch reference fitter of ``fv_training`` swaps in autograd)."""

    def __init__(self, bundle: Bundle):
        self.bundle = bundle

    def __call__(self, name: str, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.bundle.session(name).run(None, feeds)


def frontal_pose(points_3d: np.ndarray, points_2d: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """``[6]`` an unrotated pose that puts the model points ``[k, 3]`` where the pixels ``[k, 2]``
    (continuous convention) are, for the camera ``(f, cx, cy)``: the distance makes their RMS
    spread (x, y) match the pixels' (weak perspective), the translation puts their centroid on
    the pixels' centroid, wherever the principal point is."""
    p3, p2 = np.asarray(points_3d, np.float64), np.asarray(points_2d, np.float64)
    f, cx, cy = (float(c) for c in camera)
    c3, c2 = p3.mean(0), p2.mean(0)
    spread_3d = np.sqrt(((p3[:, :2] - c3[:2]) ** 2).sum(1).mean())
    spread_2d = np.sqrt(((p2 - c2) ** 2).sum(1).mean())
    depth = f * spread_3d / max(spread_2d, 1e-9)
    t = np.array([(c2[0] - cx) * depth / f - c3[0], -(c2[1] - cy) * depth / f - c3[1], -depth - c3[2]])
    return np.concatenate([np.zeros(3), t]).astype(np.float32)


def initial_pose(points_3d: np.ndarray, points_2d: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """``[6]`` pose from ``cv2.solvePnP`` (model points ``[k, 3]``, pixels ``[k, 2]`` in the
    continuous convention, camera ``(f, cx, cy)``); our camera frame is OpenCV's with y and z
    flipped. Falls back to :func:`frontal_pose` (with a warning) when solvePnP fails or puts the
    face behind the camera."""
    f, cx, cy = (float(c) for c in camera)
    k = np.array([[f, 0, cx - 0.5], [0, f, cy - 0.5], [0, 0, 1]])  # OpenCV: pixel centres at integers
    obj, img = points_3d.astype(np.float64), (np.asarray(points_2d, np.float64) - 0.5)
    ok, rvec, tvec = cv2.solvePnP(obj, img, k, None, flags=cv2.SOLVEPNP_EPNP)
    if ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, k, None, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or tvec is None or not np.isfinite(tvec).all() or tvec[2, 0] <= 0:
        log.warning("solvePnP failed; starting from a frontal pose")
        return frontal_pose(points_3d, points_2d, camera)
    flip = np.diag([1.0, -1.0, -1.0])
    r = flip @ cv2.Rodrigues(rvec)[0]
    return np.concatenate([matrix_to_euler(r), (flip @ tvec).ravel()]).astype(np.float32)


class StageStop(Exception):
    """Raised by a stage's step function to end the stage; the message is the reason its report
    gives (for example too few covered pixels)."""


def covered_pixels(tri_id: np.ndarray, face_mask: np.ndarray, max_pixels: int, rng: np.random.Generator,
                   what: str = "the mesh") -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the pixels that a rasterized mesh (``tri_id [H, W]``, -1 where empty)
    covers inside ``face_mask [H, W]``; at most ``max_pixels`` of them, drawn without
    replacement, in raster order. Raises :class:`StageStop` for fewer than :data:`MIN_PIXELS`."""
    ii, jj = np.nonzero((tri_id >= 0) & face_mask)
    if len(ii) < MIN_PIXELS:
        raise StageStop(f"{what} covers only {len(ii)} pixels inside the face outline (fewer than {MIN_PIXELS})")
    if len(ii) > max_pixels:
        pick = np.sort(rng.choice(len(ii), max_pixels, replace=False))
        ii, jj = ii[pick], jj[pick]
    return ii, jj


def run_stage(name: str, step: Callable[[dict[str, np.ndarray], int], tuple[float, dict, tuple]],
              params: dict[str, np.ndarray], lr: dict[str, object], iterations: int, divergence: float,
              frozen: Callable[[int], tuple[str, ...]] = lambda it: (),
              progress: Progress | None = None) -> tuple[StageReport, tuple]:
    """Adam over ``params`` with ``step(params, it) -> (loss, grads, aux)``.

    Each of the ``iterations`` steps evaluates the current parameters, then (but for the last)
    moves them. The stage ends early when ``step`` raises :class:`StageStop`, when the loss or a
    gradient is not finite, or when the loss stays above ``divergence`` times the larger of the
    first and the best loss for :data:`DIVERGED_STEPS` steps in a row.

    Returns the report and the ``aux`` outputs of the best evaluated step; ``params`` (updated in
    place) end as that step's parameters, and the report's ``loss_end`` is its loss. Parameters
    named by ``frozen(it)`` get zero gradients at step ``it``."""
    adam = Adam(params, lr)
    t0 = time.perf_counter()
    history, best, best_step, best_params, aux_best, stopped, above = [], np.inf, -1, None, (), "", 0
    for it in range(iterations):
        try:
            loss, grads, aux = step(params, it)
        except StageStop as stop:
            stopped = f"{stop} at step {it}"
            break
        finite = np.isfinite(loss) and all(np.isfinite(g).all() for g in grads.values())
        above = above + 1 if finite and history and loss > divergence * max(best, history[0]) else 0
        if not finite or above >= DIVERGED_STEPS:
            stopped = (f"non-finite loss or gradient at step {it}" if not finite
                       else f"diverged at step {it} (loss {loss:.4g}, first {history[0]:.4g})")
            break
        history.append(float(loss))
        if loss < best:
            best, best_step, aux_best = float(loss), it, aux
            best_params = {k: v.copy() for k, v in params.items()}
        if progress:
            progress(name, it + 1, iterations, float(loss))
        if it + 1 < iterations:  # the last step's update would never be evaluated
            for k in frozen(it):
                grads[k] = np.zeros_like(grads[k])
            adam.step(grads)
    if stopped:
        log.warning("%s: %s; keeping the best parameters", name, stopped)
    if best_params is not None:
        for k, v in best_params.items():
            params[k][...] = v
    report = StageReport(name=name, iterations=len(history), loss_start=history[0] if history else float("nan"),
                         loss_end=best if history else float("nan"), seconds=time.perf_counter() - t0,
                         history=tuple(history), stopped=stopped, best_step=best_step)
    return report, aux_best


@dataclass(frozen=True)
class PhotoView:
    """One face of one photo, prepared for fitting (:meth:`Fitter.prepare_view`).

    Attributes:
        image: the photo; face: its detected (and refined) landmarks.
        crop: the square :class:`~fv_runtime.crop.WorkCrop` the fit works in.
        camera_image: ``[3] float32`` ``(f, cx, cy)`` of the photo; camera: ``[3]`` the crop's.
        target: ``[468, 2] float32`` the landmarks the fit matches, crop pixels (continuous).
        depth: ``[468] float32`` their relative depth in crop pixels (the embedding's offset removed).
        face_mask: ``[R, R] bool`` crop pixels inside the detected face outline and the photo.
        timings: seconds by step, filled in as the fit goes.
    """

    image: LoadedImage
    face: FaceLandmarks
    crop: WorkCrop
    camera_image: np.ndarray
    camera: np.ndarray
    target: np.ndarray
    depth: np.ndarray
    face_mask: np.ndarray
    timings: dict = field(default_factory=dict)


class Fitter:
    """Fits a bundle's base model to photos; holds the sessions so that many images share them.

    Args:
        bundle: a :class:`~fv_runtime.bundle.Bundle`, a bundle directory, or ``None`` for the
            embedded default.
        config: a :class:`~fv_runtime.fit_config.FitConfig` (defaults when ``None``).
        backend: what runs the gradient graphs (default :class:`OnnxBackend`).
        detail_engine: what runs the detail generators' graphs (default the bundle's sessions;
            see :class:`~fv_runtime.detail_model.DetailModel`).

    Raises:
        BundleError: the bundle has no fitting graphs or landmark embedding.
    """

    def __init__(self, bundle: Bundle | Path | str | None = None, config: FitConfig | None = None,
                 backend: Backend | None = None, detail_engine: Backend | None = None):
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        self.backend = backend or OnnxBackend(self.bundle)
        self.detail_engine = detail_engine
        self.config = config or FitConfig()
        m = self.bundle.manifest
        missing = [g for g in FIT_GRAPHS if g not in m.graphs] + [
            a for a in (Names.LM_VERTICES, Names.LM_BARY, Names.LM_WEIGHT) if a not in m.arrays]
        if missing:
            raise BundleError(f"bundle {self.bundle.root} cannot fit photos: it lacks {', '.join(missing)} "
                              f"(export it with a landmark embedding, contract 1.1)")
        self.model = FaceModel(self.bundle)
        a = self.bundle.array
        self.lm_vertices, self.lm_bary, self.lm_weight = a(Names.LM_VERTICES), a(Names.LM_BARY), a(Names.LM_WEIGHT)
        self.lm_depth_offset = (a(Names.LM_DEPTH_OFFSET) if Names.LM_DEPTH_OFFSET in m.arrays
                                else np.zeros(len(self.lm_weight), np.float32))
        self.focal_factor = self.config.focal_factor or float(m.model.get("camera", {}).get("focal_factor", 2.0))

    # ------------------------------------------------------------------ public
    def find_faces(self, image: LoadedImage | str | Path | np.ndarray, all_faces: bool = False) -> list[FaceLandmarks]:
        """Detect the faces of ``image`` (a path, an ``[H, W, C]`` array or a
        :class:`~fv_runtime.image_io.LoadedImage`) and their landmarks, refined when
        :attr:`refines_landmarks` (raises :class:`~fv_runtime.detect.NoFaceError`)."""
        image = load_image(image)
        missing = [g for g in DETECTION_GRAPHS if g not in self.bundle.manifest.graphs]
        if missing:
            raise BundleError(f"bundle {self.bundle.root} has no face detection graphs ({', '.join(missing)})")
        faces = find_faces(image.rgb, self.bundle.session(Names.FACE_DETECTOR),
                           self.bundle.session(Names.FACE_LANDMARKS), all_faces, image_name=image.name)
        if self.refines_landmarks:
            session = self.bundle.session(Names.LANDMARK_REFINER)
            faces = [refine_landmarks(image.rgb, face, session) for face in faces]
        return faces

    @property
    def refines_landmarks(self) -> bool:
        """Whether :meth:`find_faces` runs the bundle's landmark refiner (the config asks for it
        and the bundle has one)."""
        return self.config.refine_landmarks and Names.LANDMARK_REFINER in self.bundle.manifest.graphs

    def resolved_config(self) -> dict:
        """The options a fit runs with, as ``FitResult.config`` (and ``params.json``) record them:
        the config, with ``refine_landmarks`` true only where the bundle has a refiner."""
        return {**self.config.to_dict(), "refine_landmarks": self.refines_landmarks}

    def fit_image(self, image: LoadedImage | str | Path | np.ndarray, all_faces: bool = False,
                  progress: Progress | None = None) -> list[FitResult]:
        """Detect and fit every face (or the best one) of ``image``; best detection first.

        Args:
            image: a file path, an ``[H, W, C]`` RGB(A) or grayscale array (see
                :func:`~fv_runtime.image_io.as_rgb_image`) or a
                :class:`~fv_runtime.image_io.LoadedImage`.
            all_faces: fit every face found instead of the best one.
            progress: ``progress(stage, step, steps, loss)`` after each step.

        Raises:
            ImageError, NoFaceError, BundleError: unusable image, no face, no detection graphs.
        """
        image = load_image(image)
        t0 = time.perf_counter()
        faces = self.find_faces(image, all_faces)
        detect_s = time.perf_counter() - t0
        return [self.fit_face(image, face, progress, {"detect": detect_s}) for face in faces]

    def camera(self, width: int, height: int) -> np.ndarray:
        """``[3]`` the photo's pinhole ``(f, cx, cy)``: principal point at the centre."""
        return np.array([self.focal_factor * max(width, height), width / 2, height / 2], np.float32)

    def fit_face(self, image: LoadedImage | str | Path | np.ndarray, face: FaceLandmarks,
                 progress: Progress | None = None, timings: dict[str, float] | None = None) -> FitResult:
        """Fit one face of ``image`` (as for :meth:`fit_image`) to ``face.target``, the
        landmarks :meth:`find_faces` gives (OpenCV pixel indices, z the relative depth)."""
        view = self.prepare_view(image, face, timings)
        if self._detail_fitter() is not None:  # phases 2-3's graphs load while phase 1 runs
            self.bundle.preload(self._detail.graphs(self.config.stages))
        params, stages = self.fit_base(view, progress)
        return self.finish_fit(view, params, stages, progress)

    def prepare_view(self, image: LoadedImage | str | Path | np.ndarray, face: FaceLandmarks,
                     timings: dict[str, float] | None = None) -> PhotoView:
        """The :class:`PhotoView` of one face of ``image``: its crop, cameras and targets
        (``timings`` are carried into the view, ``crop`` added)."""
        image = load_image(image)
        timings = dict(timings or {})
        h, w = image.rgb.shape[:2]
        t0 = time.perf_counter()
        crop = make_crop(image.rgb, face.target[:, :2].astype(np.float64) + 0.5, self.config.render_size)
        target, depth, cam = self.landmark_targets(face, w, h, crop)
        view = PhotoView(image=image, face=face, crop=crop, camera_image=self.camera(w, h), camera=cam,
                         target=target, depth=depth, face_mask=self._photo_mask(crop, target), timings=timings)
        timings["crop"] = time.perf_counter() - t0
        return view

    def landmark_targets(self, face: FaceLandmarks, width: int, height: int, crop: WorkCrop | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the landmark term of a ``width x height`` photo's ``face`` needs, in the fit's crop
        (``crop``; ``None``: its geometry from the landmarks, as :func:`~fv_runtime.crop.make_crop`
        places it, without resampling the photo: a video frame's landmark-only fit):
        ``(target [468, 2] float32`` crop pixels (continuous), ``depth [468] float32`` crop pixels,
        ``camera [3] float32`` the crop's ``(f, cx, cy)``)."""
        points = face.target
        given = points[:, :2].astype(np.float64) + 0.5  # OpenCV indices -> continuous
        if crop is None:
            x0, y0, side = crop_box(given)
            crop = WorkCrop(x0, y0, side, self.config.render_size / side, None, None)
        target = crop.image_to_crop(given).astype(np.float32)
        iod = float(np.linalg.norm(given[RIGHT_EYE_OUTER] - given[LEFT_EYE_OUTER]))
        # MediaPipe's z without its per-landmark bias (learnt with the embedding), in crop pixels
        depth = ((points[:, 2] - self.lm_depth_offset * iod) * crop.scale).astype(np.float32)
        return target, depth, crop.camera(self.camera(width, height))

    def fit_base(self, view: PhotoView, progress: Progress | None = None,
                 identity: dict[str, np.ndarray] | None = None) -> tuple[dict[str, np.ndarray], list]:
        """Phase 1 on one view: the landmark stage, then the photometric stage (where the config
        has steps). Returns the parameters (``shape``, ``exp``, ``pose``, ``tex``, ``light``;
        float32) and the stages' reports (their seconds also go to ``view.timings``).

        ``identity``: ``shape [n_shape]`` and ``tex [n_tex]`` held at these values (the joint
        stage's refit of each photo's expression, pose and light, :mod:`fv_runtime.multi_view`)."""
        d = self.model.dims
        held = () if identity is None else ("shape", "tex")
        params = {"shape": np.zeros(d["shape"], np.float32) if identity is None else identity["shape"].copy(),
                  "exp": np.zeros(d["exp"], np.float32), "pose": self._initial_pose(view.target, view.camera)}
        stages = []
        report, _ = self._landmark_stage(params, view.target, view.depth, view.camera, progress, held)
        stages.append(report)
        view.timings[report.name] = report.seconds
        params["tex"] = np.zeros(d["tex"], np.float32) if identity is None else identity["tex"].copy()
        params["light"] = ambient_light(1.0)
        if self.config.photo_iterations:
            report, _ = self._photo_stage(params, view.crop, view.target, view.depth, view.camera, progress, held)
            stages.append(report)
            view.timings[report.name] = report.seconds
        return params, stages

    def finish_fit(self, view: PhotoView, params: dict[str, np.ndarray], stages: list,
                   progress: Progress | None = None) -> FitResult:
        """Phases 2 and 3 (where the config and the bundle have them) from the base ``params`` of
        ``view``, and the :class:`FitResult`."""
        cfg, crop, cam, target, depth = self.config, view.crop, view.camera, view.target, view.depth
        image, face, timings, cam_img = view.image, view.face, view.timings, view.camera_image
        stages = list(stages)
        h, w = image.rgb.shape[:2]
        detail = None
        if self._detail_fitter() is not None:
            context = {"camera": cam, "rgb": crop.rgb, "face_mask": view.face_mask, "target": target,
                       "depth": depth}
            detail = self._detail.fit(params, context, cfg.stages, progress)
            for report in detail.stages:
                stages.append(report)
                timings[report.name] = report.seconds
        fitted = self.model.evaluate(params["shape"], params["exp"], params["tex"])
        lm2d = model_to_screen(self._landmark_points(fitted.vertices), params["pose"], cam_img)[:, :2]
        gaze = self._gaze(image.rgb, face.landmarks, params, cam_img, timings, fitted.vertices)
        return FitResult(
            image_name=image.name, image_size=(w, h),
            params={k: np.asarray(v, np.float32).copy() for k, v in params.items()},
            camera=cam_img, vertices=fitted.vertices, colours=fitted.colours,
            landmarks_mediapipe=(face.landmarks[:, :2] + np.float32(0.5)).astype(np.float32),
            landmarks_refined=None if face.refined is None else (face.refined[:, :2] + np.float32(0.5)).astype(np.float32),
            landmarks_fitted=lm2d.astype(np.float32),
            landmark_weight=np.asarray(self.lm_weight, np.float32).copy(),
            detection_score=float(face.detection.score), presence=float(face.presence),
            stages=tuple(stages), timings=dict(timings),
            config=self.resolved_config(), bundle_sha256=self.bundle.sha256,
            detail=detail,
            arkit=with_eye_look(fit_weights(self.bundle, fitted.vertices, params["exp"]), gaze),
            gaze=gaze,
        )

    def _gaze(self, rgb, landmarks, params, cam_img, timings, vertices=None):
        """The gaze (:func:`fv_runtime.gaze.fit_gaze`) where the bundle has eyes, refined
        photometrically (:func:`fv_runtime.gaze_photometric.refine_gaze`, the fitted face
        ``vertices`` occluding the eyeballs) where the config says so; its time in ``timings``."""
        if not (eye_model_of(self.bundle) is not None and iris_available(self.bundle)):
            return None
        t0 = time.perf_counter()
        neutral = self.model.evaluate(params["shape"]).vertices
        gaze = fit_gaze(self.bundle, rgb, landmarks, neutral, params["pose"], cam_img, face_vertices=vertices)
        if gaze is not None and self.config.gaze_photometric and vertices is not None:
            from .gaze_photometric import refine_gaze

            timings["gaze_iris"] = time.perf_counter() - t0
            gaze = refine_gaze(self.bundle, rgb, gaze, vertices, self.model.triangles, params["pose"], cam_img,
                               params.get("light"), impl=self.config.impl)
        timings["gaze"] = time.perf_counter() - t0
        return gaze

    def _detail_fitter(self):
        """The phases-2-3 fitter (made once), or ``None`` when the config stops at the base fit or
        the bundle has no detail model (which is logged once)."""
        if self.config.stages == "base" or not self.config.detail_iterations:
            return None
        if not hasattr(self, "_detail"):
            from .detail_model import DetailModel

            if DetailModel.available(self.bundle) and "fit_detail" in self.bundle.manifest.graphs:
                from .detail_fit import DetailFitter

                self._detail = DetailFitter(self)
                if self.config.stages == "exp" and self.config.exp_iterations and not self._detail.details.has("exp"):
                    log.info("bundle %s has no G_exp: the fit ends after the details (phase 2)", self.bundle.root)
            else:
                log.info("bundle %s has no detail model: the fit ends after the base model (phase 1)", self.bundle.root)
                self._detail = None
        return self._detail

    # ------------------------------------------------------------------ stages
    def _landmark_points(self, vertices: np.ndarray) -> np.ndarray:
        return (vertices[self.lm_vertices] * self.lm_bary[..., None]).sum(1)

    def _initial_pose(self, target: np.ndarray, cam: np.ndarray) -> np.ndarray:
        mean = self.model.evaluate().vertices
        use = self.lm_weight >= np.median(self.lm_weight)  # the more reliable half
        return initial_pose(self._landmark_points(mean)[use], target[use], cam)

    def _lr(self, names: tuple[str, ...]) -> dict[str, object]:
        c = self.config
        table = {"shape": c.lr_shape, "exp": c.lr_exp, "tex": c.lr_tex, "light": c.lr_light,
                 "pose": np.array([c.lr_angle] * 3 + [c.lr_translation] * 3)}
        return {k: table[k] for k in names}

    def landmark_feeds(self, target, depth, cam, w_shape: float | None = None) -> dict[str, np.ndarray]:
        """The data feeds of ``fit_landmarks`` for one view (``target [468, 2]``, ``depth [468]``,
        crop camera ``[3]``); ``w_shape``: the shape regulariser's weight (default the config's)."""
        c = self.config
        return {"lm_target": target, "lm_weight": np.asarray(self.lm_weight, np.float32), "lm_depth": depth,
                "camera": cam, "w_lms": np.array(c.w_lms, np.float32),
                "w_depth": np.array(c.w_depth * c.w_lms, np.float32),
                "w_shape": np.array(c.w_shape if w_shape is None else w_shape, np.float32),
                "w_exp": np.array(c.w_exp, np.float32)}

    def landmark_gradient(self, feeds: dict[str, np.ndarray], p: dict[str, np.ndarray]
                          ) -> tuple[float, dict[str, np.ndarray], np.ndarray]:
        """``fit_landmarks`` at ``p`` (``shape``, ``exp``, ``pose``) with :meth:`landmark_feeds`:
        ``(loss, {name: gradient}, landmarks_2d [468, 2])``."""
        loss, g_shape, g_exp, g_pose, lm2d = self.backend(
            Names.FIT_LANDMARKS, {**feeds, "shape": p["shape"], "exp": p["exp"], "pose": p["pose"]})
        return float(loss), {"shape": g_shape, "exp": g_exp, "pose": g_pose}, lm2d

    def _landmark_stage(self, params, target, depth, cam, progress, held=()):
        c = self.config
        feeds = self.landmark_feeds(target, depth, cam)
        names = ("shape", "exp", "pose")

        def step(p, it):
            loss, grads, lm2d = self.landmark_gradient(feeds, p)
            return loss, grads, (lm2d,)

        sub = {k: params[k] for k in names}
        return run_stage(Names.FIT_LANDMARKS, step, sub, self._lr(names), c.landmark_iterations,
                         c.divergence_factor,
                         lambda it: ("shape", "exp") if it < c.rigid_iterations else tuple(k for k in held if k in sub),
                         progress)

    def _photo_mask(self, crop: WorkCrop, target: np.ndarray) -> np.ndarray:
        """``[R, R] bool``: inside the detected face outline and the photo."""
        mask = np.zeros(crop.valid.shape, np.uint8)
        hull = cv2.convexHull((target[list(FACE_OVAL)] - 0.5).astype(np.float32))
        cv2.fillConvexPoly(mask, np.round(hull).astype(np.int32), 1)
        return (mask > 0) & crop.valid

    def _init_light(self, params, crop, mask, cam) -> None:
        """Ambient light that matches the mean colour of the face pixels per channel."""
        albedo = float(np.clip(self.model.evaluate().colours.mean(), 0.05, None))
        rgb = crop.rgb[mask]
        if len(rgb):
            light = np.zeros(27, np.float32)
            for ch in range(3):
                light[9 * ch:9 * ch + 9] = ambient_light(float(np.median(rgb[:, ch])) / albedo)[:9]
            params["light"] = light

    #: the parameters of the photometric graph, in the order of its gradients
    PHOTO_PARAMS = ("shape", "exp", "tex", "pose", "light")

    def photo_feeds(self, target, depth, cam, w_shape: float | None = None, w_tex: float | None = None
                    ) -> dict[str, np.ndarray]:
        """The per-view constant feeds of ``fit_photo`` (as :meth:`landmark_feeds`); ``w_shape``,
        ``w_tex``: the regularisers' weights (default the config's)."""
        c = self.config
        return {"lm_target": target, "lm_weight": np.asarray(self.lm_weight, np.float32), "lm_depth": depth,
                "camera": cam, "w_photo": np.array(c.w_photo, np.float32), "w_lms": np.array(c.w_lms_photo, np.float32),
                "w_depth": np.array(c.w_depth * c.w_lms_photo, np.float32),
                "w_shape": np.array(c.w_shape if w_shape is None else w_shape, np.float32),
                "w_exp": np.array(c.w_exp, np.float32),
                "w_tex": np.array(c.w_tex if w_tex is None else w_tex, np.float32)}

    def photo_pixels(self, cam: np.ndarray, crop: WorkCrop, face_mask: np.ndarray, p: dict[str, np.ndarray],
                     rng: np.random.Generator, what: str = "the mesh") -> dict[str, np.ndarray]:
        """The per-step pixel feeds of ``fit_photo`` at ``p`` on one view (crop camera ``cam
        [3]``): rasterizes the mesh and samples up to ``max_pixels`` covered pixels inside
        ``face_mask`` (raises :class:`StageStop` for too few): ``pixel_xy [p, 2]``, ``pixel_tri
        [p]``, ``pixel_rgb [p, 3]``, ``pixel_weight [p]``."""
        c = self.config
        size = c.render_size
        verts = self.model.evaluate(p["shape"], p["exp"]).vertices
        tri_id = rasterize(model_to_screen(verts, p["pose"], cam), self.model.triangles, size, size, impl=c.impl).tri_id
        ii, jj = covered_pixels(tri_id, face_mask, c.max_pixels, rng, what)
        return {"pixel_xy": np.stack([jj + 0.5, ii + 0.5], 1).astype(np.float32),
                "pixel_tri": tri_id[ii, jj].astype(np.int32), "pixel_rgb": crop.rgb[ii, jj],
                "pixel_weight": np.ones(len(ii), np.float32)}

    def photo_run(self, const: dict[str, np.ndarray], pixels: dict[str, np.ndarray], p: dict[str, np.ndarray]
                  ) -> tuple[float, dict[str, np.ndarray], np.ndarray]:
        """``fit_photo`` at ``p`` (:data:`PHOTO_PARAMS`) over ``pixels`` (:meth:`photo_pixels`) with
        ``const`` (:meth:`photo_feeds`): ``(loss, {name: gradient}, landmarks_2d [468, 2])``."""
        out = self.backend(Names.FIT_PHOTO, {**pixels, **const, **{k: p[k] for k in self.PHOTO_PARAMS}})
        return float(out[0]), dict(zip(self.PHOTO_PARAMS, out[1:6])), out[7]

    def photo_gradient(self, const: dict[str, np.ndarray], crop: WorkCrop, face_mask: np.ndarray,
                       p: dict[str, np.ndarray], rng: np.random.Generator, what: str = "the mesh"
                       ) -> tuple[float, dict[str, np.ndarray], np.ndarray]:
        """``fit_photo`` at ``p`` on one view: :meth:`photo_pixels` (the camera from ``const``),
        then :meth:`photo_run`."""
        return self.photo_run(const, self.photo_pixels(const["camera"], crop, face_mask, p, rng, what), p)

    def _photo_stage(self, params, crop, target, depth, cam, progress, held=()):
        c = self.config
        face_mask = self._photo_mask(crop, target)
        self._init_light(params, crop, face_mask, cam)
        rng = np.random.default_rng(c.seed)
        const = self.photo_feeds(target, depth, cam)
        names = self.PHOTO_PARAMS

        def step(p, it):
            loss, grads, lm2d = self.photo_gradient(const, crop, face_mask, p, rng)
            return loss, grads, (lm2d,)

        sub = {k: params[k] for k in names}
        return run_stage(Names.FIT_PHOTO, step, sub, self._lr(names), c.photo_iterations, c.divergence_factor,
                         lambda it: held, progress=progress)


def fit(image: LoadedImage | str | Path | np.ndarray, bundle: Bundle | Path | str | None = None,
        config: FitConfig | None = None, all_faces: bool = False) -> list[FitResult]:
    """Fit the base model to the face(s) of one photo.

    Args:
        image: a file path, an ``[H, W, 3]`` RGB array (uint8, uint16 or float in [0, 1];
            grayscale and RGBA are converted) or a :class:`~fv_runtime.image_io.LoadedImage`.
        bundle: a bundle, its directory, or ``None`` for the embedded default.
        config: :class:`~fv_runtime.fit_config.FitConfig`; ``None`` for the defaults.
        all_faces: fit every face found instead of the best one.

    Returns:
        :class:`~fv_runtime.fit_result.FitResult` list, best detection first.

    Raises:
        ImageError, NoFaceError, BundleError: unusable image, no face, unusable bundle.
    """
    return Fitter(bundle, config).fit_image(load_image(image), all_faces)

