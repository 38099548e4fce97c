"""The paper's base model from registered data (coarse 100 + detailed 20 shape, 200 texture, 64
expression; the "w/o coarse" ablation), at tiny sizes on a small synthetic template."""

import numpy as np
import pytest

from fv_export.base_model_file import BaseModelArrays
from fv_training.models.base_model import BuildConfigError
from fv_training.synth.hybrid_dataset import DatasetWriter, Registration
from fv_training.models.paper_base_model import (
    PaperBaseConfig, PaperBaseError, Template, build_paper_base_model, canonicalize, robust_rigid_align,
)
from synthetic import grid_face, grid_triangles

G = 14  # 196 vertices
N_COARSE_MODES, N_EXTRA_MODES, N_EXP_MODES, N_TEX_MODES = 6, 3, 4, 3
N_COARSE, N_DETAILED_TRAIN, N_DETAILED_TEST, N_EXPRESSIONS = 30, 10, 2, 6
CONFIG = PaperBaseConfig(n_coarse_shape=8, n_detailed_shape=3, n_tex=4, n_exp=6, n_ablation_shape=5,
                         align_vertices=0)


def rotation(rng, max_deg):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(rng.uniform(-max_deg, max_deg))
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def bumps(vertices, n, rng, scale, rows=None):
    """``[n, v, 3]`` smooth modes (Gaussian bumps along random directions), centred on
    vertices of ``rows`` (default anywhere)."""
    pool = np.arange(len(vertices)) if rows is None else rows
    out = []
    for _ in range(n):
        c = vertices[rng.choice(pool)]
        w = np.exp(-((vertices - c) ** 2).sum(1) / (2 * 3.0 ** 2))
        out.append(w[:, None] * rng.normal(0, scale, 3))
    return np.asarray(out)


class World:
    """Registrations of a synthetic population: coarse identities span ``N_COARSE_MODES`` modes,
    detailed ones add ``N_EXTRA_MODES`` more; expressions are localized (lower face) modes."""

    def __init__(self, seed=0, per_scan_pose=True):
        rng = np.random.default_rng(seed)
        verts, uv = grid_face(G)
        self.template = Template(verts, grid_triangles(G), uv, grid_triangles(G), np.arange(68, dtype=np.int32),
                                 licence="test licence\n", source="test grid")
        n = len(verts)
        self.coarse_modes = bumps(verts, N_COARSE_MODES, rng, 0.8)
        self.extra_modes = bumps(verts, N_EXTRA_MODES, rng, 0.4)
        lower = np.flatnonzero(verts[:, 1] < -4)
        self.exp_modes = bumps(verts, N_EXP_MODES, rng, 0.5, rows=lower)
        tex_modes = bumps(verts, N_TEX_MODES, rng, 0.05)

        def pose(x):
            return (x @ rotation(rng, 30).T + rng.uniform(-5, 5, 3)).astype(np.float32)

        def colours():
            c = 0.5 + np.einsum("k,kvc->vc", rng.normal(size=N_TEX_MODES), tex_modes)
            return np.clip(c, 0, 1).astype(np.float32)

        self.coarse_shapes = verts + np.einsum("nk,kvc->nvc", rng.normal(size=(N_COARSE, N_COARSE_MODES)),
                                               self.coarse_modes)
        no_landmarks = np.zeros((0, 3), np.float32)
        self.coarse = [Registration(f"c{i:03d}", "coarse", pose(x), colours(), no_landmarks, f"c{i:03d}")
                       for i, x in enumerate(self.coarse_shapes)]
        self.detailed = []
        for i in range(N_DETAILED_TRAIN + N_DETAILED_TEST):
            x = (verts + np.einsum("k,kvc->vc", rng.normal(size=N_COARSE_MODES), self.coarse_modes)
                 + np.einsum("k,kvc->vc", rng.normal(size=N_EXTRA_MODES), self.extra_modes))
            rot, t = rotation(rng, 30), rng.uniform(-5, 5, 3)
            colour = colours()
            for e in range(N_EXPRESSIONS):
                shape = x + (np.einsum("k,kvc->vc", rng.uniform(0, 1, N_EXP_MODES), self.exp_modes) if e else 0)
                if per_scan_pose:
                    rot, t = rotation(rng, 30), rng.uniform(-5, 5, 3)
                self.detailed.append(Registration(
                    f"d{i:03d}_e{e:02d}", "detailed", (shape @ rot.T + t).astype(np.float32), colour,
                    np.zeros((0, 3), np.float32), f"d{i:03d}", e, "train" if i < N_DETAILED_TRAIN else "test"))
        assert n == G * G


