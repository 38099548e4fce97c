"""The One-Euro filter: a step is followed within a few frames, a noisy constant is smoothed,
and faster motion lags less than with a fixed low-pass."""

import numpy as np
import pytest

from fv_runtime.config import ConfigError
from fv_runtime.one_euro import OneEuroFilter

FPS = 30.0


def run(f, xs):
    return np.array([f(x, k / FPS) for k, x in enumerate(xs)])


def test_a_step_is_followed_within_a_few_frames():
    xs = np.r_[np.zeros(30), np.ones(30)][:, None] * [1.0, 10.0]
    out = run(OneEuroFilter(min_cutoff=1.0, beta=5.0), xs)
    reached = [int(np.argmax(np.abs(out[30:, j] - xs[-1, j]) < 0.1 * xs[-1, j])) for j in range(2)]
    assert max(reached) <= 6, reached
    assert np.all(out[30:] <= xs[-1] + 1e-9)  # no overshoot
    slow = run(OneEuroFilter(min_cutoff=1.0, beta=0.0), xs)  # beta 0: a plain low-pass lags more
    assert int(np.argmax(np.abs(slow[30:, 0] - 1) < 0.1)) > max(reached) + 3


def test_a_noisy_constant_is_smoothed(rng):
    xs = 2.0 + rng.normal(0, 0.05, (300, 4))
    out = run(OneEuroFilter(min_cutoff=1.0, beta=0.5), xs)
    jitter = lambda a: np.abs(np.diff(a[30:], axis=0)).mean()  # noqa: E731
    assert jitter(out) < 0.25 * jitter(xs)
    assert np.abs(out[30:].mean(0) - 2.0).max() < 0.02


def test_reset_options_and_errors():
    f = OneEuroFilter(min_cutoff=[1.0, 2.0], beta=[0.0, 1.0])
    f([0.0, 0.0], 0.0)
    assert not np.allclose(f([1.0, 1.0], 1 / FPS), [1.0, 1.0])
    f.reset()
    np.testing.assert_array_equal(f([5.0, 6.0], 0.0), [5.0, 6.0])  # the first sample passes through
    with pytest.raises(ValueError, match="increase"):
        f([5.0, 6.0], 0.0)
    for bad in ({"min_cutoff": 0.0}, {"beta": -1.0}, {"d_cutoff": float("nan")}):
        with pytest.raises(ConfigError):
            OneEuroFilter(**bad)
