"""ARKit blendshape weights of a fitted expression, from a bundle's ARKit readout (contract 1.3;
docs/arkit.md, docs/bundle.md).

The bundle stores each ARKit blendshape's vertex offsets on the mean face, ``T_k``
(``arkit_shapes``, ``[n_arkit, n_coords] float16``, model units). The model's expressions are
identity-aware (its expression PCA was fitted to ICT expressions moved onto 200 identities by
deformation transfer), so for a fitted identity (its neutral face ``S``) the blendshapes are first
moved onto ``S`` (:mod:`fv_runtime.deformation_transfer`, ``J_S``) and projected onto the
expression space (``P``: least squares coefficients ``C_k``, ``[n_arkit, n_exp]``). The weights of
the fitted expression ``exp`` are the bounded least squares on the vertex offsets::

    w = argmin_{0 <= w <= 1} | sum_k w_k P(J_S T_k) - (exp * exp_std) @ exp_basis |
      = argmin_{0 <= w <= 1} | (w @ C - exp) * exp_std |_M      (M: the basis' Gram matrix)

so the problem has 52 unknowns in the 64 coefficients, whatever the vertex count, and is solved
exactly by :func:`bounded_least_squares`. Without an identity the shapes are used as stored (the
mean face). The read-out blendshapes ``(C_k * exp_std) @ exp_basis`` are the glTF morph
targets of ``mesh.glb``: the neutral face plus their weighted sum is the fitted face up to the
readout's residual.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from .bundle import Bundle
from .contract import ArkitNames, BundleError, Names
from .deformation_transfer import deformation_jacobians, transfer_offsets


def bounded_least_squares(h: np.ndarray, g: np.ndarray, lower: float = 0.0, upper: float = 1.0,
                          tol: float = 1e-12, start: np.ndarray | None = None) -> np.ndarray:
    """``argmin_{lower <= w <= upper} 0.5 w^T h w - g^T w`` for a symmetric positive definite
    ``h [k, k]`` and ``g [k]`` (float64): an active-set method (Lawson and Hanson's, with two
    bounds, as BVLS of Stark and Parker 1995), exact up to rounding. Returns ``[k] float64``.

    Each outer step frees the bound variable whose gradient points inward most; the inner loop
    solves for the free variables with the others held and, where that leaves the box, steps to
    the box's edge and binds the variables that reach it. A variable freed and bound again at once
    without moving anything (rounding, at a degenerate optimum) is not tried again until something
    moves, so the method cannot cycle. ``tol`` is the KKT tolerance relative to ``max |g|``.

    ``start [k]``: a warm start (the previous frame's weights of a track): clipped into the box,
    its variables strictly inside are free, and the inner loop runs from it first. The optimum is
    the same (the problem is strictly convex and the loop only returns at a KKT point); a start
    near it saves most of the outer steps, each of which frees one variable from the bounds.
    """
    h, g = np.asarray(h, np.float64), np.asarray(g, np.float64)
    k = g.shape[0]
    w = np.full(k, float(lower))
    free = np.zeros(k, bool)
    blocked = np.zeros(k, bool)
    scale = tol * max(float(np.abs(g).max(initial=0.0)), 1e-300)
    slack = 1e-12 * (upper - lower)

    def descend(w: np.ndarray, free: np.ndarray) -> np.ndarray:
        """The inner loop: from the feasible ``w``, towards the free variables' optimum with the
        others held, binding (in ``free``) the variables that reach a bound on the way."""
        for _ in range(k + 1):
            f = np.flatnonzero(free)
            z = w.copy()
            z[f] = np.linalg.solve(h[np.ix_(f, f)], g[f] - h[np.ix_(f, ~free)] @ w[~free])
            outside = (z[f] < lower - slack) | (z[f] > upper + slack)
            if not outside.any():
                return np.clip(z, lower, upper)
            d = z[f] - w[f]
            with np.errstate(divide="ignore", invalid="ignore"):
                reach = np.where(z[f] < lower - slack, (lower - w[f]) / d,
                                 np.where(z[f] > upper + slack, (upper - w[f]) / d, np.inf))
            alpha = float(np.clip(reach.min(), 0.0, 1.0))
            w[f] = np.clip(w[f] + alpha * d, lower, upper)
            at = (reach <= alpha + 1e-15) | (w[f] <= lower) | (w[f] >= upper)
            hit = f[at]
            # exactly on the bound it reached (a step of alpha * d can stop a rounding error short)
            w[hit] = np.where(z[hit] < lower - slack, lower, np.where(z[hit] > upper + slack, upper,
                                                                      np.where(w[hit] - lower < upper - w[hit], lower, upper)))
            free[hit] = False
            if not free.any():
                break
        return w

    if start is not None:
        start = np.asarray(start, np.float64)
        if start.shape != (k,) or not np.isfinite(start).all():
            raise ValueError(f"start must be {k} finite weights, got shape {start.shape}")
        w = np.clip(start, lower, upper)
        w[w - lower <= slack] = lower
        w[upper - w <= slack] = upper
        free = (w > lower) & (w < upper)
        if free.any():
            w = descend(w, free)
    for _ in range(10 * k + 20):
        grad = h @ w - g
        push = np.where(~free & (w <= lower), -grad, 0.0) + np.where(~free & (w >= upper), grad, 0.0)
        push[blocked] = 0.0
        j = int(np.argmax(push))
        if push[j] <= scale:
            return w
        before = w.copy()
        free[j] = True
        w = descend(w, free)
        if not free[j] and np.array_equal(w, before):
            blocked[j] = True  # freed and bound again without a move: skip it until something moves
        else:
            blocked[:] = False
    return w  # not reached for a positive definite h (each step that moves lowers the objective)


class ArkitReadout:
    """The ARKit readout of a bundle.

    Attributes:
        names: the blendshape names (``model["arkit"]["names"]``, ARKit's order).
        shapes: ``[n_arkit, n_vertices, 3] float32`` the blendshapes' offsets on the mean face.
    """

    #: relative ridge that keeps the normal matrix positive definite where blendshapes coincide in
    #: the expression space (or are empty: ``tongueOut``), far below any weight's precision
    RIDGE = 1e-9

    def __init__(self, bundle: Bundle):
        if not self.available(bundle):
            raise BundleError(f"bundle {bundle.root} has no ARKit readout (contract 1.3: fv-export arkit adds one)")
        self.bundle = bundle
        self.names: tuple[str, ...] = tuple(bundle.manifest.model["arkit"]["names"])
        self.shapes = bundle.array(ArkitNames.SHAPES).astype(np.float32).reshape(len(self.names), -1, 3)
        self._std = bundle.array(Names.EXP_STD).astype(np.float64)
        self._basis = bundle.array(Names.EXP_BASIS).astype(np.float32)
        gram = self._basis.astype(np.float64) @ self._basis.T.astype(np.float64)
        self._gram = gram
        self._metric = (self._std[:, None] * gram) * self._std[None, :]  # |(c * std) @ basis|^2 = c^T M c
        self._mean = bundle.array(Names.MEAN_SHAPE).astype(np.float64)
        self._triangles = bundle.array(Names.TRIANGLES)
        self._normal: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # the last coefficients' (c, cm, h)
        self._on_mean = self.coefficients(None)

    @staticmethod
    def available(bundle: Bundle) -> bool:
        """Whether ``bundle`` has an ARKit readout (contract 1.3 bundles written with one)."""
        return ArkitNames.SHAPES in bundle.manifest.arrays

    def coefficients(self, identity: np.ndarray | None = None) -> np.ndarray:
        """``[n_arkit, n_exp] float64`` the expression coefficients of the blendshapes on the
        neutral face ``identity [n_vertices, 3]`` (moved there by deformation transfer; ``None``:
        the mean face, the shapes as stored)."""
        if identity is None and hasattr(self, "_on_mean"):
            return self._on_mean
        shapes, key = self.shapes, None
        if identity is not None:
            identity = np.asarray(identity, np.float64)
            if identity.shape != self._mean.shape or not np.isfinite(identity).all():
                raise ValueError(f"identity must be finite vertices of shape {self._mean.shape}, got {identity.shape}")
            key = identity.tobytes()
            last = getattr(self, "_last", None)
            if last is not None and last[0] == key:  # the same face again (a fit's params and its mesh.glb)
                return last[1]
            jac = deformation_jacobians(self._mean, identity, self._triangles).astype(np.float32)
            shapes = transfer_offsets(jac, shapes)
        flat = shapes.reshape(len(shapes), -1)
        scaled = np.linalg.solve(self._gram, (self._basis @ flat.T).astype(np.float64)).T  # c * std
        out = scaled / self._std[None, :]
        if key is not None:
            out.flags.writeable = False
            self._last = (key, out)
        return out

    def weights(self, exp: np.ndarray, identity: np.ndarray | None = None,
                coefficients: np.ndarray | None = None, start: np.ndarray | None = None) -> np.ndarray:
        """``[n_arkit] float32`` weights in [0, 1] of the expression coefficients ``exp [n_exp]`` on
        the neutral face ``identity`` (``None``: the mean face); ``coefficients``: the
        :meth:`coefficients` of that face where the caller has them; ``start``: weights near the
        answer (a track's previous frame), which only make the solve faster
        (:func:`bounded_least_squares`)."""
        exp = np.asarray(exp, np.float64)
        if exp.shape != self._std.shape or not np.isfinite(exp).all():
            raise ValueError(f"exp must be {len(self._std)} finite coefficients, got shape {exp.shape}")
        c = self.coefficients(identity) if coefficients is None else coefficients
        cm, h = self._normal_equations(np.asarray(c, np.float64))
        return bounded_least_squares(h, cm @ exp, start=start).astype(np.float32)

    def _normal_equations(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(c M [n_arkit, n_exp], h [n_arkit, n_arkit])`` of the readout's least squares for the
        blendshape coefficients ``c``, kept for the last ``c`` (a track reads every frame out on
        one identity)."""
        last = self._normal
        if last is not None and last[0].shape == c.shape and np.array_equal(last[0], c):
            return last[1], last[2]
        cm = c @ self._metric
        h = cm @ c.T
        h += self.RIDGE * max(float(np.trace(h)) / len(h), 1e-30) * np.eye(len(h))
        self._normal = (c.copy(), cm, h)
        return cm, h

    def expression(self, weights: np.ndarray, identity: np.ndarray | None = None) -> np.ndarray:
        """``[n_exp] float32`` the expression coefficients of ARKit ``weights [n_arkit]`` on the
        neutral face ``identity`` (``None``: the mean face): how an app drives the model."""
        return (np.asarray(weights, np.float64) @ self.coefficients(identity)).astype(np.float32)

    def as_dict(self, weights: np.ndarray) -> dict[str, float]:
        """``weights [n_arkit]`` by name (JSON-ready floats, 5 decimals), in ARKit's order."""
        return {n: round(float(w), 5) for n, w in zip(self.names, weights)}

    def targets(self, coefficients: np.ndarray) -> np.ndarray:
        """``[n_arkit, n_vertices, 3] float32`` each read-out blendshape's vertex offsets at weight 1
        (model frame and units) from its :meth:`coefficients`: the glTF morph targets."""
        out = (np.asarray(coefficients, np.float64) * self._std[None, :]).astype(np.float32) @ self._basis
        return out.reshape(len(self.names), -1, 3)


_READOUTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def readout_of(bundle: Bundle) -> ArkitReadout | None:
    """The :class:`ArkitReadout` of ``bundle`` (made once per bundle), ``None`` without one."""
    if not ArkitReadout.available(bundle):
        return None
    if bundle not in _READOUTS:
        _READOUTS[bundle] = ArkitReadout(bundle)
    return _READOUTS[bundle]


def arkit_weights(bundle: Bundle, exp: np.ndarray, identity: np.ndarray | None = None) -> dict[str, float] | None:
    """``{name: weight}`` of ``exp`` on the neutral face ``identity`` where ``bundle`` has an ARKit
    readout, else ``None``."""
    readout = readout_of(bundle)
    return None if readout is None else readout.as_dict(readout.weights(exp, identity))


@dataclass(frozen=True)
class ArkitFit:
    """The ARKit readout of one fitted face.

    Attributes:
        names: the blendshape names, ARKit's order.
        weights: ``[n_arkit] float32`` in [0, 1].
        coefficients: ``[n_arkit, n_exp] float64`` the read-out blendshapes' expression
            coefficients on the fitted identity (:meth:`ArkitReadout.coefficients`).
        neutral: ``[n_vertices, 3] float32`` the fitted face without its expression.
        readout: the bundle's :class:`ArkitReadout`.
    """

    names: tuple[str, ...]
    weights: np.ndarray
    coefficients: np.ndarray
    neutral: np.ndarray
    readout: ArkitReadout

    def targets(self) -> np.ndarray:
        """``[n_arkit, n_vertices, 3] float32`` the read-out blendshapes' offsets at weight 1 on
        this face: ``neutral + weights @ targets`` is the fitted face up to the readout's residual."""
        return self.readout.targets(self.coefficients)

    def as_dict(self) -> dict[str, float]:
        """``{name: weight}`` (5 decimals), ARKit's order: ``params.json``'s ``arkit``."""
        return {n: round(float(w), 5) for n, w in zip(self.names, self.weights)}


def read_fit(bundle: Bundle, vertices: np.ndarray, exp: np.ndarray) -> ArkitFit | None:
    """The readout of a fitted face (``vertices [n_vertices, 3]`` with the expression ``exp
    [n_exp]``) on its own identity, ``None`` where ``bundle`` has no ARKit readout."""
    readout = readout_of(bundle)
    if readout is None:
        return None
    exp = np.asarray(exp, np.float32)
    offsets = (exp * bundle.array(Names.EXP_STD)) @ readout._basis  # the float32 basis it holds
    neutral = (np.asarray(vertices, np.float32).reshape(-1) - offsets).reshape(-1, 3)
    coefficients = readout.coefficients(neutral)
    weights = readout.weights(exp, coefficients=coefficients)
    return ArkitFit(readout.names, weights, coefficients, neutral, readout)


def fit_weights(bundle: Bundle, vertices: np.ndarray, exp: np.ndarray) -> dict[str, float] | None:
    """:meth:`ArkitFit.as_dict` of :func:`read_fit` (``None`` without an ARKit readout)."""
    fit = read_fit(bundle, vertices, exp)
    return None if fit is None else fit.as_dict()