def span_fraction(vectors, basis):
    """Fraction of each of ``vectors [k, D]``'s norm inside the row span of orthonormal ``basis``."""
    v = vectors.reshape(len(vectors), -1).astype(np.float64)
    b = basis.astype(np.float64)
    return np.linalg.norm(v @ b.T, axis=1) / np.linalg.norm(v, axis=1)


@pytest.fixture(scope="module")
def world():
    return World()


@pytest.fixture(scope="module")
def model(world):
    return build_paper_base_model(world.coarse, world.detailed, world.template, CONFIG)


def test_component_counts_and_orthonormal_bases(model):
    # expression: 4 modes, each seen through its identity's canonical rotation -> 6 kept, 4 dominate;
    # texture: 3 colour modes -> 3 of the 4 asked for
    assert model.dims() == {"shape": 8 + 3, "exp": 6, "tex": 3}
    b = model.meta["bases"]
    assert b["shape_coarse"] == {"kept": 8, "requested": 8, "samples": N_COARSE}
    assert b["shape_detailed"]["kept"] == 3 and b["shape_detailed"]["samples"] == N_DETAILED_TRAIN
    assert b["exp"] == {"kept": 6, "requested": 6, "samples": N_DETAILED_TRAIN * (N_EXPRESSIONS - 1)}
    assert b["tex"] == {"kept": 3, "requested": 4, "samples": N_COARSE}
    explained = dict(model.meta["explained_variance"]["exp"])
    assert explained[1] < 0.9 and explained[6] > 0.999
    for basis in (model.shape_basis, model.exp_basis, model.tex_basis):
        np.testing.assert_allclose(basis @ basis.T, np.eye(len(basis)), atol=1e-5)
    cross = model.shape_basis[:8] @ model.shape_basis[8:].T  # detailed rows orthogonal to coarse ones
    assert np.abs(cross).max() < 1e-5
    assert model.meta["name"] == "fv-base-paper"
    assert model.meta["sample_counts"]["detailed_not_train"] == N_DETAILED_TEST * N_EXPRESSIONS
    assert model.meta["licence_files"] == {"LICENSE.ict-facekit.txt": "test licence\n"}


def test_unit_variance_coefficients(world, model):
    n = len(world.template.neutral)
    coarse = np.stack([r.vertices for r in world.coarse])
    aligned, _, _, _ = canonicalize(coarse, world.template.neutral, np.arange(n), CONFIG.procrustes_iterations)
    x = aligned.reshape(len(aligned), -1) - model.mean_shape.reshape(-1)
    np.testing.assert_allclose(x.mean(0), 0, atol=1e-4)  # the mean is the canonical coarse mean
    coef = x @ model.shape_basis[:8].T / model.shape_std[:8]
    np.testing.assert_allclose(coef.std(0, ddof=1), 1, atol=1e-3)
    neutrals = np.stack([r.vertices for r in world.detailed if r.expression == 0 and r.split == "train"])
    det, _, _, _ = canonicalize(neutrals, model.mean_shape, np.arange(n), 1)
    y = det.reshape(len(det), -1) - model.mean_shape.reshape(-1)
    det_coef = y @ model.shape_basis[8:].T / model.shape_std[8:]
    np.testing.assert_allclose(np.sqrt((det_coef ** 2).mean(0)), 1, atol=1e-3)  # RMS from the coarse mean


