"""The coarse half of the hybrid dataset (paper §3.1): simulated RGB-D captures of neutral people.

Each person (sample ``c00000``, ``c00001``, ...) is

- a neutral identity beyond the ICT span (:func:`fv_training.synth.identity_variation.sample_extended_identity`)
  with a procedural albedo (:mod:`fv_training.synth.albedo`, baked to the vertices);
- seated 60 to 80 cm in front of a structured-light RGB-D sensor (:mod:`fv_training.synth.rgbd_sensor`)
  in one room (one background, one SH light in the camera frame); the person turns the head
  between the ``frames`` frames: frame 0 near frontal, then alternately to either side (yaw up
  to ``yaw_deg``), nodding up to ``pitch_deg``, with a little roll and a drift of the head;
  the head turns about a point near the top of the neck (:data:`HEAD_PIVOT`, ICT frame);
- fused by ICP into one textured point cloud in the frame of camera 0 (:mod:`fv_training.synth.cloud_fusion`).

The ground truth kept with each sample: the true face surface in the cloud's frame
(``gt_vertices``, template topology), its albedo, the true frame poses (``meta``), and how far
the fusion's poses are from them (``meta["icp_error"]``: rotation in degrees and displacement
of the face centre in mm, per frame).

A sample depends only on ``(seed, index)`` (``np.random.SeedSequence([seed, index])``) and the
capture settings, not on ``n``, so a resumed build equals an uninterrupted one and a larger
build begins with the samples of a smaller one.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from fv_runtime.camera import euler_to_matrix
from fv_runtime.render import vertex_normals

from .albedo import bake_to_vertices, layout_from_landmarks, render_albedo_uv, sample_albedo_params
from .cloud_fusion import FusionConfig, fuse_frames, pose_error, surface_distance, transform_points
from .hybrid_dataset import CoarseCapture, DatasetWriter, build_samples
from ..models.ict_prior import FacePrior
from .identity_variation import NARROW_FACE_VERTICES, sample_extended_identity
from .rgbd_sensor import SensorConfig, capture_frame, sample_room_background
from .synthetic_faces import sample_light

log = logging.getLogger(__name__)

SYNTHESIS_VERSION = 1
"""Bumped whenever the synthesis changes what a given (seed, index) produces; part of the
dataset config, so that a folder of an older synthesis is not resumed."""
HEAD_PIVOT = np.array([0.0, -4.0, 1.0])
"""Point of the ICT frame (cm) the head turns about: behind the face, near the top of the neck."""
ROLL_DEG = 3.0
DRIFT_CM = 1.0


GRAZING_RAMP_DEG = SensorConfig.grazing_end_deg - SensorConfig.grazing_start_deg
"""Width of the per-pixel grazing-angle threshold's range below ``grazing_deg``."""


class CoarseConfigError(ValueError):
    """A coarse-synthesis option is out of range."""


