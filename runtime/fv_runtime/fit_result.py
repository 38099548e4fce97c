"""What a fit returns (:func:`fv_runtime.fit`) and what ``fv-runtime fit`` writes from it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import model_to_screen


@dataclass(frozen=True)
class StageReport:
    """One fitting stage.

    Attributes:
        name: the stage's gradient graph (``fit_landmarks``, ``fit_photo``).
        iterations: steps evaluated (the loss and gradients computed).
        loss_start: the loss of the stage's starting parameters (``nan`` when none was evaluated).
        loss_end: the loss of the parameters the stage returns: the best evaluated step's.
        best_step: that step's index (``-1`` when none was evaluated).
        seconds: wall time of the stage.
        history: ``[iterations] float`` the loss at every evaluated step.
        stopped: why the stage ended early (``""`` when it ran all its iterations).
    """

    name: str
    iterations: int
    loss_start: float
    loss_end: float
    seconds: float
    history: tuple[float, ...] = ()
    stopped: str = ""
    best_step: int = -1

    def to_dict(self) -> dict:
        return {"name": self.name, "iterations": self.iterations, "loss_start": self.loss_start,
                "loss_end": self.loss_end, "best_step": self.best_step, "seconds": round(self.seconds, 4),
                "stopped": self.stopped}


@dataclass(frozen=True)
class FitResult:
    """One fitted face.

    Attributes:
        image_name: what the input was called (file name, or ``"image"`` for an array).
        image_size: ``(width, height)`` of the input image in pixels.
        params: parameter vectors by name: ``shape [n_shape]``, ``exp [n_exp]``, ``tex [n_tex]``
            (unit-variance coefficients), ``pose [6]`` (rx, ry, rz radians; tx, ty, tz in model
            units), ``light [27]`` (SH, see :mod:`fv_runtime.sh`); float32.
        camera: ``[3] float32`` ``(f, cx, cy)`` in pixels of the input image.
        vertices: ``[n_vertices, 3] float32`` fitted geometry in the model frame.
        colours: ``[n_vertices, 3] float32`` fitted albedo (sRGB, nominally [0, 1]).
        landmarks_mediapipe: ``[468, 2] float32`` MediaPipe's landmarks, image pixels.
        landmarks_refined: ``[468, 2] float32`` the bundle's landmark refiner's points, image
            pixels, or ``None`` when the fit did not refine (see :attr:`landmarks_target`).
        landmarks_fitted: ``[468, 2] float32`` the model's landmarks projected, image pixels.
        landmark_weight: ``[468] float32`` the weight each landmark had in the fit.
        detection_score, presence: detector probability and landmark-model face presence.
        stages: one :class:`StageReport` per stage, in order.
        timings: seconds by step (``detect``, ``fit_landmarks``, ``fit_photo``, ...).
        config: the resolved fit configuration as a dict.
        bundle_sha256: sha256 of the bundle's manifest (identifies the model).
        detail: what phases 2 and 3 found (:class:`~fv_runtime.detail_fit.DetailFit`), or
            ``None`` (a bundle without a detail model, or ``stages="base"``).
        arkit: ARKit blendshape weights in [0, 1] by name (ARKit's order) of the fitted
            expression on the fitted identity (:func:`fv_runtime.arkit.read_fit`), or ``None``
            for a bundle without an ARKit readout; with the bundle's eyes the eyeLook weights come
            from :attr:`gaze` (:func:`fv_runtime.gaze.with_eye_look`).
        gaze: the fitted gaze (:class:`~fv_runtime.gaze.GazeFit`: two angles per eye, the iris
            points), or ``None`` for a bundle without eyes or iris model.
    """

    image_name: str
    image_size: tuple[int, int]
    params: dict[str, np.ndarray]
    camera: np.ndarray
    vertices: np.ndarray
    colours: np.ndarray
    landmarks_mediapipe: np.ndarray
    landmarks_refined: np.ndarray | None
    landmarks_fitted: np.ndarray
    landmark_weight: np.ndarray
    detection_score: float
    presence: float
    stages: tuple[StageReport, ...]
    timings: dict[str, float] = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    bundle_sha256: str = ""
    detail: object | None = None
    arkit: dict[str, float] | None = None
    gaze: object | None = None

    def screen(self) -> np.ndarray:
        """``[n_vertices, 3] float32`` vertices in image pixels (x, y) and positive depth."""
        return model_to_screen(self.vertices, self.params["pose"], self.camera)

    @property
    def landmarks_target(self) -> np.ndarray:
        """``[468, 2] float32`` the points the fit matched: :attr:`landmarks_refined` when the
        fit refined them, else :attr:`landmarks_mediapipe`."""
        return self.landmarks_mediapipe if self.landmarks_refined is None else self.landmarks_refined

    def landmark_error(self) -> float:
        """Weighted mean distance (pixels) between :attr:`landmarks_target` and the fitted landmarks."""
        d = np.linalg.norm(self.landmarks_fitted - self.landmarks_target, axis=1)
        w = self.landmark_weight
        return float((d * w).sum() / max(float(w.sum()), 1e-12))

    def summary(self) -> dict:
        """A JSON-ready summary (what ``fv-runtime fit --json`` prints per face)."""
        return {
            "image": self.image_name,
            "image_size": list(self.image_size),
            "detection_score": round(self.detection_score, 4),
            "presence": round(self.presence, 4),
            "landmark_error_px": round(self.landmark_error(), 3),
            "pose": [round(float(v), 5) for v in self.params["pose"]],
            "stages": [s.to_dict() for s in self.stages],
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            "bundle_sha256": self.bundle_sha256,
            "arkit": self.arkit,
            "gaze": None if self.gaze is None else self.gaze.as_dict(),
        }