def test_detailed_components_capture_what_the_coarse_data_miss(world, model):
    n = len(world.template.neutral)
    neutrals = np.stack([r.vertices for r in world.detailed if r.expression == 0 and r.split == "train"])
    det, _, _, _ = canonicalize(neutrals, model.mean_shape, np.arange(n), 1)
    x = det.reshape(len(det), -1).astype(np.float64) - model.mean_shape.reshape(-1)

    def residual(basis):
        return np.linalg.norm(x - (x @ basis.T) @ basis)

    coarse_only, full = residual(model.shape_basis[:8]), residual(model.shape_basis)
    assert coarse_only > 0.1 * np.linalg.norm(x)  # the extra modes matter
    assert full < 0.15 * coarse_only  # the 3 detailed components hold > 97% of the energy the coarse ones miss
    # the coarse components hold the coarse data (8 components for 6 modes + alignment)
    assert model.meta["explained_variance"]["shape_coarse"][-1][1] > 0.999


def test_expression_basis_spans_the_offsets_of_scans_in_other_poses(world, model):
    assert span_fraction(world.exp_modes, model.exp_basis).min() > 0.99
    plain = build_paper_base_model(world.coarse, world.detailed, world.template,
                                   PaperBaseConfig(**{**CONFIG.__dict__, "expression_alignment": "neutral"}))
    # the neutral's transform does not fit scans of the same person in other poses
    assert span_fraction(world.exp_modes, plain.exp_basis).min() < 0.9


def test_both_expression_alignments_agree_when_a_person_keeps_one_frame():
    same = World(seed=1, per_scan_pose=False)
    models = [build_paper_base_model(same.coarse, same.detailed, same.template,
                                     PaperBaseConfig(**{**CONFIG.__dict__, "expression_alignment": mode}))
              for mode in ("robust", "neutral")]
    for m in models:
        assert span_fraction(same.exp_modes, m.exp_basis).min() > 0.99
    cosines = np.linalg.svd(models[0].exp_basis[:N_EXP_MODES] @ models[1].exp_basis[:N_EXP_MODES].T)[1]
    assert cosines.min() > 0.999  # the same dominant subspace


def test_canonicalization_removes_a_random_rigid_pose(world):
    rng = np.random.default_rng(3)
    shapes = world.coarse_shapes[:10]
    posed = np.stack([x @ rotation(rng, 90).T + rng.uniform(-20, 20, 3) for x in shapes])
    idx = np.arange(shapes.shape[1])
    a, rot, t, rms = canonicalize(posed, world.template.neutral, idx, 3)
    b, _, _, _ = canonicalize(shapes, world.template.neutral, idx, 3)
    np.testing.assert_allclose(a, b, atol=1e-4)
    np.testing.assert_allclose(np.einsum("nij,nvj->nvi", rot, posed) + t[:, None], a, atol=1e-4)
    assert np.allclose(np.linalg.det(rot), 1) and (rms > 0).all()


def test_robust_alignment_follows_the_parts_that_did_not_move():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(400, 3)) * [8, 10, 4]
    moved = x.copy()
    moved[:80] += rng.normal(0, 1.5, (80, 3))  # a fifth of the points moves (the jaw)
    rot, t = rotation(rng, 40), rng.uniform(-5, 5, 3)
    r_est, t_est = robust_rigid_align(moved @ rot.T + t, x)  # back onto the unmoved points
    np.testing.assert_allclose(r_est @ rot, np.eye(3), atol=2e-3)
    np.testing.assert_allclose((x[80:] @ rot.T + t) @ r_est.T + t_est, x[80:], atol=0.02)


def test_ablation_uses_the_detailed_set_only_with_the_same_expression_basis(world, model):
    wo = build_paper_base_model(None, world.detailed, world.template, CONFIG, ablation=True)
    assert wo.meta["name"] == "fv-base-paper-wo-coarse" and "coarse" not in wo.meta["sources"]
    assert wo.dims()["shape"] == 5 and wo.meta["bases"]["shape"]["samples"] == N_DETAILED_TRAIN
    np.testing.assert_array_equal(wo.exp_basis, model.exp_basis)
    np.testing.assert_array_equal(wo.exp_std, model.exp_std)
    assert wo.meta["texture_source"] == "detailed neutral train registrations"
    assert wo.meta["bases"]["tex"]["samples"] == N_DETAILED_TRAIN
    np.testing.assert_allclose(wo.shape_basis @ wo.shape_basis.T, np.eye(5), atol=1e-5)


