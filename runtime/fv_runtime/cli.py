"""The ``fv-runtime`` command line: ``fit``, ``track``, ``info``, ``sample`` and ``transfer``."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from . import __version__
from .bundle import load_bundle
from .config import ConfigError, SampleConfig
from .contract import BundleError
from .detect import NoFaceError
from .fit_config import IMPLS, STAGES, FitConfig
from .image_io import ImageError
from .logs import setup_logging
from .model import FaceModel, ParameterError
from .video_io import VideoError

log = logging.getLogger("fv_runtime")

USER_ERRORS = (BundleError, ConfigError, ParameterError, ImageError, NoFaceError, VideoError)
#: failures of one photo reported by their message alone: a bad photo, or its outputs could not be written
PHOTO_ERRORS = (ImageError, NoFaceError, ParameterError, OSError)
#: fit options on the command line: FitConfig field -> (type, metavar, help)
FIT_OPTIONS = {
    "landmark_iterations": (int, "N", "Adam steps of the landmark stage"),
    "photo_iterations": (int, "N", "Adam steps of the photometric stage (0 skips it)"),
    "render_size": (int, "PX", "side in pixels of the face crop the photometric stage renders"),
    "focal_factor": (float, "F", "focal length as a multiple of the photo's larger side (default: the bundle's)"),
    "w_depth": (float, "W", "weight of the landmarks' depth (MediaPipe z) relative to their 2-D position; 0 ignores it"),
    "seed": (int, "N", "seed of the pixel sampling and the starting detail codes"),
    "texture_size": (int, "PX", "side of the written UV texture"),
    "detail_iterations": (int, "N", "Adam steps of phase 2 (G_detail's z and noise; 0 skips it)"),
    "exp_iterations": (int, "N", "Adam steps of phase 3 (G_exp's z and noise; 0 skips it)"),
}


#: track options: (flag, type, metavar, help); the TrackConfig field is the flag's name
TRACK_OPTIONS = (
    ("--detect-every", int, "N", "also run the face detector every N frames while tracking (default 0: only when lost)"),
    ("--keyframes", int, "K", "frames the identity is fitted on, spread over yaw and pitch (default 5)"),
    ("--keyframe-window", int, "N", "pick the keyframes among the first N frames with a face (default 60)"),
    ("--frame-solver", str, "NAME", "what fits each frame's expression and pose: gauss-newton (default) or adam"),
    ("--frame-iterations", int, "N", "iterations of that fit (default 2 gauss-newton iterations, 10 adam steps)"),
    ("--fps", float, "F", "frames per second (default: the video's; a folder of frames: 30)"),
    ("--gaze-refine-every", int, "N", "refine the gaze photometrically every N-th frame with an open eye and "
                                      "calibrate the others' iris step on those (default 30; 0: the iris step alone)"),
)


def _add_bundle(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", metavar="DIR", default=None, help="bundle directory (default: the embedded model)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fv-runtime", description="fv: a 3D face model from one photo, on the CPU, without torch."
    )
    parser.add_argument("--version", action="version", version=f"fv-runtime {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("fit", help="fit the face model to photos: mesh, texture, parameters, preview")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="photo(s), or folders of photos")
    p.add_argument("-o", "--out", metavar="DIR", default="fv-out", help="output folder (default fv-out)")
    _add_bundle(p)
    p.add_argument("--all-faces", action="store_true", help="fit every face found (OUT/<stem>/face1, face2, ...)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON summary per face (or {image, error} per failed photo) to stdout")
    p.add_argument("--impl", choices=IMPLS, default=None, help="rasterizer: egl (default) or numpy")
    p.add_argument("--formats", default="obj,glb", metavar="LIST",
                   help="mesh formats, comma-separated: obj (+ mtl), glb (binary glTF 2.0) or both (default obj,glb)")
    p.add_argument("--stages", choices=STAGES, default=None,
                   help="how far to fit: base (phase 1), detail (+ G_detail) or exp (+ G_exp; default: all the bundle has)")
    p.add_argument("--no-refine", dest="refine_landmarks", action="store_false", default=None,
                   help="fit to MediaPipe's landmarks as they are, without the bundle's landmark refiner")
    p.add_argument("--no-gaze-photometric", dest="gaze_photometric", action="store_false", default=None,
                   help="the gaze from the iris model alone, without the photometric refinement (docs/eyes.md)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="fit on a Ray cluster (pip install fv[ray]; docs/ray.md): ADDRESS of its head, or none to "
                        "start a local one; resumable, failures in OUT/failures.json. Put it after the images")
    p.add_argument("--actors", type=int, default=None, metavar="N",
                   help="with --ray: fitting actors (default: the cluster's CPUs / --actor-cpus)")
    p.add_argument("--actor-cpus", type=int, default=1, metavar="C",
                   help="with --ray: CPUs (onnxruntime threads) per actor (default 1)")
    p.add_argument("--ray-cpus", type=int, default=None, metavar="N",
                   help="with --ray and no ADDRESS: CPUs of the local Ray instance (default: all)")
    p.add_argument("--same-person", action="store_true",
                   help="the photos show one person: fit one identity to all of them (OUT/identity/; docs/multi_view.md)")
    p.add_argument("--joint-iterations", type=int, default=None, metavar="N",
                   help="with --same-person: Adam steps of the joint stage (default 200)")
    defaults = FitConfig()
    for name, (kind, metavar, text) in FIT_OPTIONS.items():
        default = getattr(defaults, name)
        p.add_argument(f"--{name.replace('_', '-')}", type=kind, default=None, metavar=metavar,
                       help=f"{text} (default {default})" if default is not None else text)

    p = sub.add_parser("track", help="track a face through a video: per-frame pose, expression, ARKit weights, overlay")
    p.add_argument("source", metavar="VIDEO", help="a video file (anything OpenCV reads) or a folder of frames")
    p.add_argument("-o", "--out", metavar="DIR", required=True, help="output folder (docs/tracking.md)")
    _add_bundle(p)
    for flag, kind, metavar, text in TRACK_OPTIONS:
        p.add_argument(flag, type=kind, default=None, metavar=metavar, help=text)
    p.add_argument("--no-smooth", dest="smooth", action="store_false", default=None,
                   help="write the per-frame fits as they are, without the One-Euro filter")
    p.add_argument("--no-overlay", dest="overlay", action="store_false", default=None, help="do not write overlay.mp4")
    p.add_argument("--no-gaze", dest="gaze", action="store_false", default=None,
                   help="do not fit the gaze (params.jsonl without gaze, arkit.csv's eye angles 0)")
    p.add_argument("--gaze-photometric", dest="gaze_photometric", action="store_true", default=None,
                   help="refine each frame's gaze photometrically as fit does (more accurate, about 50 ms a frame)")
    p.add_argument("--no-refine", dest="refine_landmarks", action="store_false", default=None,
                   help="track MediaPipe's landmarks as they are, without the bundle's landmark refiner")
    p.add_argument("--impl", choices=IMPLS, default=None, help="rasterizer: egl (default) or numpy")

    p = sub.add_parser("info", help="print a bundle's dimensions, provenance and sizes")
    _add_bundle(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")

    p = sub.add_parser("sample", help="write random faces as OBJ (UVs, per-vertex colours)")
    _add_bundle(p)
    p.add_argument("-o", "--out", metavar="DIR", required=True, help="output directory")
    p.add_argument("-n", "--count", type=int, default=None, help="number of faces (default 1)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    p.add_argument("--scale", type=float, default=None, help="coefficient standard deviation (default 1)")
    p.add_argument("--neutral", action="store_true", default=None, help="neutral expression")
    p.add_argument("--details", type=int, default=None, metavar="K",
                   help="also K random detail codes over each face (needs a bundle with a detail model)")
    p = sub.add_parser("transfer", help="the details of one fit on the base face of another (needs a detail model)")
    p.add_argument("base_fit", metavar="BASE_FIT", help="fit folder (or its params.json) giving shape, expression, albedo")
    p.add_argument("detail_fit", metavar="DETAIL_FIT", help="fit folder (or its params.json) giving the detail codes")
    p.add_argument("-o", "--out", metavar="DIR", required=True, help="output folder (mesh_detail.obj, texture)")
    _add_bundle(p)
    return parser


def _cmd_transfer(args: argparse.Namespace) -> int:
    from .detail_control import transfer

    path = transfer(args.base_fit, args.detail_fit, args.out, args.bundle)
    log.info("wrote %s: the base of %s with the details of %s", path, args.base_fit, args.detail_fit)
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from .info import bundle_info, format_info

    bundle = load_bundle(args.bundle)
    bundle.check_graphs()
    info = bundle_info(bundle)
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


def _cmd_sample(args: argparse.Namespace) -> int:
    from .sample import write_samples

    config = SampleConfig.from_options(seed=args.seed, count=args.count, scale=args.scale, neutral=args.neutral,
                                       details=args.details)
    model = FaceModel.load(args.bundle)
    paths = write_samples(model, config, args.out)
    log.info("wrote %d face(s) to %s", len(paths), args.out)
    return 0


def _photo_error(exc: Exception) -> str:
    """What made one photo fail, in one line: the message of an expected failure
    (:data:`PHOTO_ERRORS`), else the exception's class name and its message."""
    if isinstance(exc, PHOTO_ERRORS):
        return str(exc)
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def fit_options(args: argparse.Namespace) -> tuple[FitConfig, tuple[str, ...]]:
    """The :class:`FitConfig` and the mesh formats of ``fit``'s options (raises ConfigError)."""
    from .fit_outputs import check_formats

    config = FitConfig.from_options(impl=args.impl, refine_landmarks=args.refine_landmarks, stages=args.stages,
                                    gaze_photometric=args.gaze_photometric,
                                    **{k: getattr(args, k) for k in FIT_OPTIONS})
    try:
        formats = check_formats(f.strip() for f in args.formats.split(",") if f.strip())
    except ValueError as exc:
        raise ConfigError(f"--formats: {exc}") from None
    return config, formats