@dataclass(frozen=True)
class CoarseConfig:
    """Options of ``fv-train synth coarse`` (every field a scalar, so every one is a CLI option).

    Attributes:
        n: number of people (samples).
        seed: master seed; sample ``i`` depends on ``(seed, i)`` only.
        frames: RGB-D frames per person (paper: about 5).
        distance_min, distance_max: distance of the face from camera 0, cm.
        yaw_deg, pitch_deg: largest head turn and nod between frames, degrees.
        depth_width, depth_height, depth_focal: depth camera, pixels.
        rgb_width, rgb_height, rgb_focal: colour camera, pixels.
        noise_mm: depth noise at 1 m, mm (grows as z^2).
        step_mm: disparity quantization step at 1 m, mm (grows as z^2).
        speckle: fraction of depth pixels seeding a dropout blob.
        grazing_deg: surfaces turned farther than this from the sensor's rays get no depth
            (the per-pixel threshold is drawn from ``[grazing_deg - 18, grazing_deg]``).
        rgb_noise: colour noise, 8-bit levels.
        voxel_mm: side of the fusion's merge voxels, mm.
        icp_iterations: ICP iterations per frame and pass.
        albedo_resolution: UV resolution of the procedural albedo before baking to vertices.
        impl: rasterizer, ``"egl"`` (moderngl, about half the CPU time of the numpy one here;
            falls back to numpy with a warning) or ``"numpy"``.
    """

    n: int = 2000
    seed: int = 0
    frames: int = 5
    distance_min: float = 60.0
    distance_max: float = 80.0
    yaw_deg: float = 25.0
    pitch_deg: float = 10.0
    # the sensor's options: their defaults are SensorConfig's (one place for each)
    depth_width: int = SensorConfig.depth_width
    depth_height: int = SensorConfig.depth_height
    depth_focal: float = SensorConfig.depth_focal
    rgb_width: int = SensorConfig.rgb_width
    rgb_height: int = SensorConfig.rgb_height
    rgb_focal: float = SensorConfig.rgb_focal
    noise_mm: float = SensorConfig.noise_mm
    step_mm: float = SensorConfig.step_mm
    speckle: float = SensorConfig.speckle
    grazing_deg: float = SensorConfig.grazing_end_deg
    rgb_noise: float = SensorConfig.rgb_noise
    voxel_mm: float = 1.5
    icp_iterations: int = 15
    albedo_resolution: int = 256
    impl: str = "egl"

    def __post_init__(self) -> None:
        ints = {"n": (1, 10**7), "seed": (0, 2**32 - 1), "frames": (1, 50), "depth_width": (16, 4096),
                "depth_height": (16, 4096), "rgb_width": (16, 8192), "rgb_height": (16, 8192),
                "icp_iterations": (1, 1000), "albedo_resolution": (16, 4096)}
        for name, (lo, hi) in ints.items():
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not lo <= v <= hi:
                raise CoarseConfigError(f"{_opt(name)} must be an integer in [{lo}, {hi}], got {v!r}")
        ranges = {"distance_min": (30.0, 300.0), "distance_max": (30.0, 300.0), "yaw_deg": (0.0, 60.0),
                  "pitch_deg": (0.0, 40.0), "depth_focal": (1.0, 1e5), "rgb_focal": (1.0, 1e5),
                  "noise_mm": (0.0, 100.0), "step_mm": (1e-3, 100.0), "speckle": (0.0, 0.5),
                  "grazing_deg": (20.0, 90.0), "rgb_noise": (0.0, 50.0), "voxel_mm": (0.1, 50.0)}
        for name, (lo, hi) in ranges.items():
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or isinstance(v, bool) or \
                    not np.isfinite(v) or not lo <= v <= hi:
                raise CoarseConfigError(f"{_opt(name)} must be a number in [{lo:g}, {hi:g}], got {v!r}")
        if self.distance_min > self.distance_max:
            raise CoarseConfigError(f"distance-min ({self.distance_min}) must not exceed distance-max "
                                    f"({self.distance_max})")
        if self.impl not in ("numpy", "egl"):
            raise CoarseConfigError(f"impl must be numpy or egl, got {self.impl!r}")

    @staticmethod
    def from_options(**options) -> CoarseConfig:
        """Build from CLI options (``None`` = not given = the default); unknown names raise
        :class:`CoarseConfigError`."""
        known = {f.name for f in fields(CoarseConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise CoarseConfigError(f"unknown coarse-synthesis option(s): {', '.join(unknown)}")
        return CoarseConfig(**{k: v for k, v in options.items() if v is not None})

    def to_dict(self) -> dict:
        return asdict(self)

    def sensor(self) -> SensorConfig:
        """The :class:`~fv_training.synth.rgbd_sensor.SensorConfig` of these options."""
        return SensorConfig(depth_width=self.depth_width, depth_height=self.depth_height,
                            depth_focal=float(self.depth_focal), rgb_width=self.rgb_width,
                            rgb_height=self.rgb_height, rgb_focal=float(self.rgb_focal),
                            noise_mm=float(self.noise_mm), step_mm=float(self.step_mm),
                            speckle=float(self.speckle),
                            grazing_start_deg=float(self.grazing_deg) - GRAZING_RAMP_DEG,
                            grazing_end_deg=float(self.grazing_deg), rgb_noise=float(self.rgb_noise))

    def fusion(self) -> FusionConfig:
        """The :class:`~fv_training.synth.cloud_fusion.FusionConfig` of these options; the head turns
        tried as ICP starts span the protocol's range (1.2 ``yaw_deg`` to either side, at least
        15 degrees), which a real capture knows too."""
        reach = max(1.2 * float(self.yaw_deg), 15.0)
        return FusionConfig(voxel_cm=float(self.voxel_mm) / 10.0, iterations=self.icp_iterations,
                            yaw_candidates_deg=tuple(float(a) for a in np.linspace(-reach, reach, 5)))


def _opt(name: str) -> str:
    return name.replace("_", "-")


def sample_name(index: int, n: int) -> str:
    """``c00042``: the name of sample ``index`` of a build of ``n`` (at least 5 digits)."""
    return f"c{index:0{max(5, len(str(n - 1)))}d}"


_STATIC: dict = {}


def _prior_static(prior: FacePrior):
    """Per-prior constants (vertex UVs, albedo layout), computed once."""
    hit = _STATIC.get(id(prior))
    if hit is None or hit[0] is not prior:
        vuv = prior.vertex_uv()
        hit = (prior, vuv, layout_from_landmarks(vuv[prior.landmarks]))
        _STATIC.clear()
        _STATIC[id(prior)] = hit
    return hit[1], hit[2]


def rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``[4, 4]`` homogeneous transform from ``rotation [3, 3]`` and ``translation [3]``."""
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rotation, translation
    return t


def sample_head_poses(rng: np.random.Generator, frames: int, distance: tuple[float, float], yaw_deg: float,
                      pitch_deg: float, face_centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The head's model-to-camera transform in each frame.

    Frame 0 is near frontal (within a fifth of the yaw range and a third of the pitch range);
    frame ``j >= 1`` turns to alternating sides by 30 to 100 % of ``yaw_deg`` and nods
    uniformly within ``pitch_deg``; every frame adds roll within 3 degrees and a drift of the
    head within 1 cm. The head turns about :data:`HEAD_PIVOT`; ``face_centre [3]`` (ICT frame)
    lies ``distance`` (uniform in the range) in front of camera 0, up to 3 cm off its axis.

    Returns:
        ``(transforms [frames, 4, 4] float64``, ``angles [frames, 3]`` degrees (pitch, yaw, roll)).
    """
    z = rng.uniform(*distance)
    offset = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), 0.0])
    angles = np.zeros((frames, 3))
    first_side = rng.choice([-1.0, 1.0])
    for j in range(frames):
        if j == 0:
            yaw, pitch = rng.uniform(-0.2, 0.2) * yaw_deg, rng.uniform(-1 / 3, 1 / 3) * pitch_deg
        else:
            side = first_side if j % 2 else -first_side
            yaw, pitch = side * rng.uniform(0.3, 1.0) * yaw_deg, rng.uniform(-1.0, 1.0) * pitch_deg
        angles[j] = pitch, yaw, rng.uniform(-ROLL_DEG, ROLL_DEG)
    poses = np.zeros((frames, 4, 4))
    for j in range(frames):
        r = euler_to_matrix(np.radians(angles[j]))
        drift = rng.uniform(-DRIFT_CM, DRIFT_CM, 3) if j else np.zeros(3)
        # x_cam = R (x - pivot) + pivot_cam, with the face centre at (offset_xy, -z) when R = I
        pivot_cam = HEAD_PIVOT - face_centre + offset + np.array([0.0, 0.0, -z]) + drift
        poses[j] = rigid(r, pivot_cam - r @ HEAD_PIVOT)
    return poses, angles


