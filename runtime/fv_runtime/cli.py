"""The ``fv-runtime`` command line: ``info`` and ``sample`` (``fit`` comes with fitting)."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from . import __version__
from .bundle import load_bundle
from .config import ConfigError, SampleConfig
from .logs import setup_logging
from .contract import BundleError
from .model import FaceModel, ParameterError

log = logging.getLogger("fv_runtime")

USER_ERRORS = (BundleError, ConfigError, ParameterError)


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
    return parser


def _cmd_info(args: argparse.Namespace) -> int:
    from .info import bundle_info, format_info

    bundle = load_bundle(args.bundle)
    bundle.check_graphs()
    info = bundle_info(bundle)
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


def _cmd_sample(args: argparse.Namespace) -> int:
    from .sample import write_samples

    config = SampleConfig.from_options(seed=args.seed, count=args.count, scale=args.scale, neutral=args.neutral)
    model = FaceModel.load(args.bundle)
    paths = write_samples(model, config, args.out)
    log.info("wrote %d face(s) to %s", len(paths), args.out)
    return 0


COMMANDS = {"info": _cmd_info, "sample": _cmd_sample}


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 a user-caused failure, 2 bad usage)."""
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    try:
        return COMMANDS[args.command](args)
    except USER_ERRORS as exc:
        log.error("fv-runtime %s: error: %s", args.command, exc)
        return 1
    except OSError as exc:
        log.error("fv-runtime %s: error: %s", args.command, exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
