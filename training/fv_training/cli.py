"""The ``fv-train`` command line.

``fv-train base``: build the PCA base model file; ``fv-train embed``: add the 468-point
MediaPipe landmark embedding to it (needed for fitting bundles).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np
from fv_export.base_model_file import ModelFileError
from fv_runtime.logs import setup_logging

from .base_model import BaseBuildConfig, BuildConfigError, build_base_model
from .ict_prior import PriorError, load_face_prior
from .landmark_embedding import EmbeddingError

log = logging.getLogger("fv_training")

DEFAULT_PRIOR = Path("../shared/data/ict-facekit-light")
DEFAULT_MEDIAPIPE = Path("../shared/data/mediapipe")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fv-train", description="Train fv models (needs torch).")
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    p = sub.add_parser("base", help="build the PCA base model (shape, expression, texture)")
    p.add_argument("--prior", type=Path, default=DEFAULT_PRIOR,
                   help=f"ICT FaceKit Light directory (default {DEFAULT_PRIOR})")
    p.add_argument("-o", "--out", type=Path, required=True, help="output model file (.npz)")
    for name, default in BaseBuildConfig.__dataclass_fields__.items():
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=None,
                       help=f"(default {default.default})")
    p = sub.add_parser("embed", help="add the 468-point landmark embedding to a base model file")
    p.add_argument("model", type=Path, help="base model file (.npz), rewritten in place unless -o")
    p.add_argument("--mediapipe", type=Path, default=DEFAULT_MEDIAPIPE,
                   help=f"folder with the MediaPipe .tflite models (default {DEFAULT_MEDIAPIPE})")
    p.add_argument("-o", "--out", type=Path, default=None, help="output model file (default: the input)")
    return parser


def _save(model, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    model.save(tmp)
    tmp.replace(out)


def _cmd_embed(args: argparse.Namespace) -> int:
    from fv_export.base_model_file import BaseModelArrays

    from .landmark_embedding import embed_model

    t0 = time.perf_counter()
    model = embed_model(BaseModelArrays.load(args.model), args.mediapipe)
    out = args.out or args.model
    _save(model, out)
    w = model.lm_weight
    log.info("wrote %s: %d landmarks, median weight %.3f, %d unused, in %.1f s", out, len(w),
             float(np.median(w)), int((w == 0).sum()), time.perf_counter() - t0)
    return 0


def _cmd_base(args: argparse.Namespace) -> int:
    options = {k: getattr(args, k) for k in BaseBuildConfig.__dataclass_fields__}
    config = BaseBuildConfig.from_options(**options)
    if args.out.suffix != ".npz":
        raise BuildConfigError(f"output {args.out} must end in .npz")
    t0 = time.perf_counter()
    prior = load_face_prior(args.prior)
    model = build_base_model(prior, config)
    _save(model, args.out)
    for basis, table in model.meta["explained_variance"].items():
        log.info("explained variance %-5s %s", basis, ", ".join(f"{k}: {100 * v:.2f}%" for k, v in table))
    log.info("wrote %s (dims %s) in %.1f s", args.out, model.dims(), time.perf_counter() - t0)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        return {"base": _cmd_base, "embed": _cmd_embed}[args.command](args)
    except (BuildConfigError, PriorError, ModelFileError, OSError, EmbeddingError) as exc:
        log.error("fv-train %s: error: %s", args.command, exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