def test_fewer_components_than_asked_when_the_data_span_fewer(world, caplog):
    big = PaperBaseConfig(**{**CONFIG.__dict__, "n_coarse_shape": 50, "n_detailed_shape": 20})
    m = build_paper_base_model(world.coarse, world.detailed, world.template, big)
    assert m.meta["bases"]["shape_coarse"]["kept"] < 50 and m.meta["bases"]["shape_detailed"]["kept"] <= 20
    assert "keeping" in caplog.text
    np.testing.assert_allclose(m.shape_basis @ m.shape_basis.T, np.eye(len(m.shape_basis)), atol=1e-5)


def test_config_validation():
    with pytest.raises(PaperBaseError, match="n_exp must be a positive integer"):
        PaperBaseConfig(n_exp=0)
    with pytest.raises(PaperBaseError, match="expression_alignment must be one of"):
        PaperBaseConfig(expression_alignment="best")
    with pytest.raises(PaperBaseError, match="unknown option"):
        PaperBaseConfig.from_options(n_shapes=3)
    assert issubclass(PaperBaseError, BuildConfigError)  # the CLI's error handling covers it
    c = PaperBaseConfig.from_options(n_coarse_shape=None, n_tex=7)
    assert (c.n_coarse_shape, c.n_tex, c.n_detailed_shape) == (100, 7, 20)
    assert PaperBaseConfig(n_detailed_shape=0).n_detailed_shape == 0


def test_data_errors(world):
    t = world.template
    with pytest.raises(PaperBaseError, match="at least 2"):
        build_paper_base_model(world.coarse[:1], world.detailed, t, CONFIG)
    with pytest.raises(PaperBaseError, match="needs the coarse registrations"):
        build_paper_base_model(None, world.detailed, t, CONFIG)
    grey = [Registration(**{**r.__dict__, "colours": np.zeros_like(r.colours)}) for r in world.coarse]
    with pytest.raises(PaperBaseError, match="no colours"):
        build_paper_base_model(grey, world.detailed, t, CONFIG)
    small = [Registration(**{**r.__dict__, "vertices": r.vertices[:10], "colours": r.colours[:10]}) for r in world.coarse]
    with pytest.raises(PaperBaseError, match="has \\(10, 3\\) vertices"):
        build_paper_base_model(small, world.detailed, t, CONFIG)
    neutral_only = [r for r in world.detailed if r.expression == 0]
    with pytest.raises(PaperBaseError, match="expression PCA has no data"):
        build_paper_base_model(world.coarse, neutral_only, t, CONFIG)


def test_from_dataset_folders_to_model_file_and_bundle(world, tmp_path):
    from fv_export.bundle_writer import write_base_bundle

    for name, samples in (("coarse", world.coarse), ("detailed", world.detailed)):
        writer = DatasetWriter(tmp_path / name, "registered", {"test": name})
        for r in samples:
            writer.write(r)
    m = build_paper_base_model(tmp_path / "coarse", tmp_path / "detailed", world.template, CONFIG)
    assert m.meta["sources"] == {"coarse": str(tmp_path / "coarse"), "detailed": str(tmp_path / "detailed")}
    # one folder holding both kinds works as either input
    both = DatasetWriter(tmp_path / "both", "registered", {"test": "both"})
    for r in world.coarse + world.detailed:
        both.write(r)
    m2 = build_paper_base_model(tmp_path / "both", tmp_path / "both", world.template, CONFIG)
    np.testing.assert_allclose(m2.shape_basis, m.shape_basis, atol=1e-6)
    m.save(tmp_path / "m.npz")
    loaded = BaseModelArrays.load(tmp_path / "m.npz")
    assert loaded.dims() == m.dims() and loaded.meta["bases"] == m.meta["bases"]
    bundle = write_base_bundle(loaded, tmp_path / "bundle")
    assert (bundle / "manifest.json").is_file() and (bundle / "LICENSE.ict-facekit.txt").is_file()


