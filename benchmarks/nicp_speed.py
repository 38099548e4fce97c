"""Speed and accuracy of the non-rigid ICP on the ICT face: the exact per-vertex Amberg solve
against the deformation-graph path (and variants), on the same synthetic scans.

    python benchmarks/nicp_speed.py [--scenes 3] [--points 40000] [--no-exact] [--mmd]

A scene: the ICT face template (9,409 vertices) is registered to a deformed copy of itself —
a random ICT identity and expression, plus a smooth non-linear bump field (six Gaussian
bumps, about 5 mm, random directions), moved by a random rigid motion — given as a cloud of
points sampled uniformly on that surface (with interpolated normals, 0.2 mm noise), with 468
landmarks as (triangle, barycentrics) on the template (spread over the face, 1 mm noise,
random per-landmark weights). The template is pre-aligned by a similarity on the landmarks
(:func:`rigid_align`), then registered with the default schedule (5 stages x 3 rounds).

Columns: seconds per registration, wall and CPU time of this process (median over scenes; on a
shared machine the CPU time is the one to compare, every step being single-threaded; the
template's one-off preparation, shared by all registrations of a topology, is listed apart),
factorizations, and the error of
the registered vertices against their true deformed positions (mean and 95th percentile over
all vertices, mm) and their distance to the true surface (mean, mm). ``--mmd`` also times one
factorization of the old code's ``splu(permc_spec="MMD_AT_PLUS_A")`` on the exact system
(about 100 s). Skips with a message without ``../shared/data/ict-facekit-light``. Not a test:
the numbers depend on the machine (and on what else runs on it).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy
from scipy.spatial import cKDTree

import fv_training.registration.nonrigid_icp as nicp
from fv_training.registration.mesh_tools import mesh_edges, rigid_align
from fv_runtime.render import vertex_normals
from fv_training.models.ict_prior import load_face_prior
from fv_training.models.sampling import expression_weights, sample_identities

PRIOR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ict-facekit-light"
N_LANDMARKS = 468


def random_rotation(rng: np.random.Generator, degrees: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.deg2rad(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def landmark_embedding(prior, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """468 (triangle, barycentrics) spread over the narrow face by farthest-point sampling."""
    v, t = prior.neutral.astype(np.float64), prior.triangles.astype(np.int64)
    narrow = np.flatnonzero((t < 6706).all(1))
    cent = v[t[narrow]].mean(1)
    pick = [int(rng.integers(len(narrow)))]
    d = np.linalg.norm(cent - cent[pick[0]], axis=1)
    for _ in range(N_LANDMARKS - 1):
        pick.append(int(d.argmax()))
        d = np.minimum(d, np.linalg.norm(cent - cent[pick[-1]], axis=1))
    return narrow[pick], rng.dirichlet(np.ones(3) * 2, N_LANDMARKS)


def make_scene(prior, lm_tri, lm_bary, rng: np.random.Generator, n_points: int) -> dict:
    tri = prior.triangles.astype(np.int64)
    gt = sample_identities(prior, 1, rng)[0].astype(np.float64)
    gt = gt + np.tensordot(expression_weights(prior, 1, rng)[0], prior.exp_deltas, 1)
    centres = gt[rng.choice(len(gt), 6, replace=False)]
    dirs = rng.normal(size=(6, 3))
    dirs *= rng.uniform(0.3, 0.6, (6, 1)) / np.linalg.norm(dirs, axis=1, keepdims=True)  # 3-6 mm
    r = np.linalg.norm(gt[:, None] - centres[None], axis=2)
    gt = gt + np.einsum("nb,bd->nd", np.exp(-((r / 2.5) ** 2)), dirs)
    rot, shift = random_rotation(rng, 8.0), rng.normal(size=3)
    gt = gt @ rot.T + shift
    area = np.linalg.norm(np.cross(gt[tri[:, 1]] - gt[tri[:, 0]], gt[tri[:, 2]] - gt[tri[:, 0]]), axis=1)
    f = rng.choice(len(tri), n_points, p=area / area.sum())
    b = rng.dirichlet(np.ones(3), n_points)
    points = np.einsum("kj,kjd->kd", b, gt[tri[f]]) + rng.normal(scale=0.02, size=(n_points, 3))
    normals = np.einsum("kj,kjd->kd", b, vertex_normals(gt, tri, dtype=np.float64)[tri[f]])
    lm = np.einsum("kj,kjd->kd", lm_bary, gt[tri[lm_tri]]) + rng.normal(scale=0.1, size=(len(lm_tri), 3))
    dense_f = rng.integers(0, len(tri), 300_000)
    dense = np.einsum("kj,kjd->kd", rng.dirichlet(np.ones(3), 300_000), gt[tri[dense_f]])
    return {"gt": gt, "points": points, "normals": normals, "landmarks": lm,
            "lm_weight": rng.uniform(0.3, 1.0, len(lm)), "surface": cKDTree(dense)}


def run(prior, scene, lm_tri, lm_bary, config, prepared):
    tri = prior.triangles.astype(np.int64)
    tmpl = prior.neutral.astype(np.float64)
    tmpl_lm = np.einsum("kj,kjd->kd", lm_bary, tmpl[tri[lm_tri]])
    start = rigid_align(tmpl_lm, scene["landmarks"]).apply(tmpl)
    calls = []
    factor = nicp.factor_spd

    def counted(a):
        c0 = time.process_time()
        f = factor(a)
        calls.append(time.process_time() - c0)
        return f

    nicp.factor_spd = counted
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        res = nicp.nonrigid_icp(start, tri, scene["points"], scene["normals"], config,
                                target_landmarks=scene["landmarks"], template_landmark_bary=(lm_tri, lm_bary),
                                landmark_point_weights=scene["lm_weight"], prepared=prepared)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        nicp.factor_spd = factor
    d = np.linalg.norm(res.vertices - scene["gt"], axis=1) * 10
    return {"seconds": seconds, "cpu": cpu, "factor": sum(calls), "n_factor": len(calls), "mean": d.mean(),
            "p95": np.percentile(d, 95), "surface": scene["surface"].query(res.vertices)[0].mean() * 10}


def time_mmd(prior) -> float:
    """One factorization as the old code did it: the exact system of the first round, MMD."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    v, tri = prior.neutral.astype(np.float64), prior.triangles.astype(np.int64)
    edges, _ = mesh_edges(tri)
    n, e = len(v), len(edges)
    vh = np.c_[(v - v.mean(0)) / np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1).mean(), np.ones(n)]
    inc = sp.csr_matrix((np.r_[-np.ones(e), np.ones(e)], (np.r_[np.arange(e), np.arange(e)], np.r_[edges[:, 0], edges[:, 1]])),
                        shape=(e, n))
    blocks = vh[:, :, None] * vh[:, None, :] + 1e-6 * np.eye(4)
    a = (50.0**2 * sp.kron(inc.T @ inc, sp.eye(4)) + sp.block_diag(list(blocks))).tocsc()
    t0 = time.perf_counter()
    spla.splu(a, permc_spec="MMD_AT_PLUS_A")
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=3)
    p.add_argument("--points", type=int, default=40000)
    p.add_argument("--no-exact", action="store_true", help="skip the exact solver (about 5 s a registration)")
    p.add_argument("--mmd", action="store_true", help="also time the old MMD factorization (about 100 s)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if not PRIOR.is_dir():
        print(f"skipped: the ICT prior is not at {PRIOR.resolve()} (../shared/data of the repository)")
        sys.exit(0)
    prior = load_face_prior(PRIOR)
    rng = np.random.default_rng(args.seed)
    lm_tri, lm_bary = landmark_embedding(prior, rng)
    solvers = {}
    if not args.no_exact:
        solvers["exact (per-vertex Amberg)"] = nicp.NICPConfig(impl="exact")
    solvers["graph 500 nodes + 1 vertex stage (default)"] = nicp.NICPConfig()
    solvers["graph 500 nodes, no vertex stage"] = nicp.NICPConfig(vertex_stages=0)
    solvers["graph 250 nodes + 1 vertex stage"] = nicp.NICPConfig(graph_nodes=250)
    solvers["graph 1000 nodes + 1 vertex stage"] = nicp.NICPConfig(graph_nodes=1000)
    tmpl, tri = prior.neutral.astype(np.float64), prior.triangles.astype(np.int64)
    prepared, prep_s = {}, {}
    for name, cfg in solvers.items():
        t0 = time.perf_counter()
        prepared[name] = nicp.prepare_template(tmpl, tri, cfg)
        prep_s[name] = time.perf_counter() - t0
    scenes = [make_scene(prior, lm_tri, lm_bary, rng, args.points) for _ in range(args.scenes)]
    stats = {name: [] for name in solvers}
    for scene in scenes:  # interleaved, so load changes hit every solver alike
        for name, cfg in solvers.items():
            stats[name].append(run(prior, scene, lm_tri, lm_bary, cfg, prepared[name]))
    mmd = time_mmd(prior) if args.mmd else None
    before = np.median([np.linalg.norm(rigid_align(np.einsum("kj,kjd->kd", lm_bary, tmpl[tri[lm_tri]]),
                                                        s["landmarks"]).apply(tmpl) - s["gt"], axis=1).mean() * 10
                        for s in scenes])
    print(f"machine   {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
          f"{platform.system()} {platform.release()}, load average {os.getloadavg()[0]:.1f}")
    print(f"versions  python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}")
    print(f"scenes    {args.scenes} x (ICT template {len(tmpl)} vertices -> {args.points} points, "
          f"{N_LANDMARKS} barycentric landmarks); schedule {nicp.NICPConfig().stiffness} x "
          f"{nicp.NICPConfig().iterations} rounds; error after the landmark similarity alone: {before:.2f} mm")
    base_cpu = np.median([r["cpu"] for r in next(iter(stats.values()))])
    print("\n| solver | wall s / registration | CPU s / registration | factorizations (CPU s) | prepare s (once) "
          "| error mean mm | error p95 mm | to surface mm | speed-up (CPU) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, rs in stats.items():
        med = float(np.median([r["seconds"] for r in rs]))
        cpu = float(np.median([r["cpu"] for r in rs]))
        print(f"| {name} | {med:.2f} | {cpu:.2f} | {rs[0]['n_factor']} ({np.median([r['factor'] for r in rs]):.2f}) | "
              f"{prep_s[name]:.2f} | {np.mean([r['mean'] for r in rs]):.3f} | {np.mean([r['p95'] for r in rs]):.3f} | "
              f"{np.mean([r['surface'] for r in rs]):.3f} | {base_cpu / cpu:.1f}x |")
    if mmd is not None:
        print(f"\nold code's factorization (splu, MMD_AT_PLUS_A) of the exact system: {mmd:.1f} s each, "
              f"x 15 rounds = {15 * mmd / 60:.0f} min a registration")


if __name__ == "__main__":
    main()
