"""Synthetic talking-head videos with known ARKit weights: the held-out input of
``benchmarks/track_eval.py`` and the example video (docs/tracking.md).

One random face of a bundle's model (shape and albedo at 0.7 sigma) turns its head (yaw
``+-yaw_amplitude`` starting at ``-yaw_amplitude``, pitch and roll smaller sines at other rates)
and sways (``sway`` model units side to side, half that up and down, 1.5 times that towards and
away from the camera, slowly),
talks (``jawOpen`` in syllables of about 3-4 Hz inside phrases, with ``mouthFunnel``,
``mouthPucker``, ``mouthClose`` and ``mouthLowerDown`` riding on them), smiles
(``mouthSmile*`` with ``cheekSquint*``, slowly, a little asymmetric), blinks and raises its brows;
then, from ``still_from`` (a fraction of the frames) on, the motion eases out over
``ease_s`` seconds into a **still head** (the rest pose and a held expression, the camera noise
alone changing the frames) on which a tracker's jitter is measured.

The expression of each frame is drawn as ARKit blendshape weights ``w [52]`` in [0, 1] and turned
into the model's coefficients by the bundle's readout (:meth:`fv_runtime.arkit.ArkitReadout.expression`
on the face's own neutral shape), so ``weights`` are the weights that made the frames. Frames are
rendered ``width x height`` with the runtime's renderer (per-vertex albedo, one directional light,
a grey background), the runtime's default camera (focal ``2 * max(width, height)``, principal point
at the centre) and Gaussian camera noise.

With ``eyes=True`` (a bundle with eyeballs, contract 1.4) the face also gets its eyes: the
bundle's eyeballs placed on the true identity (:meth:`fv_runtime.eyes.EyeModel.place`, the
runtime's rigid placement), turned by a known gaze that moves as eyes do (:func:`gaze_path`:
fixations joined by saccades, and smooth pursuit), textured with the bundle's eye texture and
drawn where they are nearer than the face (so the eyelids cover them in a blink), as
``benchmarks/gaze_eval.py`` draws them on photos. The gaze is drawn from its own random stream,
so every other part of a seed's video (pose, expression, noise) is the same with or without eyes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fv_runtime.arkit import readout_of
from fv_runtime.camera import euler_to_matrix, model_to_screen
from fv_runtime.render import render_colours, vertex_normals

from ..models.landmark_embedding import BACKGROUND_GREY


@dataclass(frozen=True)
class TalkingVideo:
    """A rendered talking-head sequence.

    Attributes:
        frames: ``[n, height, width, 3] uint8`` RGB.
        poses: ``[n, 6] float64`` the true pose (docs/fitting.md's conventions, model units).
        exps: ``[n, n_exp] float32`` the true expression coefficients.
        weights: ``[n, 52] float32`` the ARKit weights that made them (the readout's order).
        shape: ``[n_shape] float32``; tex: ``[n_tex] float32`` the identity.
        camera: ``[3] float64`` ``(f, cx, cy)``; fps: frames per second.
        still: ``[n] bool`` the frames of the still segment (after the ease-out).
        gaze: ``[n, 2] float64`` (yaw, pitch) degrees of both eyes (:mod:`fv_runtime.eyes`'s
            convention), or ``None`` for a video drawn without eyes.
    """

    frames: np.ndarray
    poses: np.ndarray
    exps: np.ndarray
    weights: np.ndarray
    shape: np.ndarray
    tex: np.ndarray
    camera: np.ndarray
    fps: float
    still: np.ndarray
    gaze: np.ndarray | None = None


def _smooth_step(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def talking_weights(names: tuple[str, ...], t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``[len(t), len(names)] float64`` ARKit weights of talking, smiling, blinking and brow
    raising at times ``t`` (s), with phases and rates drawn from ``rng``."""
    w = np.zeros((len(t), len(names)))
    col = {n: i for i, n in enumerate(names)}

    def put(name, values):
        w[:, col[name]] = np.clip(values, 0.0, 1.0)

    f_syl = rng.uniform(3.0, 4.0)
    phrase = _smooth_step(3 * (0.5 + 0.5 * np.sin(2 * np.pi * t / rng.uniform(2.2, 3.0) + rng.uniform(0, 6.3))) - 1)
    syllable = 0.5 - 0.5 * np.cos(2 * np.pi * f_syl * t + rng.uniform(0, 6.3))
    vowel = 0.5 + 0.5 * np.sin(2 * np.pi * 0.9 * t + rng.uniform(0, 6.3))
    put("jawOpen", 0.55 * phrase * syllable)
    put("mouthLowerDownLeft", 0.3 * phrase * syllable)
    put("mouthLowerDownRight", 0.3 * phrase * syllable)
    put("mouthFunnel", 0.5 * phrase * syllable * vowel ** 2)
    put("mouthPucker", 0.5 * phrase * (1 - syllable) * (1 - vowel) ** 2)
    put("mouthClose", 0.25 * phrase * (1 - syllable) * vowel)
    smile = 0.85 * _smooth_step(0.5 - 0.5 * np.cos(2 * np.pi * t / rng.uniform(3.5, 5.0) + rng.uniform(0, 6.3)))
    tilt = rng.uniform(0.85, 1.0)
    put("mouthSmileLeft", smile)
    put("mouthSmileRight", tilt * smile)
    put("cheekSquintLeft", 0.45 * smile)
    put("cheekSquintRight", 0.45 * tilt * smile)
    put("mouthDimpleLeft", 0.3 * smile)
    put("mouthDimpleRight", 0.3 * tilt * smile)
    blink = np.zeros(len(t))
    for start in np.arange(rng.uniform(0.3, 1.5), t[-1] + 1 if len(t) else 0, rng.uniform(2.2, 3.2)):
        blink = np.maximum(blink, np.exp(-0.5 * ((t - start) / 0.05) ** 2))
    put("eyeBlinkLeft", blink)
    put("eyeBlinkRight", blink)
    put("browInnerUp", 0.5 * _smooth_step(2 * np.sin(2 * np.pi * t / rng.uniform(4.0, 6.0) + rng.uniform(0, 6.3))))
    return w


def gaze_path(t: np.ndarray, rng: np.random.Generator, max_yaw: float = 20.0, max_pitch: float = 12.0,
              saccade_s: float = 0.045) -> np.ndarray:
    """``[len(t), 2] float64`` (yaw, pitch) degrees of a gaze at times ``t`` (s, increasing):
    fixations of 0.3-1.2 s at targets uniform in ``+-max_yaw``, ``+-max_pitch``, each reached
    by a saccade of ``saccade_s`` (a smooth step: peak speeds of several hundred degrees per
    second), and, one segment in three, smooth pursuit (1-2 s of a sine of 0.3-0.7 Hz and 8-15
    degrees about the previous fixation, eased in and out)."""
    t = np.asarray(t, np.float64)
    out = np.zeros((len(t), 2))
    if not len(t):
        return out
    limit = np.array([max_yaw, max_pitch])
    current, start = np.zeros(2), float(t[0])
    while start <= t[-1]:
        if rng.uniform() < 1 / 3:  # smooth pursuit about the current fixation
            length = rng.uniform(1.0, 2.0)
            f, amp, phase = rng.uniform(0.3, 0.7), rng.uniform(8.0, 15.0), rng.uniform(0, 2 * np.pi)
            direction = rng.normal(size=2)
            direction /= np.linalg.norm(direction)
            sel = (t >= start) & (t < start + length)
            u = t[sel] - start
            ease = _smooth_step(u / 0.3) * _smooth_step((length - u) / 0.3)
            offset = amp * ease[:, None] * (np.sin(2 * np.pi * f * u + phase) - np.sin(phase))[:, None] * direction
            out[sel] = np.clip(current + offset, -limit, limit)
        else:  # a saccade to a new target, then a fixation
            length = rng.uniform(0.3, 1.2)
            target = rng.uniform(-limit, limit)
            sel = (t >= start) & (t < start + length)
            u = t[sel] - start
            out[sel] = current + _smooth_step(u / saccade_s)[:, None] * (target - current)
            current = target
        start += length
    return out


def _draw_eyes(image: np.ndarray, face_depth: np.ndarray, eye_model, placed, gaze: np.ndarray, pose: np.ndarray,
               camera: np.ndarray) -> None:
    """Draw the eyeballs ``placed`` (:class:`fv_runtime.eyes.PlacedEyes`) turned by ``gaze [2]``
    (both eyes) into ``image [H, W, 3] uint8`` where they are nearer than ``face_depth``."""
    from fv_runtime.raster import rasterize
    from fv_runtime.render import render_texture

    h, w = image.shape[:2]
    vertices = placed.vertices(np.array([gaze, gaze]))
    for e in range(len(vertices)):
        tri_uv = eye_model.tri_uv if e == 0 else eye_model.tri_uv[:, ::-1]
        screen = model_to_screen(vertices[e], pose, camera).astype(np.float32)
        rgba = render_texture(screen, eye_model.triangles[e], w, h, eye_model.texture, eye_model.uv, tri_uv)
        depth = rasterize(screen, eye_model.triangles[e], w, h).depth
        on = (rgba[..., 3] > 0) & (depth < face_depth)
        image[on] = np.round(rgba[on, :3] * 0.85).astype(np.uint8)  # a little darker than the texture: shade


def make_talking_video(model, n_frames: int = 300, width: int = 640, height: int = 480, seed: int = 0,
                       fps: float = 30.0, yaw_amplitude: float = 40.0, pitch_amplitude: float = 10.0,
                       roll_amplitude: float = 5.0, period_s: float = 3.2, still_from: float = 0.7,
                       ease_s: float = 1.0, distance: float = 85.0, noise: float = 3.0,
                       sway: float = 2.0, eyes: bool = False) -> TalkingVideo:
    """Render a talking head (see the module's docstring) of ``model`` (a
    :class:`fv_runtime.model.FaceModel` whose bundle has an ARKit readout).

    Args:
        yaw_amplitude, pitch_amplitude, roll_amplitude: degrees; period_s: seconds per yaw cycle.
        still_from: the motion eases out from this fraction of the frames on (1: never still).
        ease_s: seconds of the ease-out; distance: model units from the camera to the face.
        sway: model units (cm) of the head's side-to-side sway (periods 5.3, 4.1 and 6.7 s in
            x, y and z).
        noise: standard deviation (8-bit levels) of the Gaussian camera noise.
        eyes: draw the bundle's eyeballs with a moving gaze (:func:`gaze_path`; held still on
            the still segment).

    Raises:
        ValueError: the bundle has no ARKit readout (or no eyes, with ``eyes``), or a bad size.
    """
    readout = readout_of(model.bundle)
    if readout is None:
        raise ValueError(f"bundle {model.bundle.root} has no ARKit readout to draw expressions with")
    if n_frames < 1 or width < 32 or height < 32:
        raise ValueError(f"need at least one frame of at least 32 x 32 pixels, got {n_frames} of {width} x {height}")
    rng = np.random.default_rng(seed)
    coeffs = model.random_coefficients(rng, 0.7)
    neutral = model.evaluate(coeffs["shape"], None, coeffs["tex"])
    readout_c = readout.coefficients(neutral.vertices)
    t = np.arange(n_frames) / fps
    t_still = still_from * n_frames / fps
    motion = 1.0 - _smooth_step((t - t_still) / ease_s)  # 1 while moving, 0 when still
    frozen = np.minimum(t, t_still + ease_s)  # the clock of the expression stops when still
    yaw = -yaw_amplitude * np.cos(2 * np.pi * t / period_s) * motion
    pitch = pitch_amplitude * np.sin(2 * np.pi * t / (1.7 * period_s) + 0.7) * motion
    roll = roll_amplitude * np.sin(2 * np.pi * t / (2.3 * period_s) + 1.9) * motion
    shift = sway * np.stack([np.sin(2 * np.pi * t / 5.3), 0.5 * np.sin(2 * np.pi * t / 4.1 + 1.0),
                             1.5 * np.sin(2 * np.pi * t / 6.7 + 2.0)], 1) * motion[:, None]
    weights = talking_weights(readout.names, frozen, rng).astype(np.float32)
    exps = (weights.astype(np.float64) @ readout_c).astype(np.float32)
    focal = 2.0 * max(width, height)
    camera = np.array([focal, width / 2, height / 2])
    centre = neutral.vertices.mean(axis=0)
    frames = np.empty((n_frames, height, width, 3), np.uint8)
    poses = np.zeros((n_frames, 6))
    background = np.full((height, width, 3), BACKGROUND_GREY, np.uint8)
    gaze = eye_model = placed = None
    if eyes:
        from fv_runtime.eyes import eye_model_of
        from fv_runtime.raster import rasterize

        eye_model = eye_model_of(model.bundle)
        if eye_model is None:
            raise ValueError(f"bundle {model.bundle.root} has no eyes to draw")
        placed = eye_model.place(neutral.vertices)
        gaze = gaze_path(frozen, np.random.default_rng([seed, 7]))  # its own stream: the rest is unchanged
    for i in range(n_frames):
        face = model.evaluate(coeffs["shape"], exps[i], coeffs["tex"])
        angles = np.radians([pitch[i], yaw[i], roll[i]])
        rot = euler_to_matrix(angles)
        poses[i, :3], poses[i, 3:] = angles, -rot @ centre + np.array([0.0, 0.0, -distance]) + shift[i]
        screen = model_to_screen(face.vertices, poses[i], camera)
        normals = (vertex_normals(face.vertices, model.triangles) @ rot.T).astype(np.float32)
        rgba = render_colours(screen.astype(np.float32), model.triangles, width, height,
                              np.clip(face.colours, 0, 1), normals=normals, light_dir=(0.3, 0.4, 1.0),
                              background=background)
        if eyes:
            face_depth = rasterize(screen.astype(np.float32), model.triangles, width, height).depth
            image = np.ascontiguousarray(rgba[..., :3])
            _draw_eyes(image, face_depth, eye_model, placed, gaze[i], poses[i], camera)
            rgba = image
        frames[i] = np.clip(rgba[..., :3] + rng.normal(0, noise, (height, width, 3)), 0, 255).astype(np.uint8)
    return TalkingVideo(frames, poses, exps, weights, coeffs["shape"], coeffs["tex"], camera, float(fps),
                        motion == 0, gaze)