def report_face(face, as_json: bool) -> None:
    """Log one written face (:class:`~fv_runtime.fit_job.FittedFace`): its quality warnings and a
    summary line; with ``as_json`` also print its JSON summary to stdout."""
    result, name = face.result, face.result.image_name
    stages = ", ".join(f"{s.name} {s.loss_start:.4g} -> {s.loss_end:.4g}" for s in result.stages)
    for warning in face.quality["warnings"]:
        log.warning("%s: %s", name, warning)
    log.info("%s: wrote %s (landmark error %.2f px; %s; %.2f s)", name, face.directory, result.landmark_error(),
             stages, sum(result.timings.values()))
    if as_json:
        print(json.dumps(face_summary(face)), flush=True)


def face_summary(face) -> dict:
    """The JSON summary ``fit --json`` prints for one written face."""
    return {**face.result.summary(), "quality": face.quality, "output": str(face.directory)}


def _cmd_fit(args: argparse.Namespace) -> int:
    """Fit every photo. One photo's failure (any :class:`Exception` but a bundle or configuration
    error or a closed stdout, which stop the run) is reported on its own line (and as a JSON
    ``{"image", "error"}`` line with ``--json``), leaves no output of that photo, and the next
    photo is fitted; the status is 1 when any photo failed."""
    from pathlib import Path

    from .fit_job import fit_photo
    from .fitting import Fitter
    from .image_io import expand_inputs, unique_stems
    from .progress import FitProgress

    config, formats = fit_options(args)
    if args.ray is not None:
        from .batch import run_batch

        return run_batch(args, config, formats)
    if args.same_person:
        from .multi_view_outputs import run_same_person

        return run_same_person(args, config, formats)
    paths = expand_inputs(args.images)
    fitter = Fitter(args.bundle, config)
    out_root = Path(args.out)
    failures = 0
    for path, stem in zip(paths, unique_stems(paths)):
        try:
            progress = FitProgress(path.name, enabled=not args.quiet)
            try:
                faces, _ = fit_photo(fitter, path, out_root / stem, formats, args.all_faces, progress)
            finally:
                progress.close()
        except (BundleError, ConfigError, BrokenPipeError):
            raise  # the same for every photo (or the reader went away): the whole run stops
        except Exception as exc:  # this photo failed (KeyboardInterrupt still stops the run)
            failures += 1
            message = _photo_error(exc)
            if isinstance(exc, PHOTO_ERRORS):  # their messages mostly name the file already
                log.error("fv-runtime fit: %s", message if str(path) in message else f"{path}: {message}")
            else:  # a bug or an unforeseen failure: the traceback only with -v
                verbose = log.isEnabledFor(logging.DEBUG)
                log.error("fv-runtime fit: %s: %s%s", path, message, "" if verbose else " (-v logs the traceback)")
                log.debug("fv-runtime fit: %s: traceback of the %s", path, type(exc).__name__, exc_info=True)
            if args.json:
                print(json.dumps({"image": str(path), "error": message}), flush=True)
            continue
        for face in faces:
            report_face(face, args.json)
    if failures:
        log.error("fv-runtime fit: %d of %d image(s) failed", failures, len(paths))
    return 1 if failures else 0


