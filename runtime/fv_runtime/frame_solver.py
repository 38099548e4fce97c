"""Each video frame's expression and pose by Levenberg-Marquardt (damped Gauss-Newton) on the
landmark objective of the bundle's ``fit_landmarks`` graph with the identity held
(``fv-runtime track``'s default per-frame solver; docs/tracking.md, docs/design.md §4).

The objective is the graph's loss (``fv_export.grad_graphs.landmarks_loss``) for the
expression and the pose, written as a sum of squared residuals: with ``T = sum(lm_weight) +
1e-8`` and the landmark points ``X = X0 + B exp`` linear in the expression (the identity's
points and their rows of the expression basis, :func:`linear_landmarks`),

- ``sqrt(w_lms w_i / T) (uv_i - target_i)``: the projected landmarks against the targets
  (``u = cx + f X_c / d``, ``v = cy - f Y_c / d``, depth ``d = -Z_c``, :mod:`fv_runtime.camera`);
- ``sqrt(w_depth w_i / T) (rel_i - z_i)``: the relative depth ``f (d_i - m) / m`` (``m`` the
  weighted mean depth) against MediaPipe's z minus its weighted mean;
- ``sqrt(w_exp) exp``: the expression prior;

plus the constant ``w_shape |shape|^2`` of the held identity. The Jacobian is analytic (the
Euler angles' rotation derivatives, the pinhole's); tests check the loss and ``2 J^T r``
against the graph's loss and gradient (onnxruntime) and torch autograd of the graph's own loss
function, and the Jacobian against finite differences.

Because the landmark points are linear in the expression and the pose is a 6-vector, one
Gauss-Newton step is a ``70 x 70`` solve: a few steps reach the minimum that Adam's fixed-size
steps approach over tens of steps. Nothing is clipped (the Adam path clips nothing either).
"""

from __future__ import annotations

import functools
import time

import numpy as np

from .camera import euler_derivatives, euler_to_matrix
from .contract import Names
from .fit_result import StageReport

#: the per-frame solvers of ``fv-runtime track --frame-solver``, the default first
FRAME_SOLVERS = ("gauss-newton", "adam")
#: each solver's default ``frame_iterations``: Gauss-Newton iterations (one Jacobian each),
#: Adam steps (one graph run each)
DEFAULT_ITERATIONS = {"gauss-newton": 2, "adam": 10}
EPS = 1e-8  # the graph's (fv_export.fit_losses.EPS): T = sum(lm_weight) + EPS
LAMBDA_START, LAMBDA_DOWN, LAMBDA_UP = 1e-3, 0.3, 10.0  # Marquardt damping: start, on success, on failure
CONVERGED = 1e-7  # stop when an accepted step lowers the loss by less than this fraction
#: rows per product in :func:`normal_equations`: OpenBLAS runs small products on one thread and
#: larger ones threaded (here J^T J of 64-row blocks ran as fast as on one thread, of 96 rows
#: and of the whole 1,468 rows 6-10x slower on loaded cores: its threads wait for cores that
#: other work holds, the tracker's landmark thread or other jobs). The other products here
#: avoid BLAS (``einsum``) or stay small.
GRAM_ROWS = 48


@functools.lru_cache(maxsize=4)
def linear_landmarks(landmarks) -> tuple[np.ndarray, np.ndarray]:
    """The landmark points of a :class:`~fv_runtime.track.IdentityLandmarks` as a linear function
    of the expression: ``(X0 [L, 3] float64`` the identity's points with no expression, ``B [L, 3,
    n_exp] float64)``, ``points(exp) = X0 + B @ exp``; from its tables (the identity's landmark
    vertices and their rows of the expression basis, scaled by the standard deviations), made
    once per identity."""
    n_exp = landmarks._basis.shape[0]
    rows = landmarks._basis.reshape(n_exp, -1, 3).astype(np.float64)[:, landmarks._index]  # [E, L, 3 corners, 3]
    basis = (rows * landmarks._bary[None].astype(np.float64)).sum(2)  # [E, L, 3]
    neutral = landmarks.points(np.zeros(n_exp, np.float32)).astype(np.float64)
    return neutral, np.ascontiguousarray(basis.transpose(1, 2, 0))


