"""FitConfig: defaults, CLI-style construction and validation messages."""

import pytest

from fv_runtime.config import ConfigError
from fv_runtime.fit_config import FitConfig


def test_defaults_are_valid_and_round_trip():
    c = FitConfig()
    assert FitConfig(**c.to_dict()) == c
    assert FitConfig.from_options(seed=None, render_size=None) == c


def test_from_options_overrides_only_what_is_given():
    c = FitConfig.from_options(photo_iterations=0, focal_factor=3.0, impl="numpy")
    assert (c.photo_iterations, c.focal_factor, c.impl) == (0, 3.0, "numpy")
    assert c.landmark_iterations == FitConfig().landmark_iterations


@pytest.mark.parametrize("options, message", [
    ({"landmark_iterations": 0}, "landmark-iterations must be an integer"),
    ({"render_size": 8}, "render-size must be an integer in"),
    ({"photo_iterations": 2.5}, "photo-iterations must be an integer"),
    ({"seed": -1}, "seed must be an integer"),
    ({"lr_shape": 0.0}, "lr-shape must be a positive number"),
    ({"w_photo": -1.0}, "w-photo must be a non-negative number"),
    ({"w_lms": float("nan")}, "w-lms must be a non-negative number"),
    ({"focal_factor": 0.01}, "focal-factor must be between"),
    ({"divergence_factor": 1.0}, "divergence-factor must be greater than 1"),
    ({"impl": "vulkan"}, "impl must be one of egl, numpy"),
    ({"landmark_iterations": True}, "landmark-iterations must be an integer"),
])
def test_bad_values_name_the_option(options, message):
    with pytest.raises(ConfigError, match=message):
        FitConfig.from_options(**options)


def test_unknown_option():
    with pytest.raises(ConfigError, match="unknown fit option"):
        FitConfig.from_options(iterations=3)
