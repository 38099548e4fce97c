"""The ``fv-train`` command line. ``fv-train base``: build the PCA base model file."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from fv_export.base_model_file import ModelFileError
from fv_runtime.logs import setup_logging

from .base_model import BaseBuildConfig, BuildConfigError, build_base_model
from .ict_prior import PriorError, load_face_prior

log = logging.getLogger("fv_training")

DEFAULT_PRIOR = Path("../shared/data/ict-facekit-light")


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
    return parser


def _cmd_base(args: argparse.Namespace) -> int:
    options = {k: getattr(args, k) for k in BaseBuildConfig.__dataclass_fields__}
    config = BaseBuildConfig.from_options(**options)
    if args.out.suffix != ".npz":
        raise BuildConfigError(f"output {args.out} must end in .npz")
    t0 = time.perf_counter()
    prior = load_face_prior(args.prior)
    model = build_base_model(prior, config)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    model.save(tmp)
    tmp.replace(args.out)
    for basis, table in model.meta["explained_variance"].items():
        log.info("explained variance %-5s %s", basis, ", ".join(f"{k}: {100 * v:.2f}%" for k, v in table))
    log.info("wrote %s (dims %s) in %.1f s", args.out, model.dims(), time.perf_counter() - t0)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        return {"base": _cmd_base}[args.command](args)
    except (BuildConfigError, PriorError, ModelFileError, OSError) as exc:
        log.error("fv-train %s: error: %s", args.command, exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
