"""The ``fv-train`` command line.

- ``fv-train base``: build the PCA base model file (from the ICT prior, or
  ``--from-registered`` from a registered hybrid dataset: the paper's model);
- ``fv-train embed``: add the 468-point MediaPipe landmark embedding to it (needed for
  fitting bundles);
- ``fv-train synth coarse|detailed``: synthesize the hybrid dataset (resumable);
- ``fv-train register``: register the template to a dataset or to the user's own scans;
- ``fv-train refiner``: train the landmark refiner on synthetic photos (``fv-export refiner``
  adds it to a bundle).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np
from fv_export.base_model_file import ModelFileError
from fv_runtime.batch import check_address
from fv_runtime.logs import setup_logging

from .ray_pool import add_ray_option
from .models.base_model import BaseBuildConfig, BuildConfigError, build_base_model
from .synth.coarse_capture import CoarseConfig, CoarseConfigError
from .synth.detailed_scan import DetailedConfig, DetailedConfigError
from .synth.hybrid_dataset import DatasetError
from .models.ict_prior import PriorError, load_face_prior
from .models.landmark_embedding import EmbeddingError
from .refiner.landmark_refiner import RefinerTrainConfig
from .models.paper_base_model import PaperBaseConfig, PaperBaseError
from .refiner.refiner_data import RefinerDataConfig
from .registration import RegisterConfig, RegistrationError

log = logging.getLogger("fv_training")

DEFAULT_PRIOR = Path("../shared/data/ict-facekit-light")
DEFAULT_MEDIAPIPE = Path("../shared/data/mediapipe")


def add_dataclass_options(parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = ()) -> None:
    """One ``--field-name`` option per scalar field of the dataclass ``cls`` (default ``None`` =
    not given; the dataclass's own default applies). Booleans take ``yes``/``no``."""
    import dataclasses

    def boolean(text: str) -> bool:
        if text.lower() in ("1", "yes", "true", "on"):
            return True
        if text.lower() in ("0", "no", "false", "off"):
            return False
        raise argparse.ArgumentTypeError(f"expected yes or no, got {text!r}")

    docs = attribute_docs(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or isinstance(f.default, (tuple, list)) or f.default is dataclasses.MISSING:
            continue
        kind = {bool: boolean, int: int, float: float, str: str}[type(f.default)]
        text = docs.get(f.name, "").replace("%", "%%")
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind, default=None,
                            help=f"{text} (default {f.default})".lstrip())


def attribute_docs(cls) -> dict[str, str]:
    """``{field: description}`` from the ``Attributes:`` section of ``cls``'s docstring (entries
    ``name: text`` or ``a, b: text``, continued on more indented lines), markup stripped."""
    import inspect
    import re

    lines = inspect.cleandoc(cls.__doc__ or "").splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:") + 1
    except StopIteration:
        return {}
    docs: dict[str, str] = {}
    names: list[str] = []
    indent = None
    for line in lines[start:]:
        if not line.strip():
            continue
        level = len(line) - len(line.lstrip())
        indent = level if indent is None else indent
        if level < indent:
            break
        entry = re.match(r"\s*([a-z_0-9]+(?:, [a-z_0-9]+)*):\s*(.*)", line) if level == indent else None
        if entry:
            names = entry.group(1).split(", ")
            for n in names:
                docs[n] = entry.group(2)
        else:
            for n in names:
                docs[n] += " " + line.strip()
    return {k: re.sub(r":\w+:`~?([^`]+)`|``([^`]+)``", lambda m: m.group(1) or m.group(2), v).strip()
            for k, v in docs.items()}


def _options(args: argparse.Namespace, cls) -> dict:
    import dataclasses

    return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fv-train", description="Train fv models (needs torch).")
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    p = sub.add_parser("base", help="build the PCA base model (shape, expression, texture)")
    p.add_argument("--prior", type=Path, default=DEFAULT_PRIOR,
                   help=f"ICT FaceKit Light directory (default {DEFAULT_PRIOR})")
    p.add_argument("-o", "--out", type=Path, required=True, help="output model file (.npz)")
    p.add_argument("--from-registered", nargs=2, type=Path, metavar=("COARSE_REG", "DETAILED_REG"),
                   help="build the paper's model from registered coarse and detailed datasets "
                        "(fv-train register) instead of sampling the ICT prior")
    p.add_argument("--ablation", action="store_true",
                   help="with --from-registered: the 'w/o coarse' model (shape from the detailed set only)")
    add_dataclass_options(p, BaseBuildConfig)
    add_dataclass_options(p, PaperBaseConfig, skip=("n_tex", "n_exp"))  # shared with the ICT build
    p = sub.add_parser("embed", help="add the 468-point landmark embedding to a base model file")
    p.add_argument("model", type=Path, help="base model file (.npz), rewritten in place unless -o")
    p.add_argument("--mediapipe", type=Path, default=DEFAULT_MEDIAPIPE,
                   help=f"folder with the MediaPipe .tflite models (default {DEFAULT_MEDIAPIPE})")
    p.add_argument("-o", "--out", type=Path, default=None, help="output model file (default: the input)")

    p = sub.add_parser("synth", help="synthesize the hybrid dataset (resumable: rerun to continue)")
    synth = p.add_subparsers(dest="dataset", metavar="DATASET")
    synth.required = True
    for name, cls, what in (("coarse", CoarseConfig, "neutral RGB-D captures fused into point clouds"),
                            ("detailed", DetailedConfig, "dense scans in 21 expressions")):
        q = synth.add_parser(name, help=what)
        q.add_argument("-o", "--out", type=Path, required=True, help="dataset folder")
        q.add_argument("--prior", type=Path, default=DEFAULT_PRIOR,
                       help=f"ICT FaceKit Light directory (default {DEFAULT_PRIOR})")
        add_ray_option(q)
        add_dataclass_options(q, cls)

    p = sub.add_parser("register", help="register the template to a dataset or to your own scans")
    p.add_argument("inputs", type=Path, nargs="+", metavar="INPUT",
                   help="a coarse or detailed dataset folder, or scan files (PLY, OBJ, OFF, STL)")
    p.add_argument("-o", "--out", type=Path, required=True, help="registered dataset folder")
    p.add_argument("--bundle", type=Path, default=None,
                   help="bundle with the template, its landmark embedding and the face detector "
                        "(default: the embedded default bundle)")
    p.add_argument("--landmarks", type=Path, nargs="+", default=None,
                   help="for scan files: one landmark file per scan (468 MediaPipe or 68 Multi-PIE "
                        "points, x y z per line or a JSON list), in the scan's frame")
    p.add_argument("--workers", type=int, default=1, help="processes registering in parallel (default 1)")
    add_ray_option(p)
    p.add_argument("--limit", type=int, default=None, help="register only the first N samples of a dataset")
    add_dataclass_options(p, RegisterConfig)

    p = sub.add_parser("refiner", help="train the landmark refiner on synthetic photos (resumable data)")
    p.add_argument("-o", "--out", type=Path, required=True,
                   help="folder of the data shards (data/), the weights (refiner.pt) and report.json")
    p.add_argument("--prior", type=Path, default=DEFAULT_PRIOR,
                   help=f"ICT FaceKit Light directory (default {DEFAULT_PRIOR})")
    p.add_argument("--bundle", type=Path, default=None,
                   help="bundle whose detector and landmark embedding it learns (default: the embedded one)")
    add_dataclass_options(p, RefinerDataConfig)
    add_dataclass_options(p, RefinerTrainConfig, skip=("seed",))
    _add_detail_parsers(sub)
    return parser


def _add_detail_parsers(sub) -> None:
    """``detail-data``, ``detail`` and ``exp``: the detail model's data and its two generators."""
    from .detail.config import PRESETS, TrainConfig
    from .detail.data import DetailDataConfig
    from .detail.registration_data import RegistrationSourceConfig

    p = sub.add_parser("detail-data", help="UV maps of base fits and detailed faces for the detail model (resumable); "
                       "--source registration builds them from fv-train register's output")
    p.add_argument("-o", "--out", type=Path, required=True, help="data folder")
    p.add_argument("--prior", type=Path, default=DEFAULT_PRIOR,
                   help=f"ICT FaceKit Light directory (default {DEFAULT_PRIOR})")
    p.add_argument("--bundle", type=Path, default=None, help="bundle whose model and UVs the maps use (default: embedded)")
    add_dataclass_options(p, DetailDataConfig)
    add_dataclass_options(p, RegistrationSourceConfig)
    for name, what in (("detail", "train G_detail (base maps -> detailed geometry and texture)"),
                       ("exp", "train G_exp (detailed neutral + base expression -> refined expression geometry)")):
        q = sub.add_parser(name, help=what + "; resumable")
        q.add_argument("data", type=Path, help="data folder (fv-train detail-data)")
        q.add_argument("-o", "--out", type=Path, required=True, help="run folder (checkpoint, log, sample grids)")
        q.add_argument("--config", dest="preset", choices=sorted(PRESETS), default=None,
                       help="network size: tiny (tests), cpu (default; about two hours on 2 cores), full (GPUs)")
        q.add_argument("--device", default="cpu", help="torch device (default cpu; cuda with torchrun: one per process)")
        add_dataclass_options(q, TrainConfig, skip=("kind", "preset", "resolution"))


def _cmd_detail_data(args: argparse.Namespace) -> int:
    from fv_runtime.bundle import load_bundle

    from .detail.data import DetailDataConfig, DetailDataError, build_detail_data
    from .detail.registration_data import RegistrationSourceConfig, build_registration_data

    config = DetailDataConfig(**{k: v for k, v in _options(args, DetailDataConfig).items() if v is not None})
    source = RegistrationSourceConfig(**{k: v for k, v in _options(args, RegistrationSourceConfig).items()
                                         if v is not None})
    t0 = time.perf_counter()

    def progress(what, done, total):
        log.info("detail data: %d / %d %s (%.0f s)", done, total, what, time.perf_counter() - t0)

    if config.source == "registration":
        out = build_registration_data(args.out, load_bundle(args.bundle), config, source, progress)
    elif source.given():
        raise DetailDataError(f"{', '.join(source.given())} go(es) with --source registration")
    else:
        out = build_detail_data(args.out, load_face_prior(args.prior), load_bundle(args.bundle), config, progress)
    log.info("wrote %s in %.1f s", out, time.perf_counter() - t0)
    return 0


def _cmd_train_generator(args: argparse.Namespace) -> int:
    import json

    from .detail.config import TrainConfig
    from .detail.data import MANIFEST, DetailDataError
    from .detail.train import train

    manifest = args.data / MANIFEST
    if not manifest.is_file():
        raise DetailDataError(f"{args.data} is not a detail data folder (no {MANIFEST}); build it with fv-train detail-data")
    resolution = json.loads(manifest.read_text(encoding="utf-8"))["config"]["resolution"]
    options = {**_options(args, TrainConfig), "kind": args.command, "preset": args.preset, "resolution": resolution}
    config = TrainConfig.from_options(**options)
    t0 = time.perf_counter()
    last = [0.0]

    def progress(step, total, rate):
        if time.perf_counter() - last[0] > 30 or step == total:
            last[0] = time.perf_counter()
            log.info("%s: step %d / %d, %.2f steps/s", args.command, step, total, rate)

    trainer = train(config, args.data, args.out, args.device, progress)
    log.info("trained %s to step %d in %s (%.1f s)", args.command, trainer.step, args.out, time.perf_counter() - t0)
    return 0


def _save(model, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    model.save(tmp)
    tmp.replace(out)


def _cmd_embed(args: argparse.Namespace) -> int:
    from fv_export.base_model_file import BaseModelArrays

    from .models.landmark_embedding import embed_model

    t0 = time.perf_counter()
    model = embed_model(BaseModelArrays.load(args.model), args.mediapipe)
    out = args.out or args.model
    _save(model, out)
    w = model.lm_weight
    log.info("wrote %s: %d landmarks, median weight %.3f, %d unused, in %.1f s", out, len(w),
             float(np.median(w)), int((w == 0).sum()), time.perf_counter() - t0)
    return 0


def _cmd_base(args: argparse.Namespace) -> int:
    if args.out.suffix != ".npz":
        raise BuildConfigError(f"output {args.out} must end in .npz")
    if args.ablation and not args.from_registered:
        raise BuildConfigError("--ablation needs --from-registered")
    t0 = time.perf_counter()
    prior = load_face_prior(args.prior)
    if args.from_registered:
        from .synth.hybrid_dataset import open_dataset
        from .models.paper_base_model import build_paper_base_model

        config = PaperBaseConfig.from_options(**_options(args, PaperBaseConfig))
        coarse, detailed = (open_dataset(d, "registered") for d in args.from_registered)
        model = build_paper_base_model(coarse, detailed, prior, config, ablation=args.ablation)
    else:
        model = build_base_model(prior, BaseBuildConfig.from_options(**_options(args, BaseBuildConfig)))
    _save(model, args.out)
    for basis, table in model.meta["explained_variance"].items():
        log.info("explained variance %-5s %s", basis, ", ".join(f"{k}: {100 * v:.2f}%" for k, v in table))
    log.info("wrote %s (dims %s) in %.1f s", args.out, model.dims(), time.perf_counter() - t0)
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    if args.ray:
        check_address(args.ray)
    if args.dataset == "coarse":
        from .synth.coarse_capture import synth_coarse as synth

        config = CoarseConfig.from_options(**_options(args, CoarseConfig))
    else:
        from .synth.detailed_scan import synth_detailed as synth

        config = DetailedConfig.from_options(**_options(args, DetailedConfig))
    stats = synth(args.out, load_face_prior(args.prior), config, ray_address=args.ray)
    log.info("%s dataset %s: %d samples (%d written now, %d already there) in %.1f s", args.dataset, args.out,
             stats["total"], stats["written"], stats["skipped"], stats["seconds"])
    return 0


def _cmd_register(args: argparse.Namespace) -> int:
    from .registration import register_dataset, register_scan_files

    if not args.verbose:  # one detector line per frame and view would drown the progress lines
        logging.getLogger("fv_runtime.detect").setLevel(logging.WARNING)
    config = RegisterConfig.from_options(**_options(args, RegisterConfig))
    if args.ray:
        check_address(args.ray)
    if args.workers < 1:
        raise RegistrationError(f"--workers must be at least 1, got {args.workers}")
    if len(args.inputs) == 1 and args.inputs[0].is_dir():
        if args.landmarks:
            raise RegistrationError("--landmarks goes with scan files, not with a dataset folder")
        summary = register_dataset(args.inputs[0], args.out, config, args.bundle, args.workers, args.limit,
                                   ray_address=args.ray)
    else:
        if args.ray is not None:
            raise RegistrationError("--ray registers a dataset folder; your own scan files are registered here")
        summary = register_scan_files(args.inputs, args.out, config, args.bundle, args.landmarks)
    for split, row in summary["splits"].items():
        log.info("registered %s: %d samples, error vs ground truth %.3f mm mean, p95 %.3f mm (median over samples)",
                 split, row["n"], row["error_mean_mm"], row["error_p95_mm_median"])
    if summary.get("failures"):
        log.warning("%d sample(s) failed; see %s", len(summary["failures"]), args.out / "failures.json")
        return 1
    return 0


def _cmd_refiner(args: argparse.Namespace) -> int:
    import dataclasses
    import json

    from fv_export.refiner_graph import save_refiner
    from fv_runtime.bundle import load_bundle
    from fv_runtime.contract import Names

    from .refiner.landmark_refiner import train_refiner
    from .refiner.refiner_data import build_refiner_data, load_refiner_data

    logging.getLogger("fv_runtime.detect").setLevel(logging.WARNING)
    given = lambda cls: {k: v for k, v in _options(args, cls).items() if v is not None}  # noqa: E731
    data_cfg, train_cfg = RefinerDataConfig(**given(RefinerDataConfig)), RefinerTrainConfig(**given(RefinerTrainConfig))
    bundle = load_bundle(args.bundle)
    if Names.LM_WEIGHT not in bundle.manifest.arrays:
        raise EmbeddingError(f"bundle {bundle.root} has no landmark embedding to learn")
    shards = build_refiner_data(args.out / "data", args.prior, bundle.root, data_cfg)
    data = load_refiner_data(shards)
    log.info("refiner data: %d samples of %d identities", len(data["identity"]), len(np.unique(data["identity"])))
    model, report = train_refiner(data, bundle.array(Names.LM_WEIGHT), train_cfg)
    report.update(data=dataclasses.asdict(data_cfg), train=dataclasses.asdict(train_cfg), bundle_sha256=bundle.sha256)
    save_refiner(model, args.out / "refiner.pt", report)
    (args.out / "report.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    log.info("wrote %s: validation landmark error %.2f %% IOD weighted (MediaPipe %.2f %%)", args.out / "refiner.pt",
             report["epochs"][-1]["val_refined_weighted"], report["val_detected_weighted"])
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    commands = {"base": _cmd_base, "embed": _cmd_embed, "synth": _cmd_synth, "register": _cmd_register,
                "refiner": _cmd_refiner, "detail-data": _cmd_detail_data, "detail": _cmd_train_generator,
                "exp": _cmd_train_generator}
    try:
        return commands[args.command](args)
    except (BuildConfigError, PriorError, ModelFileError, OSError, EmbeddingError, CoarseConfigError,
            DetailedConfigError, DatasetError, PaperBaseError, RegistrationError, ValueError) as exc:
        log.error("fv-train %s: error: %s", args.command, exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
