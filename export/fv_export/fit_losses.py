"""The fitting losses of the base model (paper §4.3, L = L_lms + L_photo + L_reg), in torch.

One place for the losses: :mod:`fv_export.grad_graphs` traces them (with their gradients)
into ONNX, and the torch reference fitter runs them through autograd.

Conventions (docs/design.md §6; also recorded in the bundle manifest):
- model frame: x to the subject's left, y up, z out of the face; centimetres;
- pose ``[6]``: Euler angles ``(rx, ry, rz)`` in radians, ``R = Rz @ Ry @ Rx``, then the
  translation ``(tx, ty, tz)``: ``X_cam = R @ v + t``;
- camera: a pinhole at the origin looking down -z (y up); ``camera [3] = (f, cx, cy)`` in
  pixels; a point projects to ``u = cx + f * X / d``, ``v = cy - f * Y / d`` with depth
  ``d = -Z`` (image pixels, origin at the top-left corner, v down);
- light ``[27]``: 9 second-order spherical-harmonics coefficients per RGB channel
  (``light.reshape(3, 9)``), applied to camera-space normals.

Layout. Inside the losses, per-point quantities are coordinate-major, ``[k, m]`` (one row per
coordinate or attribute, one column per vertex, landmark or pixel: the ``_cols`` functions), and
gathers and scatters over the mesh work on row-major ``[m, k]`` tables (transposed at the
boundary), with ``index_select`` (an ONNX ``Gather``, twice as fast in onnxruntime as the
``GatherND`` of an indexing). onnxruntime broadcasts ``[m, k]`` against ``[m, 1]``, ``[1, k]`` or a scalar, for
small ``k``, one row at a time (30 to 100 times slower than the same work in ``[k, m]``:
``benchmarks/grad_graph_speed.py``); ``[k, m]`` against ``[1, m]`` or ``[k, 1]`` is vectorised. The public functions keep the row-major shapes of their docstrings.
"""

from __future__ import annotations

import math

import torch

EPS = 1e-8


def euler_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """``[3]`` Euler angles (rx, ry, rz) -> ``[3, 3]`` rotation ``Rz @ Ry @ Rx``."""
    cx, cy, cz = torch.cos(angles[0]), torch.cos(angles[1]), torch.cos(angles[2])
    sx, sy, sz = torch.sin(angles[0]), torch.sin(angles[1]), torch.sin(angles[2])
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx]).reshape(3, 3)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy]).reshape(3, 3)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one]).reshape(3, 3)
    return rz @ ry @ rx


def rows(x: torch.Tensor, idx: tuple[int, ...], scale: tuple[float, ...] | None = None) -> torch.Tensor:
    """``x[idx] * scale`` of a coordinate-major ``x [k, m]`` -> ``[len(idx), m]``, as a matmul
    with a constant selection matrix: the gradient of an index is a scatter into a zero tensor
    (one ScatterND per row in ONNX), the gradient of a matmul a matmul."""
    sel = [[0.0] * x.shape[0] for _ in idx]
    for j, i in enumerate(idx):
        sel[j][i] = 1.0 if scale is None else scale[j]
    return torch.tensor(sel, dtype=x.dtype) @ x


