"""The ``fv-export`` command line. ``fv-export base MODEL.npz -o BUNDLE``,
``fv-export faceverse MODEL.npy -o BUNDLE``, ``fv-export refiner REFINER.pt --bundle BUNDLE``,
``fv-export grad-graphs --bundle BUNDLE``, ``fv-export detail --bundle BUNDLE ...``, ``fv-export arkit --bundle
BUNDLE --prior ICT_DIR``, ``fv-export iris --bundle BUNDLE --mediapipe DIR``, ``fv-export eyes --bundle BUNDLE
--prior ICT_DIR``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from fv_runtime.contract import MANIFEST_NAME, BundleError
from fv_runtime.logs import setup_logging

from .base_model_file import BaseModelArrays, ModelFileError
from .bundle_writer import write_base_bundle
from .detail_networks import NetConfigError
from .onnx_graphs import ExportError

log = logging.getLogger("fv_export")


def _bundle_command(sub, name: str, help_text: str, model_help: str) -> argparse.ArgumentParser:
    """A subcommand that reads one model file and writes a bundle: the arguments they share."""
    p = sub.add_parser(name, help=help_text)
    p.add_argument("model", type=Path, help=model_help)
    p.add_argument("-o", "--out", type=Path, required=True, help="bundle directory to write")
    p.add_argument("--force", action="store_true", help="replace an existing directory that is not a bundle")
    p.add_argument("--seed", type=int, default=0, help="seed of the parity and storage checks (default 0)")
    return p


def _check_out(args: argparse.Namespace) -> Path:
    """The bundle directory to write; refuses a non-empty non-bundle directory without ``--force``."""
    out = args.out
    if out.exists() and any(out.iterdir()) and not (out / MANIFEST_NAME).is_file() and not args.force:
        raise ExportError(f"{out} exists and is not a bundle; pass --force to replace it")
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fv-export", description="Export fv models to ONNX bundles.")
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    p = _bundle_command(sub, "base", "bundle a base model file written by fv-train base", "base model file (.npz)")
    p.add_argument("--mediapipe", type=Path, default=None, metavar="DIR",
                   help="folder of the MediaPipe .tflite models and LICENSE: adds the face detector and landmark "
                        "model (needs a model with a landmark embedding, see fv-train embed)")
    p = _bundle_command(sub, "faceverse", "bundle a FaceVerse model file (.npy, versions 0 to 4) from its authors",
                        "FaceVerse model file (.npy)")
    p.add_argument("--unit-cm", type=float, default=None, metavar="CM",
                   help="centimetres per unit of the file (default: the power of ten that puts the file's outer eye "
                        "corners 6-14 cm apart; without landmarks by version, 0.1 for v3/v4, 10 for v0-v2)")
    p.add_argument("--mediapipe", type=Path, default=None, metavar="DIR",
                   help="folder of the MediaPipe .tflite models and LICENSE: adds the face detector and landmark "
                        "model (needs a file with MediaPipe keypoints: FaceVerse v3 or v4)")
    p = sub.add_parser("refiner", help="add a trained landmark refiner (fv-train refiner) to a bundle")
    p.add_argument("weights", type=Path, help="refiner weights (refiner.pt of fv-train refiner)")
    p.add_argument("--bundle", type=Path, required=True, help="bundle directory to add it to (in place)")
    p = sub.add_parser("grad-graphs", help="trace a bundle's gradient graphs again with this exporter's losses "
                                           "(in place; for bundles written by an older fv)")
    p.add_argument("--bundle", type=Path, required=True, help="bundle directory (in place)")
    p.add_argument("--seed", type=int, default=0, help="seed of the autograd parity check (default 0)")
    p = sub.add_parser("detail", help="add trained detail generators (fv-train detail / exp) to a bundle")
    p.add_argument("--bundle", type=Path, required=True, help="bundle directory to add them to (in place)")
    p.add_argument("--detail", type=Path, default=None, metavar="GENERATOR",
                   help="G_detail: generator.pt of an fv-train detail run")
    p.add_argument("--exp", type=Path, default=None, metavar="GENERATOR", help="G_exp: generator.pt of an fv-train exp run")
    p.add_argument("--seed", type=int, default=0, help="seed of the parity checks against torch (default 0)")
    p.add_argument("--remove", action="store_true",
                   help="take the detail model out of the bundle instead (a base-model-only bundle, about 14.5 MB smaller)")
    p.add_argument("--step-graphs", action="store_true",
                   help="only trace the fused phase-2/3 step graphs (contract 1.5) from the generators already in the "
                        "bundle (for a bundle exported before them)")
    p = sub.add_parser("arkit", help="add the ARKit blendshape readout (ICT FaceKit's ARKit-named expression shapes "
                                     "in the bundle's expression space) to a bundle")
    p.add_argument("--bundle", type=Path, required=True, help="bundle directory to add it to (in place)")
    p.add_argument("--prior", type=Path, required=True, metavar="DIR",
                   help="ICT FaceKit Light folder (its ict_face_model.npz), the prior the bundle's model was built from")
    p = sub.add_parser("iris", help="add MediaPipe's iris landmark model (converted to ONNX) to a bundle")
    p.add_argument("--bundle", type=Path, required=True, help="bundle directory to add it to (in place)")
    p.add_argument("--mediapipe", type=Path, required=True, metavar="DIR", help="folder with iris_landmark.tflite")
    p = sub.add_parser("eyes", help="add ICT FaceKit's eyeballs (placed by the identity, a procedural texture) to a bundle")
    p.add_argument("--bundle", type=Path, required=True, help="bundle directory to add them to (in place)")
    p.add_argument("--prior", type=Path, required=True, metavar="DIR",
                   help="ICT FaceKit Light folder (neutral.obj, ict_face_model.npz), the prior the bundle's model was built from")
    return parser


def _cmd_iris(args: argparse.Namespace) -> int:
    from .eye_bundle import add_iris_model

    add_iris_model(args.bundle, args.mediapipe)  # logs what it added
    return 0


def _cmd_eyes(args: argparse.Namespace) -> int:
    from .eye_bundle import add_eyes_from_prior

    add_eyes_from_prior(args.bundle, args.prior)  # logs what it added
    return 0


def _cmd_arkit(args: argparse.Namespace) -> int:
    from .arkit_bundle import add_arkit_from_prior

    add_arkit_from_prior(args.bundle, args.prior)  # logs what it added
    return 0


def _cmd_detail(args: argparse.Namespace) -> int:
    from .detail_bundle import add_detail_model, add_step_graphs, remove_detail_model

    files = {k: v for k, v in (("detail", args.detail), ("exp", args.exp)) if v is not None}
    if args.step_graphs:
        if files or args.remove:
            raise ExportError("--step-graphs takes no generators and no --remove")
        add_step_graphs(args.bundle, seed=args.seed)  # logs what it added and the parity errors
        return 0
    if args.remove:
        if files:
            raise ExportError("--remove takes no generators")
        gone = remove_detail_model(args.bundle)
        if gone:
            log.info("removed the detail model from %s (%d files)", args.bundle, len(gone))
        else:
            log.info("%s has no detail model: left as it was", args.bundle)
        return 0
    if not files:
        raise ExportError("give --detail GENERATOR, --exp GENERATOR or both")
    add_detail_model(args.bundle, files, seed=args.seed)  # logs what it added and the parity errors
    return 0


def _cmd_grad_graphs(args: argparse.Namespace) -> int:
    from .fit_bundle import retrace_grad_graphs

    names = retrace_grad_graphs(args.bundle, seed=args.seed)
    log.info("traced %s again in %s", ", ".join(names), args.bundle)
    return 0


def _cmd_refiner(args: argparse.Namespace) -> int:
    from .refiner_graph import add_refiner_graph, load_refiner

    net, report = load_refiner(args.weights)
    keep = ("n_train", "n_val", "val_detected_weighted", "data", "train")
    provenance = {k: report[k] for k in keep if k in report}
    if report.get("epochs"):
        provenance["val_refined_weighted"] = report["epochs"][-1]["val_refined_weighted"]
    add_refiner_graph(net, args.bundle, provenance=provenance)
    log.info("added the landmark refiner of %s to %s", args.weights, args.bundle)
    return 0


def _cmd_base(args: argparse.Namespace) -> int:
    out = _check_out(args)
    model = BaseModelArrays.load(args.model)
    write_base_bundle(model, out, seed=args.seed, mediapipe_dir=args.mediapipe)
    log.info("wrote bundle %s (dims %s)", out, model.dims())
    return 0


def _cmd_faceverse(args: argparse.Namespace) -> int:
    from .faceverse_import import import_faceverse

    out = _check_out(args)
    model = import_faceverse(args.model, unit_cm=args.unit_cm)
    if args.mediapipe is not None and not model.has_embedding:
        raise ExportError(f"{model.meta['name']} has no MediaPipe keypoints (only FaceVerse v3 and v4 do): "
                          "drop --mediapipe to write a bundle without fitting graphs")
    write_base_bundle(model, out, seed=args.seed, mediapipe_dir=args.mediapipe)
    if model.has_embedding:
        what = "with fitting graphs" + (" and detectors" if args.mediapipe is not None else
                                        " (no detectors: pass --mediapipe DIR for fv-runtime fit)")
    else:
        what = "without fitting graphs (the file has no MediaPipe keypoints: fv-runtime fit cannot use it)"
    log.info("wrote bundle %s from %s (dims %s) %s", out, model.meta["name"], model.dims(), what)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        return {"base": _cmd_base, "faceverse": _cmd_faceverse, "refiner": _cmd_refiner,
                "grad-graphs": _cmd_grad_graphs, "detail": _cmd_detail, "arkit": _cmd_arkit,
                "iris": _cmd_iris, "eyes": _cmd_eyes}[args.command](args)
    except (ModelFileError, ExportError, BundleError, OSError, NetConfigError) as exc:
        log.error("fv-export %s: error: %s", args.command, exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
