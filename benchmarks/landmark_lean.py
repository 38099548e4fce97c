"""How far the detector's landmarks lean toward the mean face (``JointConfig.lm_lean``).

    python benchmarks/landmark_lean.py [--seed 9100] [--people 6] [--photos 8] [--ict DIR]

A measurement for docs/multi_view.md, not a test. Person ``p`` is benchmarks/multi_view.py's
``make_person`` from ``default_rng(seed + p)`` (default: tuning seeds, which no benchmark
scores). On every photo, with the default detector and refiner (``Fitter.find_faces``, then
``prepare_view``), per landmark: ``d`` the target the fit matches, ``t`` the true face's (the
embedding's surface points of the true mesh under the true pose:
benchmarks/joint_from_truth.py's ``true_landmarks``), ``m`` the mean face's under the same
expression offsets and pose. The lean is the least-squares ``b`` in ``d - t = -b (t - m) + r``
over all the photos, for the 2-D targets (crop pixels: all, the face oval, the rest) and the
relative depths; R^2 is the share of ``|d - t|^2`` it explains. Per person, the RMS of the
error's mean over the person's photos (the part the joint stage cannot average out) without and
with the lean taken out.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
from fv_runtime import FitConfig, Fitter
from fv_runtime.detect import FACE_OVAL
from fv_runtime.image_io import as_rgb_image

sys.path.insert(0, str(Path(__file__).resolve().parent))
import multi_view as person_maker  # noqa: E402
from joint_from_truth import capturing_renderer, true_landmarks  # noqa: E402
from multi_view import DEFAULT_ICT, machine_info, machine_line, make_person, prior_or_exit  # noqa: E402


def lean(error: np.ndarray, offset: np.ndarray) -> tuple[float, float]:
    """``(b, R^2)`` of ``error = -b offset + r`` by least squares (any matching shapes)."""
    b = -float((error * offset).sum() / (offset * offset).sum())
    return b, 1.0 - float(((error + b * offset) ** 2).sum() / (error ** 2).sum())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=9100, help="person p uses default_rng(seed + p) (default 9100)")
    p.add_argument("--people", type=int, default=6, help="synthetic people (default 6)")
    p.add_argument("--photos", type=int, default=8, help="photos per person (default 8)")
    p.add_argument("--ict", type=Path, default=DEFAULT_ICT, help=f"ICT FaceKit Light directory (default {DEFAULT_ICT})")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.people < 1 or args.photos < 1:
        sys.exit("--people and --photos must be at least 1")
    prior = prior_or_exit(args.ict)
    fitter = Fitter(None, FitConfig(stages="base"))
    truths: list = []
    person_maker.render_photo_like = capturing_renderer(truths)
    err, off, err_d, off_d, who = [], [], [], [], []
    for index in range(args.people):
        truths.clear()
        person = make_person(prior, np.random.default_rng(args.seed + index), args.photos, 512, "egl")
        for k, img in enumerate(person["images"]):
            image = as_rgb_image(img, f"photo{k}")
            view = fitter.prepare_view(image, fitter.find_faces(image)[0])
            truth = truths[k]
            t, t_depth = true_landmarks(fitter, view, truth)
            mean = {**truth, "vertices": truth["vertices"] - person["neutral"] + prior.neutral}
            m, m_depth = true_landmarks(fitter, view, mean)
            err.append(view.target - t), off.append(t - m), err_d.append(view.depth - t_depth)
            off_d.append(t_depth - m_depth), who.append(index)
    err, off, err_d, off_d, who = map(np.asarray, (err, off, err_d, off_d, who))
    oval = np.zeros(err.shape[1], bool)
    oval[list(FACE_OVAL)] = True
    print(machine_line(machine_info()))
    print(f"{args.people} people x {args.photos} photos (seeds {args.seed}..{args.seed + args.people - 1}), 512 px\n")
    print("| landmarks | lean b | R^2 | RMS of d - t (px) | RMS of t - m (px) |")
    print("|---|---:|---:|---:|---:|")
    for name, e, o in (("2-D, all", err, off), ("2-D, face oval", err[:, oval], off[:, oval]),
                       ("2-D, the rest", err[:, ~oval], off[:, ~oval]), ("depth", err_d, off_d)):
        b, r2 = lean(e, o)
        print(f"| {name} | {b:.3f} | {r2:.3f} | {np.sqrt((e ** 2).mean()):.3f} | {np.sqrt((o ** 2).mean()):.3f} |")
    b_all = lean(err, off)[0]
    print(f"\nper person, 2-D: RMS of the error's mean over the photos (px), as detected / with the lean {b_all:.3f} out")
    for index in range(args.people):
        e, o = err[who == index], off[who == index]
        print(f"seed {args.seed + index}: {np.sqrt((e.mean(0) ** 2).mean()):.3f} / "
              f"{np.sqrt(((e + b_all * o).mean(0) ** 2).mean()):.3f}")


if __name__ == "__main__":
    main()