def make_coarse_capture(prior: FacePrior, index: int, config: CoarseConfig, name: str | None = None) -> CoarseCapture:
    """Synthesize, capture and fuse person ``index`` (see the module docstring).

    Deterministic in ``(config.seed, index)`` and the rest of ``config`` (bit for bit with the
    same ``impl`` on the same machine; ``"egl"`` and ``"numpy"`` may differ in a few edge
    pixels, and then in every later random draw); ``name`` defaults to :func:`sample_name` of
    ``index`` in a build of ``config.n``.
    """
    sensor, fusion = config.sensor(), config.fusion()
    vuv, layout = _prior_static(prior)
    r_id, r_alb, r_pose, r_room, r_sensor, r_eyes = (
        np.random.default_rng(s) for s in np.random.SeedSequence([config.seed, index]).spawn(6))
    vertices, id_record = sample_extended_identity(prior, r_id)
    albedo_params = sample_albedo_params(r_alb)
    albedo = bake_to_vertices(render_albedo_uv(albedo_params, layout, config.albedo_resolution), vuv)
    face_centre = vertices[:NARROW_FACE_VERTICES].mean(0).astype(np.float64)
    poses, angles = sample_head_poses(r_pose, config.frames, (config.distance_min, config.distance_max),
                                      config.yaw_deg, config.pitch_deg, face_centre)
    light = sample_light(r_room)
    background = sample_room_background(r_room, sensor)
    eyes_seed = int(r_eyes.integers(0, 2**31 - 1))
    normals = vertex_normals(vertices, prior.triangles).astype(np.float64)
    depths, rgbs = [], []
    for j in range(config.frames):
        frame = capture_frame(transform_points(poses[j], vertices), prior.triangles, albedo, light, background,
                              sensor, r_sensor, prior.landmarks, eyes_seed, normals @ poses[j][:3, :3].T,
                              impl=config.impl)
        depths.append(frame.depth)
        rgbs.append(frame.rgb)
    depths, rgbs = np.stack(depths), np.stack(rgbs)
    cloud = fuse_frames(depths, rgbs, sensor.depth_intrinsics, sensor.rgb_intrinsics, fusion)
    # truth: camera-j-to-cloud = T_0 T_j^-1; the surface in the cloud (camera 0) frame
    true_poses = np.stack([poses[0] @ np.linalg.inv(p) for p in poses])
    gt = transform_points(poses[0], vertices)
    errors = []
    for j in range(config.frames):
        centre_j = transform_points(poses[j], face_centre[None])[0]  # the face centre seen by camera j
        rot, trans = pose_error(cloud.poses[j], true_poses[j], centre_j)
        errors.append({"rotation_deg": round(rot, 4), "translation_mm": round(10.0 * trans, 4)})
    dist = 10.0 * surface_distance(cloud.points[::2], gt, prior.triangles)  # every other point: a statistic
    meta = {
        "synthesis_version": SYNTHESIS_VERSION, "seed": config.seed, "index": int(index),
        "identity": id_record,
        "albedo": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(albedo_params).items()},
        "light": np.asarray(light, np.float64).tolist(),
        "head_angles_deg": angles.round(4).tolist(),
        "head_to_camera": poses.tolist(),
        "true_frame_poses": true_poses.tolist(),
        "icp_error": errors,
        "icp_residual_mm": (10.0 * cloud.residuals).round(4).tolist(),
        "frame_points": cloud.frame_points.tolist(),
        "gt_distance_mm": {"median": float(np.median(dist)), "mean": float(dist.mean()),
                           "p95": float(np.percentile(dist, 95))},
        "sensor": sensor.to_dict(),
    }
    return CoarseCapture(
        name=name or sample_name(index, config.n), points=cloud.points, normals=cloud.normals,
        colours=cloud.colours, rgb=rgbs, rgb_intrinsics=sensor.rgb_intrinsics.astype(np.float32),
        depth=depths.astype(np.float32), depth_intrinsics=sensor.depth_intrinsics.astype(np.float32),
        frame_poses=cloud.poses.astype(np.float32), gt_vertices=gt.astype(np.float32),
        gt_albedo=albedo.astype(np.float32), meta=meta)