def test_unobserved_coarse_vertices_are_predicted_from_the_detailed_identities(world):
    # the captures miss one side of the face (x > 4 cm); the registration's extrapolation there
    # ignores the identity and sinks 1 cm: the model must not learn that
    rng = np.random.default_rng(5)
    side = world.template.neutral[:, 0] > 4
    coarse = []
    for r, x in zip(world.coarse, world.coarse_shapes):
        bad = x.copy()
        bad[side] = world.template.neutral[side] - [0.0, 0.0, 1.0]
        posed = (bad @ rotation(rng, 30).T + rng.uniform(-5, 5, 3)).astype(np.float32)
        coarse.append(Registration(**{**r.__dict__, "vertices": posed, "observed": ~side}))
    completed = build_paper_base_model(coarse, world.detailed, world.template, CONFIG)
    kept = build_paper_base_model(coarse, world.detailed, world.template,
                                  PaperBaseConfig(**{**CONFIG.__dict__, "missing_components": 0}))
    truth = world.coarse_shapes.mean(0)
    err_completed = np.linalg.norm(completed.mean_shape[side] - truth[side], axis=1).mean()
    err_kept = np.linalg.norm(kept.mean_shape[side] - truth[side], axis=1).mean()
    record = completed.meta["missing_data"]["coarse_shape"]
    assert record["observed_fraction"] == pytest.approx(1 - side.mean(), abs=1e-4)
    assert record["components"] == N_DETAILED_TRAIN - 1
    assert err_kept > 0.8 and err_completed < 0.25 * err_kept, (err_completed, err_kept)
    coarse_rows = slice(0, CONFIG.n_coarse_shape)
    span_completed = span_fraction(world.coarse_modes, completed.shape_basis[coarse_rows]).mean()
    span_kept = span_fraction(world.coarse_modes, kept.shape_basis[coarse_rows]).mean()
    assert span_completed > span_kept + 0.05, (span_completed, span_kept)
    assert kept.meta["missing_data"] == {}


def test_observed_masks_round_trip_older_files_count_as_observed_and_bad_masks_are_refused(world, tmp_path):
    from fv_training.synth.hybrid_dataset import load_sample, sample_to_bytes

    r = world.coarse[0]
    mask = np.arange(len(r.vertices)) % 3 > 0
    (tmp_path / "r.npz").write_bytes(sample_to_bytes(Registration(**{**r.__dict__, "observed": mask})))
    back = load_sample(tmp_path / "r.npz", "registered")
    assert back.observed.dtype == bool and np.array_equal(back.observed, mask)
    with np.load(tmp_path / "r.npz") as npz:  # a file written before the field existed
        np.savez(tmp_path / "old.npz", **{k: npz[k] for k in npz.files if k != "observed"})
    old = load_sample(tmp_path / "old.npz", "registered")
    assert old.observed.shape == (0,)
    plain = build_paper_base_model(world.coarse, world.detailed, world.template, CONFIG)
    assert plain.meta["missing_data"] == {}  # nothing unobserved: NICP's vertices as they are
    blind = [Registration(**{**x.__dict__, "observed": np.zeros_like(mask) if i == 0 else mask})
             for i, x in enumerate(world.coarse)]  # one registration observed nothing: still a finite model
    assert np.isfinite(build_paper_base_model(blind, world.detailed, world.template, CONFIG).shape_basis).all()
    bad = [Registration(**{**x.__dict__, "observed": mask[:-1]}) for x in world.coarse]
    with pytest.raises(PaperBaseError, match="observed mask"):
        build_paper_base_model(bad, world.detailed, world.template, CONFIG)


def test_one_detailed_identity_adds_no_components_and_predicts_nothing(world, caplog):
    side = world.template.neutral[:, 0] > 4
    coarse = [Registration(**{**r.__dict__, "observed": ~side}) for r in world.coarse]
    one = [r for r in world.detailed if r.identity == "d000"]  # one identity: no PCA to predict with
    model = build_paper_base_model(coarse, one, world.template, CONFIG)
    assert model.meta["missing_data"] == {}
    assert "did not observe keep the registration's extrapolation" in caplog.text
    assert model.meta["bases"]["shape_detailed"] == {"kept": 0, "requested": 3, "samples": 1}
    assert "1 detailed neutral train identities (a PCA needs 2)" in caplog.text