def model_to_camera_cols(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """``[3, m]`` model-frame points -> ``[3, m]`` camera-frame points under ``pose [6]``."""
    return euler_to_matrix(pose[:3]) @ points + pose[3:].reshape(3, 1)


def camera_to_screen_cols(points: torch.Tensor, camera: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``[3, m]`` camera-frame points -> (``[2, m]`` image pixels, ``[1, m]`` positive depth)."""
    depth = rows(points, (2,), (-1.0,))
    uv = camera[1:3].reshape(2, 1) + camera[0] * rows(points, (0, 1), (1.0, -1.0)) / depth
    return uv, depth


def model_to_camera(vertices: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """``[n, 3]`` model-frame points -> ``[n, 3]`` camera-frame points under ``pose [6]``."""
    return model_to_camera_cols(vertices.T, pose).T


def camera_to_screen(points: torch.Tensor, camera: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``[n, 3]`` camera-frame points -> (``[n, 2]`` image pixels, ``[n]`` positive depth)."""
    uv, depth = camera_to_screen_cols(points.T, camera)
    return uv.T, depth.reshape(-1)


def linear_offset(coeffs: torch.Tensor, std: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """``(coeffs [k] * std [k]) @ basis [k, 3n]`` -> ``[3n]`` (a float16 basis is cast)."""
    return (coeffs * std) @ basis.float()


def face_vertices(shape, exp, mean_shape, shape_basis, shape_std, exp_basis, exp_std) -> torch.Tensor:
    """Base-model geometry: ``[n, 3]``."""
    flat = mean_shape.reshape(-1) + linear_offset(shape, shape_std, shape_basis) + linear_offset(exp, exp_std, exp_basis)
    return flat.reshape(-1, 3)


def landmark_points_cols(shape, exp, mean_shape, shape_basis, shape_std, exp_basis, exp_std,
                       lm_vertices, lm_bary) -> torch.Tensor:
    """The landmarks on the surface, ``[3, L]``, computed from the basis columns of their
    triangles' corners only (the landmark stage needs no other vertex). ``lm_vertices [L, 3]``
    int, ``lm_bary [L, 3]``."""
    # columns ordered (coordinate, corner, landmark), so the corners come out as [3, 3, L]
    cols = (torch.arange(3).reshape(3, 1, 1) + 3 * lm_vertices.T.reshape(1, 3, -1)).reshape(-1)  # [9L]
    flat = (mean_shape.reshape(-1)[cols] + (shape * shape_std) @ shape_basis[:, cols].float()
            + (exp * exp_std) @ exp_basis[:, cols].float())
    return (flat.reshape(3, 3, -1) * lm_bary.T.reshape(1, 3, -1)).sum(dim=1)


def surface_points_cols(vertices: torch.Tensor, lm_vertices: torch.Tensor, lm_bary: torch.Tensor) -> torch.Tensor:
    """Landmarks on the surface: ``vertices [n, 3]``, ``lm_vertices [L, 3]`` int, ``lm_bary [L, 3]`` -> ``[3, L]``."""
    corners = vertices.index_select(0, lm_vertices.reshape(-1)).reshape(-1, 3, 3).permute(2, 1, 0)  # [3, 3 corners, L]
    return (corners * lm_bary.T.reshape(1, 3, -1)).sum(dim=1)


def landmark_points(vertices: torch.Tensor, lm_vertices: torch.Tensor, lm_bary: torch.Tensor) -> torch.Tensor:
    """Landmarks on the surface: ``vertices [n,3]``, ``lm_vertices [L,3]`` int, ``lm_bary [L,3]`` -> ``[L,3]``."""
    return surface_points_cols(vertices, lm_vertices, lm_bary).T


def face_colours(tex, mean_tex, tex_basis, tex_std) -> torch.Tensor:
    """Base-model albedo: ``[n, 3]``."""
    return (mean_tex.reshape(-1) + linear_offset(tex, tex_std, tex_basis)).reshape(-1, 3)


def safe_normalize_cols(v: torch.Tensor) -> torch.Tensor:
    """Columns of ``v [3, m]`` scaled to unit length; zero columns stay zero with finite gradients.

    Each column's squared length is summed by a matmul with a ``[3, 3]`` matrix of ones, so that
    it comes out ``[3, m]`` and the scaling multiplies tensors of one shape: onnxruntime moves
    transposes across element-wise ops, and a ``[m, 3]`` times ``[m, 1]`` broadcast is one of its
    slow row-at-a-time cases (see the module docstring)."""
    ones = torch.ones(v.shape[0], v.shape[0], dtype=v.dtype)
    return v * torch.rsqrt(ones @ (v * v) + EPS)


def cross_cols(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Column-wise cross product of ``[3, m]`` tensors."""
    return rows(a, (1, 2, 0)) * rows(b, (2, 0, 1)) - rows(a, (2, 0, 1)) * rows(b, (1, 2, 0))


def vertex_normals_cols(vertices: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals ``[3, n]`` of ``vertices [3, n]``, ``triangles [t, 3]``."""
    table = vertices.T  # [n, 3]: rows are gathered and scattered
    a, b, c = (table.index_select(0, triangles[:, k]).T for k in range(3))  # [3, t] each
    face_n = cross_cols(b - a, c - a).T  # [t, 3]
    acc = torch.zeros_like(table)
    for k in range(3):
        acc = acc.index_add(0, triangles[:, k], face_n)
    return safe_normalize_cols(acc.T)


def vertex_normals(vertices: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals ``[n, 3]`` of ``vertices [n, 3]``, ``triangles [t, 3]``."""
    return vertex_normals_cols(vertices.T, triangles).T


def sh_basis_cols(normals: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to band 2 (Lambertian-convolved, Ramamoorthi & Hanrahan
    2001 constants folded in) of unit normals ``[3, p]`` -> ``[9, p]``:
    ``[1, y, z, x, xy, yz, 3z^2 - 1, xz, x^2 - y^2]`` times their constants."""
    a0, a1, a2 = math.pi, 2 * math.pi / 3, math.pi / 4
    c0 = 1 / math.sqrt(4 * math.pi)
    c1 = math.sqrt(3 / (4 * math.pi))
    c2 = 3 * math.sqrt(5 / (12 * math.pi))
    k1, k2, k3 = a1 * c1, a2 * c2, a2 * 0.5 * c2 / math.sqrt(3)
    linear = rows(normals, (1, 2, 0), (-k1, k1, -k1))
    # products xy, yz, zz, xz, xx, yy, then the five band-2 terms as their combinations
    prod = rows(normals, (0, 1, 2, 0, 0, 1)) * rows(normals, (1, 2, 2, 2, 0, 1))  # [6, p]
    mix = [[0.0] * 6 for _ in range(5)]
    mix[0][0], mix[1][1], mix[2][2], mix[3][3] = k2, -k2, 3 * k3, -k2
    mix[4][4], mix[4][5] = a2 * 0.5 * c2, -a2 * 0.5 * c2
    offset = torch.tensor([[0.0], [0.0], [-k3], [0.0], [0.0]], dtype=normals.dtype)
    quadratic = torch.tensor(mix, dtype=normals.dtype) @ prod + offset
    constant = torch.full_like(linear[:1], a0 * c0)
    return torch.cat([constant, linear, quadratic], dim=0)


def sh_basis(normals: torch.Tensor) -> torch.Tensor:
    """:func:`sh_basis_cols` of row-major unit normals: ``[p, 3]`` -> ``[p, 9]``."""
    return sh_basis_cols(normals.T).T


def landmark_term(points: torch.Tensor, pose, camera, lm_target, lm_weight, lm_depth
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Landmark terms of the model's surface points ``points [3, L]`` (model frame, coordinate-major).

    Returns ``(l_2d, l_depth, uv [L, 2])``: ``l_2d`` the weighted mean squared pixel distance
    to ``lm_target [L, 2]``; ``l_depth`` the weighted mean squared difference between the
    points' relative depth in pixels, ``f (d - d_mean) / d_mean`` (negative towards the
    camera), and ``lm_depth [L]`` minus its weighted mean (the MediaPipe landmarks' z, which
    uses the scale of x); weights ``lm_weight [L]``.
    """
    uv, depth = camera_to_screen_cols(model_to_camera_cols(points, pose), camera)  # [2, L], [1, L]
    depth = depth.reshape(-1)
    total = lm_weight.sum() + EPS
    l_2d = (((uv - lm_target.T) ** 2).sum(dim=0) * lm_weight).sum() / total
    mean_depth = (depth * lm_weight).sum() / total
    rel = camera[0] * (depth - mean_depth) / mean_depth
    target = lm_depth - (lm_depth * lm_weight).sum() / total
    l_depth = ((rel - target) ** 2 * lm_weight).sum() / total
    return l_2d, l_depth, uv.T


def shade_pixels_cols(vertices, colours, pose, light, camera, triangles, pixel_xy, pixel_tri) -> torch.Tensor:
    """Render given pixels with SH lighting: the differentiable shading of docs/design.md §5.

    Args:
        vertices: ``[n, 3]`` model frame; colours: ``[n, 3]`` albedo.
        pose ``[6]``, light ``[27]``, camera ``[3]``: see the module docstring.
        triangles: ``[t, 3]`` int.
        pixel_xy: ``[p, 2]`` pixel centres (image pixels) covered by the mesh.
        pixel_tri: ``[p]`` int, the visible triangle at each pixel (from a rasterizer).

    Returns ``[3, p]`` shaded colour (coordinate-major): albedo (perspective-correct
    barycentric interpolation) times the SH irradiance of the interpolated camera-space normal.
    """
    cam = model_to_camera_cols(vertices.T, pose)  # [3, n]
    screen, depth = camera_to_screen_cols(cam, camera)
    normals = vertex_normals_cols(cam, triangles)
    corners = triangles.index_select(0, pixel_tri)  # [p, 3]
    # one row-major table of per-vertex attributes, gathered once per corner, then [9, p]
    table = torch.cat([screen, depth, normals, colours.T], dim=0).T  # [n, 9]
    t0, t1, t2 = (table.index_select(0, corners[:, k]).T for k in range(3))  # [9, p] each
    xy = (0, 1)
    a, b, c = rows(t0, xy), rows(t1, xy), rows(t2, xy)
    pxy = pixel_xy.T  # [2, p]
    ones = torch.ones(1, 2, dtype=a.dtype)

    def cross2(u, v):  # u0 v1 - u1 v0, [1, p]
        return ones @ (u * rows(v, (1, 0), (1.0, -1.0)))

    area = cross2(b - a, c - a)
    area = torch.where(area.abs() > EPS, area, torch.full_like(area, EPS))
    l0 = cross2(b - pxy, c - pxy) / area
    l1 = cross2(c - pxy, a - pxy) / area
    l2 = 1.0 - l0 - l1
    w0, w1, w2 = l0 / rows(t0, (2,)), l1 / rows(t1, (2,)), l2 / rows(t2, (2,))
    total = w0 + w1 + w2
    w0, w1, w2 = w0 / total, w1 / total, w2 / total  # perspective-correct barycentrics, [1, p] each
    attrs = (3, 4, 5, 6, 7, 8)  # normal, albedo
    mixed = rows(t0, attrs) * w0 + rows(t1, attrs) * w1 + rows(t2, attrs) * w2  # [6, p]
    normal = safe_normalize_cols(rows(mixed, (0, 1, 2)))
    albedo = rows(mixed, (3, 4, 5))
    return albedo * (light.reshape(3, 9) @ sh_basis_cols(normal))


def shade_pixels(vertices, colours, pose, light, camera, triangles, pixel_xy, pixel_tri) -> torch.Tensor:
    """:func:`shade_pixels_cols` transposed: ``[p, 3]``."""
    return shade_pixels_cols(vertices, colours, pose, light, camera, triangles, pixel_xy, pixel_tri).T


def photometric_term(rendered, pixel_rgb, pixel_weight) -> torch.Tensor:
    """Weighted mean over pixels of the squared RGB error: ``rendered [3, p]`` (coordinate-major),
    ``pixel_rgb [p, 3]``, ``pixel_weight [p]`` -> scalar."""
    err = ((rendered - pixel_rgb.T) ** 2).sum(dim=0)
    return (err * pixel_weight).sum() / (pixel_weight.sum() + EPS)


def l2(x: torch.Tensor) -> torch.Tensor:
    """Squared L2 norm (the regulariser of unit-variance coefficients)."""
    return (x * x).sum()