def _cmd_track(args: argparse.Namespace) -> int:
    from .fitting import Fitter
    from .progress import TrackProgress
    from .track import Tracker
    from .track_config import TrackConfig
    from .video_io import open_frames

    config = TrackConfig.from_options(smooth=args.smooth, overlay=args.overlay, gaze=args.gaze,
                                      gaze_photometric=args.gaze_photometric,
                                      **{f[2:].replace("-", "_"): getattr(args, f[2:].replace("-", "_"))
                                         for f, *_ in TRACK_OPTIONS})
    fitter = Fitter(args.bundle, FitConfig.from_options(stages="base", impl=args.impl,
                                                        refine_landmarks=args.refine_landmarks))
    source = open_frames(args.source, config.fps)
    progress = TrackProgress(source.name, enabled=not args.quiet)
    try:
        Tracker(fitter, config, progress).run(source, args.out)
    finally:
        progress.close()
    return 0


COMMANDS = {"fit": _cmd_fit, "track": _cmd_track, "info": _cmd_info, "sample": _cmd_sample, "transfer": _cmd_transfer}


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 a user-caused failure, 2 bad usage, 130
    interrupted by Ctrl-C / SIGINT: the output being written is discarded, earlier ones stay)."""
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    try:
        return COMMANDS[args.command](args)
    except USER_ERRORS as exc:
        log.error("fv-runtime %s: error: %s", args.command, exc)
        return 1
    except BrokenPipeError:  # the reader went away (``fv-runtime info | head``): not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:
        log.error("fv-runtime %s: error: %s", args.command, exc)
        return 1
    except KeyboardInterrupt:
        log.error("fv-runtime %s: interrupted; the unfinished output was discarded", args.command)
        return 130


if __name__ == "__main__":
    sys.exit(main())