def synth_coarse(out_dir: Path | str, prior: FacePrior, config: CoarseConfig, ray_address: str | None = None) -> dict:
    """Build (or resume) the coarse dataset of ``config`` in ``out_dir`` (on Ray with ``ray_address``,
    ``""`` for a local instance: :func:`~fv_training.synth.hybrid_dataset.build_samples`).

    Returns the :func:`~fv_training.synth.hybrid_dataset.build_samples` stats plus, over the samples
    written by this call, the mean number of cloud points, the worst ICP rotation error (deg)
    and the median of the per-sample median cloud-to-truth distances (mm).
    """
    writer = DatasetWriter(out_dir, "coarse", {"synthesis_version": SYNTHESIS_VERSION, **config.to_dict()})
    names = [sample_name(i, config.n) for i in range(config.n)]

    def make(index: int, name: str) -> CoarseCapture:
        return make_coarse_capture(prior, index, config, name)

    def note(sample: CoarseCapture) -> tuple[int, float, float]:
        return (len(sample.points), max([0.0] + [e["rotation_deg"] for e in sample.meta["icp_error"]]),
                sample.meta["gt_distance_mm"]["median"])

    stats = build_samples(writer, names, make, label="coarse captures", note=note, ray_address=ray_address)
    notes = stats.pop("notes")
    if notes:
        points, rot, med = (np.asarray(v, np.float64) for v in zip(*notes))
        worst_rot = float(rot.max())
        stats.update(mean_points=float(points.mean()), worst_icp_rotation_deg=worst_rot,
                     median_gt_distance_mm=float(np.median(med)))
        log.info("coarse captures: %.0f points per cloud, median distance to the truth %.2f mm, worst ICP "
                 "rotation error %.2f deg", stats["mean_points"], stats["median_gt_distance_mm"], worst_rot)
    return stats


__all__ = [
    "HEAD_PIVOT",
    "CoarseConfig",
    "CoarseConfigError",
    "make_coarse_capture",
    "sample_head_poses",
    "sample_name",
    "synth_coarse",
]
