"""How well a bundle's ARKit readout reconstructs the ICT FaceKit blendshapes (docs/arkit.md).

    python benchmarks/arkit_readout.py [--bundle DIR] [--prior DIR] [--n 1000] [--identities 50]
                                       [--seed 0] [--out results.json]

Three sets of expressions, each put into the model's expression space (the least squares
coefficients of its vertex offsets, :func:`fv_export.arkit_bundle.project_shapes`) and read out
(:class:`fv_runtime.arkit.ArkitReadout`):

- ``single``: every ICT blendshape at weight 1 on the ICT neutral face (one row each);
- ``sparse``: ``--n`` sparse combinations from the default model's own training sampler
  (:func:`fv_training.models.sampling.expression_weights`: 1 to 6 shapes, left/right pairs often
  together), on the ICT neutral face;
- ``transferred``: the same kind of combinations moved onto ``--identities`` random ICT
  identities by the first-order deformation transfer the default model was built with, so that
  the expression is on another face than the one the ARKit shapes are defined on.

The true ARKit weights: an ICT shape's weight under its ARKit name; ARKit's one-piece
``browInnerUp`` and ``cheekPuff`` the mean of ICT's two halves. ``cheekRaiser_L/_R`` have no
ARKit counterpart: they are left out of ``sparse`` and ``transferred`` (their ``single`` rows show
what they read as). Errors: weights, the largest absolute error over the 52 per expression (and
the mean absolute error); vertex offsets, mm, of the read-out blendshapes' offsets against the
expression's offsets in the model's space (the readout's own residual) and against the true
offsets (which adds what the 64-dimensional expression space cannot hold), per expression the
RMS and the largest over the 9,409 vertices. Both readouts are scored: the bundle's bounded least
squares and, for comparison, an exported linear map (the pseudo-inverse, 52 x 64) with clipping.
Not a test.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np

from fv_export.arkit_bundle import ICT_WITHOUT_ARKIT, arkit_name, project_shapes
from fv_runtime.arkit import ArkitReadout
from fv_runtime.bundle import load_bundle
from fv_runtime.contract import ArkitNames, Names
from fv_training.models.ict_prior import load_face_prior
from fv_training.models.sampling import deformation_jacobians, expression_weights, sample_identities

REPO = Path(__file__).resolve().parents[1]
log = logging.getLogger("arkit_readout")


def true_arkit(ict_names: list[str], w_ict: np.ndarray) -> np.ndarray:
    """``[m, 52]`` ARKit weights of ICT weights ``[m, k]`` (one-piece shapes: the halves' mean)."""
    out = np.zeros((len(w_ict), len(ArkitNames.ALL)))
    count = np.zeros(len(ArkitNames.ALL))
    for j, name in enumerate(ict_names):
        target = arkit_name(name)
        if target is not None:
            out[:, ArkitNames.ALL.index(target)] += w_ict[:, j]
            count[ArkitNames.ALL.index(target)] += 1
    return out / np.maximum(count, 1)


class Scorer:
    """Reads out expression offsets and scores them against their truth."""

    METHODS = ("bounded", "mean_face", "linear")

    def __init__(self, bundle):
        self.readout = ArkitReadout(bundle)
        self.basis = bundle.array(Names.EXP_BASIS).astype(np.float64)
        self.std = bundle.array(Names.EXP_STD).astype(np.float64)
        self.on_mean = self.readout.coefficients(None)
        self.pinv = np.linalg.pinv(self.on_mean)  # [n_exp, 52]: the linear map, w = clip(exp @ pinv)
        self.mm = 10.0 * 0.01 / 0.01 if bundle.manifest.model.get("units", "cm") == "cm" else 1.0

    def offsets(self, coeffs: np.ndarray) -> np.ndarray:
        return ((coeffs * self.std) @ self.basis).reshape(len(coeffs), -1, 3)

    def score(self, true_offsets: np.ndarray, w_true: np.ndarray, identity: np.ndarray | None = None) -> dict:
        """Per method, per expression: weights and their errors, vertex errors (mm) of expressions
        ``[m, n, 3]`` on the neutral face ``identity`` (``None``: the mean face). ``bounded``: the
        runtime's readout (shapes moved onto ``identity``); ``mean_face``: the same with the shapes
        left on the mean face; ``linear``: the pseudo-inverse map with clipping."""
        coeffs = project_shapes(true_offsets, self.basis, self.std)
        projected = self.offsets(coeffs)
        on_identity = self.readout.coefficients(identity)
        out = {}
        for method in self.METHODS:
            t0 = time.perf_counter()
            if method == "linear":
                w, c_k = np.clip(coeffs @ self.pinv, 0.0, 1.0), self.on_mean
            else:
                c_k = on_identity if method == "bounded" else self.on_mean
                w = np.stack([self.readout.weights(c, coefficients=c_k) for c in coeffs]).astype(np.float64)
            seconds = time.perf_counter() - t0
            rebuilt = self.offsets(w @ c_k)
            err = np.abs(w - w_true)
            row = {"weights": w, "weight_max": err.max(1), "weight_mae": err.mean(1), "seconds": [seconds / len(w)]}
            for ref_name, ref in (("space", projected), ("truth", true_offsets)):
                d = np.linalg.norm(rebuilt - ref, axis=2) * self.mm
                row[f"{ref_name}_rms_mm"] = np.sqrt((d ** 2).mean(1))
                row[f"{ref_name}_max_mm"] = d.max(1)
            out[method] = row
        return out


def concatenate(parts: list[dict]) -> dict:
    return {m: {k: np.concatenate([p[m][k] for p in parts]) for k in parts[0][m]} for m in parts[0]}


def summary(rows: dict) -> dict:
    keys = ("weight_max", "weight_mae", "space_rms_mm", "space_max_mm", "truth_rms_mm", "truth_max_mm")
    return {m: {**{k: [float(np.mean(rows[m][k])), float(np.percentile(rows[m][k], 95))] for k in keys},
                "ms_per_readout": 1e3 * float(np.mean(rows[m]["seconds"]))} for m in Scorer.METHODS}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", type=Path, default=None, help="bundle with an ARKit readout (default: the embedded one)")
    parser.add_argument("--prior", type=Path, default=REPO.parent / "shared/data/ict-facekit-light")
    parser.add_argument("--n", type=int, default=1000, help="sparse combinations per set")
    parser.add_argument("--identities", type=int, default=50, help="identities of the transferred set")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write the tables as JSON")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    bundle = load_bundle(args.bundle)
    prior = load_face_prior(args.prior)
    scorer = Scorer(bundle)
    names = list(prior.exp_names)
    rng = np.random.default_rng(args.seed)

    # single shapes at weight 1
    eye = np.eye(len(names))
    single = scorer.score(prior.exp_deltas.astype(np.float64), true_arkit(names, eye))
    log.info("single ICT shapes at weight 1 (bounded least squares | linear map + clip):")
    log.info("%-17s %-22s %6s %-24s %6s %8s %8s | %6s %8s", "ICT shape", "ARKit", "own", "largest other", "w",
             "space", "truth", "own", "space")
    per_shape = {}
    for j, name in enumerate(names):
        target = arkit_name(name)
        cells = {}
        for m in ("bounded", "linear"):
            w = single[m]["weights"][j]
            own = float(w[ArkitNames.ALL.index(target)]) if target else float("nan")
            others = [(float(v), ArkitNames.ALL[k]) for k, v in enumerate(w) if ArkitNames.ALL[k] != target]
            cells[m] = (own, max(others))
        b, lin = cells["bounded"], cells["linear"]
        per_shape[name] = {"arkit": target, "own": b[0], "largest_other": b[1], "weight_max": float(single["bounded"]["weight_max"][j]),
                           "space_max_mm": float(single["bounded"]["space_max_mm"][j]),
                           "truth_max_mm": float(single["bounded"]["truth_max_mm"][j]), "linear_own": lin[0],
                           "linear_space_max_mm": float(single["linear"]["space_max_mm"][j])}
        log.info("%-17s %-22s %6.3f %-24s %6.3f %8.2f %8.2f | %6.3f %8.2f", name, target or "-", b[0],
                 f"{b[1][1]} {b[1][0]:.2f}", per_shape[name]["weight_max"], per_shape[name]["space_max_mm"],
                 per_shape[name]["truth_max_mm"], lin[0], per_shape[name]["linear_space_max_mm"])

    # sparse combinations, on the neutral face and transferred to other identities
    skip = [names.index(n) for n in ICT_WITHOUT_ARKIT if n in names]
    w_ict = expression_weights(prior, args.n, rng).astype(np.float64)
    w_ict[:, skip] = 0.0
    neutral_offsets = np.einsum("ek,kvc->evc", w_ict, prior.exp_deltas.astype(np.float64))
    results = {"sparse": summary(scorer.score(neutral_offsets, true_arkit(names, w_ict)))}
    identities = sample_identities(prior, args.identities, rng)
    owner = rng.integers(0, args.identities, size=args.n)
    parts = []
    for i in np.unique(owner):
        jac = deformation_jacobians(prior.neutral, identities[i], prior.triangles)
        rows = np.flatnonzero(owner == i)
        moved = np.einsum("vab,evb->eva", jac, neutral_offsets[rows])
        identity = identities[i] - prior.neutral + bundle.array(Names.MEAN_SHAPE)  # the same identity on the mean face
        parts.append(scorer.score(moved, true_arkit(names, w_ict[rows]), identity))
    results["transferred"] = summary(concatenate(parts))
    log.info("\nsparse combinations (mean, 95th percentile over %d expressions):", args.n)
    log.info("%-12s %-8s %14s %14s %16s %16s %16s %16s %8s", "set", "readout", "weight max", "weight mae",
             "space rms mm", "space max mm", "truth rms mm", "truth max mm", "ms")
    for set_name, table in results.items():
        for m, row in table.items():
            log.info("%-12s %-8s %s %8.3f", set_name, m, " ".join(
                f"{row[k][0]:7.3f} {row[k][1]:6.3f}" + ("  " if "mm" in k else "")
                for k in ("weight_max", "weight_mae", "space_rms_mm", "space_max_mm", "truth_rms_mm", "truth_max_mm")),
                row["ms_per_readout"])
    if args.out:
        args.out.write_text(json.dumps({"bundle_sha256": bundle.sha256, "n": args.n, "identities": args.identities,
                                        "seed": args.seed, "single": per_shape, **results,
                                        "machine": platform.processor() or platform.machine()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
