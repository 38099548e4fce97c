"""The numpy camera agrees with the torch one the gradient graphs use."""

import numpy as np
import torch

from fv_export import fit_losses as fl
from fv_runtime.camera import euler_to_matrix, model_to_camera, model_to_screen


def test_numpy_and_torch_conventions_agree(rng):
    pts = rng.normal(size=(50, 3)) * 5
    pose = np.array([*rng.normal(0, 0.4, 3), *rng.normal(0, 2, 2), -60.0])
    cam = np.array([900.0, 320.0, 240.0])
    ours = model_to_screen(pts, pose, cam)
    t = fl.model_to_camera(torch.tensor(pts), torch.tensor(pose))
    uv, depth = fl.camera_to_screen(t, torch.tensor(cam))
    np.testing.assert_allclose(ours[:, :2], uv.numpy(), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(ours[:, 2], depth.numpy(), rtol=1e-5)
    np.testing.assert_allclose(euler_to_matrix(pose[:3]), fl.euler_to_matrix(torch.tensor(pose[:3])).numpy(), atol=1e-12)


def test_conventions():
    r = euler_to_matrix([0, np.pi / 2, 0])  # yaw by 90 degrees: +z goes to +x
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    # a point up and to the subject's left of a face at 50 cm lands up-right in the image
    s = model_to_screen(np.array([[1.0, 1.0, 0.0]]), np.array([0, 0, 0, 0, 0, -50.0]), np.array([1000, 100, 100]))
    np.testing.assert_allclose(s[0], [120, 80, 50], rtol=1e-6)
    assert model_to_camera(np.zeros((1, 3)), np.array([0, 0, 0, 1, 2, 3]))[0].tolist() == [1, 2, 3]
