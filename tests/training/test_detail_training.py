"""The detail model: its training data from the synthetic detailed set, the networks' shapes,
the losses and regularisers as defined, a training step lowering each loss, resuming a run, and
the two-process data-parallel step."""

import json

import numpy as np
import pytest
import torch
from fv_export.bundle_writer import write_base_bundle
from fv_export.detail_networks import ConditionalGenerator, Discriminator, NetConfig, NetConfigError
from fv_runtime.bundle import load_bundle
from fv_training.detail.config import TrainConfig, TrainConfigError
from fv_training.detail.data import DetailDataConfig, DetailDataError, build_detail_data
from fv_training.detail.dataset import DetailDataset, from_net_geometry
from fv_training.detail.losses import PathLength, discriminator_gan_loss, generator_gan_loss, masked_mse, r1_penalty
from fv_training.detail.train import DetailTrainer, train
from fv_training.models.base_model import BaseBuildConfig, build_base_model
from fv_training.models.ict_prior import load_face_prior
from synthetic import write_synthetic_prior

R = 16
SMALL_MODEL = dict(n_identities=30, n_expressions=40, n_expression_identities=5, n_textures=12, n_shape=20, n_exp=10,
                   n_tex=8, tex_resolution=32)
DATA = DetailDataConfig(resolution=R, n_train=3, n_test=1, n_coarse=3, texture_size=64, pore_resolution=128)
TINY = dict(preset="tiny", resolution=R, batch=2, log_interval=1, sample_interval=2, checkpoint_interval=2,
            r1_interval=2, pl_interval=2)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The synthetic prior, a base model of its topology exported as a bundle, and detail data."""
    root = tmp_path_factory.mktemp("detail")
    prior_dir = write_synthetic_prior(root / "prior")
    prior = load_face_prior(prior_dir)
    bundle = load_bundle(write_base_bundle(build_base_model(prior, BaseBuildConfig(**SMALL_MODEL)), root / "bundle"))
    data = build_detail_data(root / "data", prior, bundle, DATA)
    return {"prior": prior, "prior_dir": prior_dir, "bundle": bundle, "data": data, "root": root}


def test_data_layout_and_values(world):
    data = world["data"]
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["config"]["resolution"] == R and manifest["bundle_sha256"] == world["bundle"].sha256
    mask = np.load(data / "mask.npy")
    assert mask.shape == (R, R) and mask.sum() == manifest["texels"]
    with np.load(data / "identities" / "id0000.npz") as z:
        assert z["geometry"].shape == (21, 3, R, R) and z["exp_offset"].shape == (21, 3, R, R)
        assert z["texture"].shape == z["base_texture"].shape == z["base_geometry"].shape == (3, R, R)
        g, base, off = (z[k].astype(np.float64) for k in ("geometry", "base_geometry", "exp_offset"))
        assert str(z["split"]) == "train" and np.all(g[:, :, ~mask] == 0)
        # E_base relative to expression 0: small for the neutral (what its fit's expression takes up)
        assert np.abs(off[1:]).max() > 0.05 and np.abs(off[0][:, mask]).mean() < np.abs(off[1:][:, :, mask]).mean()
        # the base fit is close to the true neutral less its E_base, not equal (detail, what the PCA misses)
        err = np.abs(g[0] - off[0] - base)[:, mask]
        assert 1e-4 < err.mean() < 0.3
        assert 0.05 < z["texture"][:, mask].astype(float).mean() < 0.95
    assert str(np.load(data / "identities" / "id0003.npz")["split"]) == "test"
    with np.load(data / "coarse.npz") as z:
        assert z["base_geometry"].shape == (3, 3, R, R)
    # a second build skips what is there; other settings are refused
    stamp = (data / "identities" / "id0001.npz").stat().st_mtime_ns
    build_detail_data(data, world["prior"], world["bundle"], DATA)
    assert (data / "identities" / "id0001.npz").stat().st_mtime_ns == stamp
    with pytest.raises(DetailDataError, match="other settings"):
        build_detail_data(data, world["prior"], world["bundle"], DetailDataConfig(resolution=R, n_train=2, n_test=1))


@pytest.mark.parametrize("kind, cond, out, d, dn", [("detail", 6, 6, 12, 3), ("exp", 6, 3, 9, 6)])
def test_network_shapes(kind, cond, out, d, dn, rng):
    cfg = TrainConfig(kind=kind, **TINY).net
    assert (cfg.in_channels, cfg.out_channels) == (cond, out)
    g = ConditionalGenerator(cfg)
    c = torch.from_numpy(rng.normal(size=(2, cond, R, R)).astype(np.float32))
    mask = torch.ones(1, 1, R, R)
    maps, w = g(c, torch.randn(2, cfg.z_dim), mask=mask, return_w=True)
    assert maps.shape == (2, out, R, R) and w.shape == (2, cfg.w_dim)
    assert len(cfg.noise_shapes) == 1 + 2 * (len(cfg.resolutions) - 1)
    assert [s[1] for s in cfg.noise_shapes] == [4] + [r for r in cfg.resolutions[1:] for _ in range(2)]
    # the untrained residual generator stays near its condition; the mask zeroes the rest
    assert (maps - c[:, :out]).abs().mean() < 0.1 * c.abs().mean()
    half = torch.ones(1, 1, R, R)
    half[..., : R // 2, :] = 0
    assert not g(c, torch.randn(2, cfg.z_dim), mask=half)[..., : R // 2, :].any()
    assert Discriminator(cfg, d)(torch.randn(3, d, R, R)).shape == (3,)
    assert Discriminator(cfg, dn)(torch.randn(3, dn, R, R)).shape == (3,)
    # truncation 0 gives the average style
    g.mapping.w_avg.normal_()
    np.testing.assert_allclose(g.mapping(torch.randn(2, cfg.z_dim), 0.0).detach(), g.mapping.w_avg.expand(2, -1),
                               atol=1e-6)


def test_network_settings_are_checked():
    for bad in (dict(resolution=12), dict(resolution=4), dict(z_dim=0), dict(in_channels=3, out_channels=6)):
        with pytest.raises(NetConfigError):
            NetConfig(**bad)
    with pytest.raises(TrainConfigError, match="config must be one of"):
        TrainConfig(preset="huge")
    with pytest.raises(TrainConfigError, match="other settings: lr"):
        TrainConfig(lr=0.001).check_resume(TrainConfig().to_dict())
    TrainConfig(iterations=5).check_resume(TrainConfig().to_dict())  # more steps: fine


def test_gan_losses_and_masked_mse_are_their_definitions(rng):
    real, fake = (torch.from_numpy(rng.normal(size=5)) for _ in range(2))
    softplus = lambda x: np.log1p(np.exp(x))  # noqa: E731
    np.testing.assert_allclose(float(generator_gan_loss(fake)), softplus(-fake.numpy()).mean(), rtol=1e-6)
    np.testing.assert_allclose(float(discriminator_gan_loss(real, fake)),
                               softplus(fake.numpy()).mean() + softplus(-real.numpy()).mean(), rtol=1e-6)
    a, b = (torch.from_numpy(rng.normal(size=(2, 3, 4, 4))) for _ in range(2))
    mask = torch.from_numpy((rng.uniform(size=(1, 1, 4, 4)) > 0.3).astype(np.float64))
    m = mask[0, 0].numpy().astype(bool)
    want = (((a - b) ** 2).numpy()[:, :, m]).mean()
    np.testing.assert_allclose(float(masked_mse(a, b, mask)), want, rtol=1e-9)


def test_r1_is_the_squared_gradient_norm(rng):
    """For ``D(x) = sum(a x) + sum(x^2)`` the gradient is ``a + 2 x``."""
    a = torch.from_numpy(rng.normal(size=(3, 4, 4)))
    x = torch.from_numpy(rng.normal(size=(5, 3, 4, 4))).requires_grad_(True)
    logits = (a * x).flatten(1).sum(1) + (x * x).flatten(1).sum(1)
    want = ((a + 2 * x.detach()) ** 2).flatten(1).sum(1).mean()
    got = r1_penalty(logits, x)
    np.testing.assert_allclose(float(got.detach()), float(want), rtol=1e-9)
    assert got.requires_grad  # the discriminator minimises it


def test_path_length_is_the_length_of_the_jacobian_product(rng):
    """For maps linear in the style, ``J^T y = W^T y``."""
    w_dim, c = 6, 2
    weight = torch.from_numpy(rng.normal(size=(c * 4 * 4, w_dim)))
    w = torch.from_numpy(rng.normal(size=(3, w_dim))).requires_grad_(True)
    maps = (w @ weight.T).reshape(3, c, 4, 4)
    pl = PathLength(decay=0.1)
    torch.manual_seed(5)
    got = pl.penalty(maps, w)
    torch.manual_seed(5)
    y = torch.randn_like(maps) / 4.0
    lengths = (y.reshape(3, -1) @ weight).norm(dim=1)
    mean = 0.1 * lengths.mean()
    np.testing.assert_allclose(float(pl.mean_path), float(mean), rtol=1e-9)
    np.testing.assert_allclose(float(got), float(((lengths - mean) ** 2).mean()), rtol=1e-9)


def _sgd_decreases(loss_fn, params, fraction=0.01):
    """One gradient step sized to lower the loss by ``fraction`` to first order (``lr = fraction
    loss / |g|^2``): returns the loss before and after."""
    before = loss_fn()
    grads = torch.autograd.grad(before, params, allow_unused=True)
    norm2 = sum(float((g ** 2).sum()) for g in grads if g is not None)
    lr = fraction * float(before.detach()) / max(norm2, 1e-30)
    with torch.no_grad():
        for p, g in zip(params, grads):
            if g is not None:
                p -= lr * g
    return float(before.detach()), float(loss_fn().detach())


@pytest.mark.parametrize("kind", ["detail", "exp"])
def test_a_step_on_each_loss_lowers_it_on_a_fixed_batch(world, kind):
    data = DetailDataset(world["data"], kind)
    trainer = DetailTrainer(TrainConfig(kind=kind, **TINY), data)
    torch.manual_seed(0)
    pairs, conditions = trainer._batches()
    n = pairs.condition.shape[0]
    z = torch.randn(len(conditions), trainer.config.net.z_dim)
    noise = trainer.G.random_noise(len(conditions))
    G, D, Dn = trainer.G, trainer.D, trainer.Dn
    g_params, d_params, dn_params = list(G.parameters()), list(D.parameters()), list(Dn.parameters())

    def fake():
        return G(conditions, z, noise, mask=trainer.mask, return_w=True)

    def rec():
        out, _ = fake()
        return trainer.reconstruction(conditions, out)

    def g_adv():
        out, _ = fake()
        return generator_gan_loss(D(torch.cat([conditions, out], 1)))

    def g_adv_normal():
        out, _ = fake()
        return generator_gan_loss(Dn(trainer.normal_input(out[:n] if kind == "exp" else out, pairs.exp_offset)))

    out0 = fake()[0].detach()
    real_in = torch.cat([pairs.condition, pairs.target], 1)

    def d_adv():
        return discriminator_gan_loss(D(real_in), D(torch.cat([conditions, out0], 1)))

    def dn_adv():
        real = trainer.normal_input(pairs.target, pairs.exp_offset)
        return discriminator_gan_loss(Dn(real), Dn(trainer.normal_input(out0[:n] if kind == "exp" else out0,
                                                                        pairs.exp_offset)))

    def r1():
        x = real_in.clone().requires_grad_(True)
        return r1_penalty(D(x), x)

    pl_state = PathLength()

    def path_length():
        torch.manual_seed(7)  # the same random images each time
        out, w = fake()
        pl_state.mean_path = torch.zeros(())
        return pl_state.penalty(out, w)

    for name, fn, params in [("rec", rec, g_params), ("g_adv", g_adv, g_params), ("g_adv_normal", g_adv_normal, g_params),
                             ("d_adv", d_adv, d_params), ("dn_adv", dn_adv, dn_params), ("r1", r1, d_params),
                             ("path_length", path_length, g_params)]:
        before, after = _sgd_decreases(fn, params)
        assert after < before, f"{kind} {name}: {before} -> {after}"


def test_training_resumes_from_its_checkpoint(world, tmp_path):
    config = TrainConfig(kind="detail", iterations=4, **TINY)
    whole = train(config, world["data"], tmp_path / "whole")
    train(config.with_iterations(2), world["data"], tmp_path / "split")
    resumed = train(config, world["data"], tmp_path / "split")
    assert resumed.step == 4
    for a, b in zip(whole.G_ema.state_dict().values(), resumed.G_ema.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(whole.D.parameters(), resumed.D.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    lines = [json.loads(x) for x in (tmp_path / "split" / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3, 4]
    assert {"g_rec", "d_adv", "d_r1", "g_path_length"} <= set(lines[0]) and "d_r1" not in lines[1]  # lazy: every 2
    assert sorted(p.name for p in (tmp_path / "split" / "samples").iterdir()) == ["step_000002.png", "step_000004.png"]
    with pytest.raises(TrainConfigError, match="other settings"):
        train(TrainConfig(kind="detail", iterations=6, **{**TINY, "batch": 3}), world["data"], tmp_path / "split")


def test_without_the_normal_discriminator(world, tmp_path):
    trainer = train(TrainConfig(kind="exp", iterations=2, normal_discriminator=False, **TINY), world["data"],
                    tmp_path / "run")
    assert trainer.Dn is None
    line = json.loads((tmp_path / "run" / "log.jsonl").read_text().splitlines()[-1])
    assert "dn_adv" not in line and "g_adv_normal" not in line


def _ddp_worker(rank, store, data, out, results):
    import os

    os.environ.update(RANK=str(rank), WORLD_SIZE="2", OMP_NUM_THREADS="1")
    torch.distributed.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    try:
        trainer = train(TrainConfig(kind="detail", iterations=2, **TINY), data, out)
        torch.save({k: v.clone() for k, v in trainer.G.state_dict().items()}, f"{results}/rank{rank}.pt")
    finally:
        torch.distributed.destroy_process_group()


def test_two_processes_train_one_model(world, tmp_path):
    """Two CPU processes on the gloo backend, each with its own batches: after the steps both hold
    the same generator (gradients averaged), which differs from the untrained one."""
    import torch.multiprocessing as mp

    mp.spawn(_ddp_worker, args=(str(tmp_path / "store"), str(world["data"]), str(tmp_path / "run"), str(tmp_path)),
             nprocs=2, join=True)
    a, b = (torch.load(tmp_path / f"rank{r}.pt") for r in range(2))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["processes"] == 2
    torch.manual_seed(0)
    fresh = ConditionalGenerator(TrainConfig(kind="detail", **TINY).net).state_dict()
    assert any(not torch.equal(fresh[k], a[k]) for k in a)


def test_absolute_geometry_adds_the_mean_face(world):
    data = DetailDataset(world["data"], "detail")
    batch = data.pair(0)
    geometry = data.absolute_geometry(batch.target[:, :3])
    mask = data.mask[0, 0].bool()
    np.testing.assert_allclose(geometry[0][:, mask], (from_net_geometry(batch.target[0, :3]) + data.mean_geometry[0])[:, mask],
                               atol=1e-6)


def test_commands(world, tmp_path, caplog):
    from fv_training.cli import main

    data = tmp_path / "data"
    assert main(["detail-data", "-o", str(data), "--prior", str(world["prior_dir"]), "--bundle", str(world["bundle"].root),
                 "--resolution", str(R), "--n-train", "2", "--n-test", "0", "--n-coarse", "1", "--texture-size", "64",
                 "--pore-resolution", "128"]) == 0
    assert sorted(p.name for p in (data / "identities").iterdir()) == ["id0000.npz", "id0001.npz"]
    for kind in ("detail", "exp"):
        run = tmp_path / kind
        assert main([kind, str(data), "-o", str(run), "--config", "tiny", "--iterations", "2", "--batch", "2"]) == 0
        assert json.loads((run / "config.json").read_text())["kind"] == kind and (run / "checkpoint.pt").is_file()
    assert main(["exp", str(data), "-o", str(tmp_path / "detail"), "--config", "tiny", "--iterations", "3"]) == 1
    assert "other settings" in caplog.text
    assert main(["detail", str(tmp_path / "nothing"), "-o", str(tmp_path / "x"), "--config", "tiny"]) == 1
    assert "is not a detail data folder" in caplog.text
