"""The occluding-contour term (fv_runtime.contour): its gradients against finite differences
on fresh random inputs, the face region, and the silhouette matched to a rendered face's outline."""

import numpy as np
import pytest

from fv_runtime.contour import ContourMatch, ContourTerm
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from fv_runtime.image_io import as_rgb_image
from fv_training.models.landmark_embedding import render_view


@pytest.fixture(scope="module")
def fitter():
    return Fitter(None, FitConfig(stages="base", landmark_iterations=30, rigid_iterations=10, photo_iterations=0,
                                  render_size=128))


@pytest.fixture(scope="module")
def term(fitter):
    return ContourTerm(fitter)


def test_value_and_grad_match_finite_differences(fitter, term, rng):
    d = fitter.model.dims
    m = 40
    match = ContourMatch(vertices=rng.choice(term.region, m, replace=False).astype(np.int64),
                         targets=rng.uniform(40, 90, (m, 2)).astype(np.float32),
                         normals=(lambda n: n / np.linalg.norm(n, axis=1, keepdims=True))(rng.normal(size=(m, 2))).astype(np.float32))
    p = {"shape": rng.normal(0, 0.5, d["shape"]), "exp": rng.normal(0, 0.3, d["exp"]),
         "pose": np.r_[rng.normal(0, 0.3, 3), rng.normal(0, 1, 2), -60 + rng.normal()]}
    camera = np.array([300.0, 64, 64])
    weight = float(rng.uniform(0.1, 1))
    loss, grads = term.value_and_grad(match, p["shape"], p["exp"], p["pose"], camera, weight)
    assert loss > 0

    def value(q):
        return term.value_and_grad(match, q["shape"], q["exp"], q["pose"], camera, weight)[0]

    for name in ("shape", "exp", "pose"):
        picks = rng.choice(len(p[name]), min(6, len(p[name])), replace=False)
        for i in picks:
            h = 1e-4 if name != "pose" or i < 3 else 1e-3
            up, down = ({**p, name: p[name] + h * np.eye(len(p[name]))[i]}, {**p, name: p[name] - h * np.eye(len(p[name]))[i]})
            numeric = (value(up) - value(down)) / (2 * h)
            np.testing.assert_allclose(grads[name][i], numeric, rtol=2e-3, atol=1e-4 * max(1.0, abs(numeric)),
                                       err_msg=f"{name}[{i}]")
    empty = ContourMatch(np.zeros(0, np.int64), np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32))
    loss0, zero = term.value_and_grad(empty, p["shape"], p["exp"], p["pose"], camera, weight)
    assert loss0 == 0 and all(not g.any() for g in zero.values())


def test_the_face_region_leaves_out_the_back_of_the_head(fitter, term):
    mean = fitter.model.evaluate().vertices
    region = mean[term.region]
    assert 500 < len(term.region) < 0.8 * len(mean)
    assert region[:, 2].min() > mean[:, 2].min() + 0.3 * np.ptp(mean[:, 2])  # not the back of the head


def test_match_finds_the_outline_of_a_rendered_face(fitter, term):
    m = fitter.model
    face = m.evaluate()
    img = as_rgb_image(render_view(face.vertices, face.colours, m.triangles, 30, 0, size=256, focal=512)[0], "yaw30")
    view = fitter.prepare_view(img, fitter.find_faces(img)[0])
    params, _ = fitter.fit_base(view)
    match = term.match(view, params["shape"], params["exp"], params["pose"])
    assert len(match.vertices) >= 20
    assert np.isin(match.vertices, term.region).all()
    np.testing.assert_allclose(np.linalg.norm(match.normals, axis=1), 1, atol=1e-5)
    # matched within the search range, and the fitted mean face's outline is close to the render's
    loss, _ = term.value_and_grad(match, params["shape"], params["exp"], params["pose"], view.camera, 1.0)
    assert loss <= term.search ** 2