def normal_equations(j: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(j.T @ j [n, n], j.T @ r [n])`` of ``j [k, n]``, ``r [k]`` (float64), summed over blocks
    of :data:`GRAM_ROWS` rows (each product on one thread)."""
    h, g = np.zeros((j.shape[1], j.shape[1])), np.zeros(j.shape[1])
    for start in range(0, len(j), GRAM_ROWS):
        block = j[start:start + GRAM_ROWS]
        h += block.T @ block
        g += block.T @ r[start:start + GRAM_ROWS]
    return h, g


class FrameObjective:
    """``fit_landmarks``' loss of one frame over ``x = [exp (n_exp), pose (6)]`` with the identity
    held, as residuals.

    Args:
        neutral, basis: :func:`linear_landmarks` of the identity (``[L, 3]``, ``[L, 3, n_exp]``).
        feeds: the graph's data feeds for the frame (:meth:`~fv_runtime.fitting.Fitter.landmark_feeds`:
            ``lm_target [L, 2]``, ``lm_weight [L]``, ``lm_depth [L]``, ``camera [3]``, ``w_lms``,
            ``w_depth``, ``w_shape``, ``w_exp``).
        shape: ``[n_shape]`` the held identity (only its ``w_shape |shape|^2`` enters the loss).
    """

    def __init__(self, neutral: np.ndarray, basis: np.ndarray, feeds: dict[str, np.ndarray], shape: np.ndarray):
        self.neutral, self.basis = neutral, basis
        self.n_exp = basis.shape[2]
        w = np.asarray(feeds["lm_weight"], np.float64)
        total = w.sum() + EPS
        self.weight = w / total
        self.target = np.asarray(feeds["lm_target"], np.float64)
        z = np.asarray(feeds["lm_depth"], np.float64)
        self.depth_target = z - (z * w).sum() / total
        self.camera = np.asarray(feeds["camera"], np.float64)
        # [L, 3]: the residuals' scales, sqrt(w_lms w_i / T) for u and v, sqrt(w_depth w_i / T) for rel
        w_lms, w_depth = float(feeds["w_lms"]), float(feeds["w_depth"])
        self.scale = np.sqrt(np.stack([w_lms * self.weight, w_lms * self.weight, w_depth * self.weight], 1))
        self.c = np.sqrt(float(feeds["w_exp"]))
        s = np.asarray(shape, np.float64)
        self.constant = float(feeds["w_shape"]) * float(s @ s)

    def residuals(self, x: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """``(r [3L + n_exp], J [3L + n_exp, n_exp + 6] or None)`` at ``x`` (float64); the loss is
        ``|r|^2 +`` :attr:`constant`, its gradient ``2 J^T r``."""
        e, pose = x[:self.n_exp], x[self.n_exp:]
        points = self.neutral + np.einsum("lke,e->lk", self.basis, e)  # [L, 3] model frame
        rot = euler_to_matrix(pose[:3])
        cam = points @ rot.T + pose[3:]
        f, cx, cy = self.camera
        d = -cam[:, 2]
        u, v = cx + f * cam[:, 0] / d, cy - f * cam[:, 1] / d
        m = self._mean_depth(d)
        rel = f * (d - m) / m
        count = len(d)
        r = np.empty(3 * count + self.n_exp)  # rows (landmark, u / v / depth), then the prior
        r[:3 * count] = (np.stack([u - self.target[:, 0], v - self.target[:, 1], rel - self.depth_target], 1)
                         * self.scale).ravel()
        r[3 * count:] = self.c * e
        if not jacobian:
            return r, None
        n = self.n_exp
        zero = np.zeros_like(d)
        # derivatives of u, v and d by the camera-frame point, [L, 3 (u, v, d), 3]
        dq = np.stack([np.stack([f / d, zero, f * cam[:, 0] / d ** 2], 1),
                       np.stack([zero, -f / d, -f * cam[:, 1] / d ** 2], 1),
                       np.broadcast_to([0.0, 0.0, -1.0], cam.shape)], 1)
        turned = np.einsum("kij,lj->lik", euler_derivatives(pose[:3]), points)  # [L, 3, 3 angles]: dR_k X
        j = np.zeros((len(r), n + 6))
        j3 = j[:3 * count].reshape(count, 3, n + 6)  # a view: the landmarks' rows
        j3[:, :, :n] = (dq @ rot) @ self.basis  # through the model point X = X0 + B exp
        j3[:, :, n:n + 3] = dq @ turned
        j3[:, :, n + 3:] = dq
        jd = j3[:, 2]
        jm = self._mean_depth(jd)
        j3[:, 2] = f * (jd / m - d[:, None] * jm[None] / m ** 2)  # the relative depth rel
        j3 *= self.scale[:, :, None]
        j[3 * count:, :n] = self.c * np.eye(n)
        return r, j

    def _mean_depth(self, d: np.ndarray) -> np.ndarray:
        """The graph's weighted mean over landmarks (axis 0), ``sum(w d) / (sum(w) + 1e-8)``."""
        return np.einsum("l,l...->...", self.weight, d)

    def loss(self, exp: np.ndarray, pose: np.ndarray) -> float:
        """The graph's loss at ``exp [n_exp]``, ``pose [6]``."""
        r, _ = self.residuals(np.concatenate([exp, pose]).astype(np.float64), jacobian=False)
        return float(r @ r) + self.constant

    def loss_and_gradient(self, exp: np.ndarray, pose: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """``(loss, d loss / d exp [n_exp], d loss / d pose [6])`` (float64)."""
        r, j = self.residuals(np.concatenate([exp, pose]).astype(np.float64))
        g = 2 * j.T @ r
        return float(r @ r) + self.constant, g[:self.n_exp], g[self.n_exp:]


def solve_frame(objective: FrameObjective, params: dict[str, np.ndarray], iterations: int) -> StageReport:
    """Levenberg-Marquardt over ``params["exp"]`` and ``params["pose"]`` (updated in place, float32)
    from their values: each of the ``iterations`` evaluates one candidate (residuals, and the
    Jacobian unless it is the last) and keeps it when it lowers the loss (the damping falls),
    else raises the damping and solves again from the best point; it stops early when an
    accepted step lowers the loss by less than :data:`CONVERGED` of it. Returns the report
    (``name`` the graph whose objective it minimises; ``history`` the loss of every evaluated
    point, the start first)."""
    t0 = time.perf_counter()
    n = objective.n_exp
    x = np.concatenate([params["exp"], params["pose"]]).astype(np.float64)
    r, j = objective.residuals(x)
    loss = float(r @ r) + objective.constant
    history, best_step, stopped = [loss], 0, ""
    if not np.isfinite(loss) or not np.isfinite(j).all():
        stopped = "non-finite loss or Jacobian at the start"
    lam = LAMBDA_START
    while not stopped and len(history) <= iterations:
        h, g = normal_equations(j, r)
        damping = lam * (np.diag(h) + 1e-9 * np.trace(h) / len(h))
        try:
            step = np.linalg.solve(h + np.diag(damping), -g)
        except np.linalg.LinAlgError:
            stopped = f"singular system at step {len(history)}"
            break
        x_new = x + step
        last = len(history) == iterations  # no step follows: its Jacobian is not needed
        r_new, j_new = objective.residuals(x_new, jacobian=not last)
        loss_new = float(r_new @ r_new) + objective.constant
        history.append(loss_new)
        if np.isfinite(loss_new) and (last or np.isfinite(j_new).all()) and loss_new < loss:
            gain = (loss - loss_new) / max(loss, 1e-30)
            x, r, j, loss, best_step = x_new, r_new, j_new, loss_new, len(history) - 1
            lam *= LAMBDA_DOWN
            if gain < CONVERGED:
                break
        else:
            lam *= LAMBDA_UP
    params["exp"][...] = x[:n]
    params["pose"][...] = x[n:]
    return StageReport(name=Names.FIT_LANDMARKS, iterations=len(history), loss_start=history[0], loss_end=loss,
                       seconds=time.perf_counter() - t0, history=tuple(history), stopped=stopped, best_step=best_step)
