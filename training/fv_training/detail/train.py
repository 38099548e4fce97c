"""The training loop of ``G_detail`` and ``G_exp`` (paper §4.2) with StyleGAN2's recipe: Adam
(lr 0.002, betas (0, 0.99)) for the generator and each discriminator, lazy R1 and path-length
regularisation with the learning-rate and beta correction, an EMA of the generator, and the
losses of :mod:`.losses`.

A run folder holds ``checkpoint.pt`` (everything needed to go on: networks, EMA, optimisers,
random states, the step and the settings; written atomically), ``generator.pt`` (the EMA
generator with its settings and map units, what ``fv-export detail`` reads; written with every
checkpoint), ``log.jsonl`` (the losses every
``log_interval`` steps), ``samples/step_NNNNNN.png`` (a grid of fixed conditions, the EMA
generator's outputs and the targets) and ``config.json``. Starting again in the same folder goes
on where the checkpoint stopped, and refuses other settings.

Several processes (``torchrun --nproc_per_node N -m fv_training.cli detail ... --device cuda``)
train data parallel over ``torch.distributed`` (NCCL on GPUs, each process on ``cuda:<LOCAL_RANK>``;
gloo on CPUs): each draws its own share of the batches and its own z and noise, the gradients
are averaged with ``all_reduce`` after every backward pass (and the mapping network's ``w_avg``
with them), and rank 0 writes the folder. A resumed run is exact for one process; with several,
each process's random streams restart from ``(seed, rank, step)``. (As in StyleGAN2-ADA, the gradients are reduced by
hand rather than by ``DistributedDataParallel``, whose reducer does not support the double
backward of the R1 and path-length terms.)
"""

from __future__ import annotations

import copy
import io
import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch
from fv_export.detail_networks import ConditionalGenerator, Discriminator, save_generator
from fv_export.uv_ops import normal_map
from fv_runtime.atomic import write_bytes_atomic, write_text_atomic

from .config import TrainConfig
from .dataset import MAP_UNITS, Batch, DetailDataset, from_net_texture
from .losses import PathLength, discriminator_gan_loss, generator_gan_loss, masked_mse, r1_penalty

log = logging.getLogger(__name__)

CHECKPOINT, LOG, CONFIG, GENERATOR = "checkpoint.pt", "log.jsonl", "config.json", "generator.pt"
BETAS = (0.0, 0.99)


def world() -> tuple[int, int]:
    """``(rank, world size)`` of this process (``(0, 1)`` without torch.distributed)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def init_distributed(device: str) -> str:
    """Join the process group that ``torchrun`` describes (``WORLD_SIZE`` > 1), if any: NCCL for
    CUDA devices, gloo otherwise. Returns the device of this process (``cuda`` becomes
    ``cuda:<LOCAL_RANK>``: one GPU per process)."""
    cuda = str(device).startswith("cuda")
    if cuda and ":" not in str(device):
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    if cuda:
        torch.cuda.set_device(torch.device(device))
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    return str(device)


def _average_gradients(modules) -> None:
    rank, size = world()
    if size == 1:
        return
    for module in modules:
        for p in module.parameters():
            if p.grad is not None:
                torch.distributed.all_reduce(p.grad)
                p.grad /= size


def _broadcast_parameters(modules) -> None:
    if world()[1] == 1:
        return
    for module in modules:
        for t in list(module.parameters()) + list(module.buffers()):
            torch.distributed.broadcast(t.data, 0)


def _adam(params, lr: float, interval: int) -> torch.optim.Adam:
    """Adam with StyleGAN2's lazy-regularisation correction: ``lr`` and the betas raised to
    ``interval / (interval + 1)``."""
    c = interval / (interval + 1)
    return torch.optim.Adam(params, lr=lr * c, betas=(BETAS[0] ** c, BETAS[1] ** c))


class DetailTrainer:
    """Trains one generator with its discriminator and normal discriminator.

    Args:
        config: the :class:`~fv_training.detail.config.TrainConfig`.
        data: the training :class:`~fv_training.detail.dataset.DetailDataset` (of the config's kind).
        device: torch device.
    """

    def __init__(self, config: TrainConfig, data: DetailDataset, device: str | torch.device = "cpu"):
        if data.kind != config.kind or data.resolution != config.resolution:
            raise ValueError(f"the data are {data.kind} at R = {data.resolution}, the config {config.kind} at "
                             f"R = {config.resolution}")
        self.config, self.data, self.device = config, data, torch.device(device)
        rank, _ = world()
        torch.manual_seed(config.seed)
        net = config.net
        self.G = ConditionalGenerator(net).to(self.device)
        d_channels = net.in_channels + net.out_channels
        n_channels = 3 + (3 if config.kind == "exp" else 0)
        self.D = Discriminator(net, d_channels).to(self.device)
        self.Dn = Discriminator(net, n_channels).to(self.device) if config.normal_discriminator else None
        self.G_ema = copy.deepcopy(self.G).eval().requires_grad_(False)
        self.opt_G = _adam(self.G.parameters(), config.lr, config.pl_interval)
        d_params = list(self.D.parameters()) + (list(self.Dn.parameters()) if self.Dn else [])
        self.opt_D = _adam(d_params, config.lr, config.r1_interval)
        self.path_length = PathLength()
        self.step = 0
        self.rng = np.random.default_rng(np.random.SeedSequence([config.seed, rank]))
        self.mask = data.mask.to(self.device)
        self.mean_geometry = data.mean_geometry.to(self.device)
        _broadcast_parameters([self.G, self.D] + ([self.Dn] if self.Dn else []))
        self.G_ema.load_state_dict(self.G.state_dict())
        torch.manual_seed(config.seed * 1009 + rank)  # each process its own z, noise and path-length images

    # ------------------------------------------------------------------ pieces
    def normals(self, geometry: torch.Tensor) -> torch.Tensor:
        """UV normal maps ``[B, 3, R, R]`` of network-unit geometry maps (first 3 channels)."""
        from .dataset import from_net_geometry

        absolute = (from_net_geometry(geometry[:, :3]) + self.mean_geometry) * self.mask
        return normal_map(absolute, self.mask)

    def normal_input(self, maps: torch.Tensor, exp_offset: torch.Tensor | None) -> torch.Tensor:
        """What the normal discriminator sees: the normal map (and ``E_base`` for ``G_exp``)."""
        n = self.normals(maps)
        return n if exp_offset is None else torch.cat([n, exp_offset], dim=1)

    def reconstruction(self, condition: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """``lambda_s |S_base - S_detail|^2 + lambda_t |T_base - T_detail|^2`` (``G_detail``) or
        ``lambda_e |S_detail + E_base - S_refine|^2`` (``G_exp``), means over the mask."""
        c = self.config
        loss = c.lambda_geometry * masked_mse(condition[:, :3], out[:, :3], self.mask)
        if c.kind == "detail":
            loss = loss + c.lambda_texture * masked_mse(condition[:, 3:6], out[:, 3:6], self.mask)
        return loss

    def _z(self, n: int) -> torch.Tensor:
        return torch.randn(n, self.config.net.z_dim, device=self.device)

    def _batches(self) -> tuple[Batch, torch.Tensor]:
        """A paired batch and every condition of this step (pairs and coarse conditions)."""
        pairs, coarse = self.data.sample(self.config.batch, self.rng, *world())
        pairs = Batch(pairs.condition.to(self.device), pairs.target.to(self.device),
                      None if pairs.exp_offset is None else pairs.exp_offset.to(self.device))
        conditions = pairs.condition if coarse is None else torch.cat([pairs.condition, coarse.condition.to(self.device)])
        return pairs, conditions

    # ------------------------------------------------------------------ one step
    def train_step(self) -> dict[str, float]:
        """One generator step and one discriminator step (with the lazy regularisers when due);
        returns the losses."""
        c = self.config
        pairs, conditions = self._batches()
        n_pairs = pairs.condition.shape[0]
        exp_fake = None if pairs.exp_offset is None else pairs.exp_offset
        stats = {}

        # generator
        self.G.requires_grad_(True)
        self.D.requires_grad_(False)
        if self.Dn:
            self.Dn.requires_grad_(False)
        do_pl = c.pl_weight > 0 and self.step % c.pl_interval == 0
        out, w = self.G(conditions, self._z(len(conditions)), mask=self.mask, return_w=True)
        self.G.mapping.track(w)
        rec = self.reconstruction(conditions, out)
        adv = generator_gan_loss(self.D(torch.cat([conditions, out], 1)))
        loss = rec + adv
        stats.update(g_rec=_f(rec), g_adv=_f(adv))
        if self.Dn:  # G_exp's normal input needs E_base: its pairs only (it has no other conditions)
            fakes = out if exp_fake is None else out[:n_pairs]
            adv_n = generator_gan_loss(self.Dn(self.normal_input(fakes, exp_fake)))
            loss = loss + adv_n
            stats["g_adv_normal"] = _f(adv_n)
        if do_pl:
            pl = self.path_length.penalty(out, w)
            loss = loss + c.pl_weight * c.pl_interval * pl
            stats["g_path_length"] = _f(pl)
        self.opt_G.zero_grad(set_to_none=True)
        loss.backward()
        _average_gradients([self.G])
        self.opt_G.step()

        # discriminators
        self.G.requires_grad_(False)
        self.D.requires_grad_(True)
        if self.Dn:
            self.Dn.requires_grad_(True)
        do_r1 = c.r1_gamma > 0 and self.step % c.r1_interval == 0
        fake = out.detach()
        real_in = torch.cat([pairs.condition, pairs.target], 1).requires_grad_(do_r1)
        real_logits = self.D(real_in)
        d_loss = discriminator_gan_loss(real_logits, self.D(torch.cat([conditions, fake], 1)))
        stats["d_adv"] = _f(d_loss)
        if self.Dn:
            real_n = self.normal_input(pairs.target, exp_fake).detach().requires_grad_(do_r1)
            real_n_logits = self.Dn(real_n)
            fakes = fake if exp_fake is None else fake[:n_pairs]
            dn_loss = discriminator_gan_loss(real_n_logits, self.Dn(self.normal_input(fakes, exp_fake)))
            d_loss = d_loss + dn_loss
            stats["dn_adv"] = _f(dn_loss)
        if do_r1:
            r1 = r1_penalty(real_logits, real_in)
            d_loss = d_loss + 0.5 * c.r1_gamma * c.r1_interval * r1
            stats["d_r1"] = _f(r1)
            if self.Dn:
                r1n = r1_penalty(real_n_logits, real_n)
                d_loss = d_loss + 0.5 * c.r1_gamma * c.r1_interval * r1n
                stats["dn_r1"] = _f(r1n)
        self.opt_D.zero_grad(set_to_none=True)
        d_loss.backward()
        _average_gradients([self.D] + ([self.Dn] if self.Dn else []))
        self.opt_D.step()

        self._update_ema()
        self.step += 1
        return stats

    @torch.no_grad()
    def _update_ema(self) -> None:
        beta = 0.5 ** (self.config.batch * world()[1] / (self.config.ema_kimg * 1000.0))
        for p_ema, p in zip(self.G_ema.parameters(), self.G.parameters()):
            p_ema.copy_(p.detach().lerp(p_ema, beta))
        for b_ema, b in zip(self.G_ema.buffers(), self.G.buffers()):
            b_ema.copy_(b)

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        return {"config": self.config.to_dict(), "step": self.step, "G": self.G.state_dict(),
                "G_ema": self.G_ema.state_dict(), "D": self.D.state_dict(),
                "Dn": self.Dn.state_dict() if self.Dn else None, "opt_G": self.opt_G.state_dict(),
                "opt_D": self.opt_D.state_dict(), "path_length": self.path_length.state_dict(),
                "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state()}

    def load_state(self, state: dict) -> None:
        self.config.check_resume(state["config"])
        self.G.load_state_dict(state["G"])
        self.G_ema.load_state_dict(state["G_ema"])
        self.D.load_state_dict(state["D"])
        if self.Dn:
            self.Dn.load_state_dict(state["Dn"])
        self.opt_G.load_state_dict(state["opt_G"])
        self.opt_D.load_state_dict(state["opt_D"])
        self.path_length.load_state_dict(state["path_length"])
        self.step = int(state["step"])
        rank, size = world()
        if size == 1:  # exactly where the run stopped
            self.rng.bit_generator.state = state["rng"]
            torch.set_rng_state(state["torch_rng"])
        else:  # each process's streams derived from (seed, rank, step): the checkpoint holds rank 0's only
            self.rng = np.random.default_rng(np.random.SeedSequence([self.config.seed, rank, self.step]))
            torch.manual_seed(int(np.random.SeedSequence([self.config.seed, rank, self.step]).generate_state(1)[0]))

    def save(self, folder: Path) -> None:
        """Write the checkpoint and the EMA generator's file (:func:`save_generator`)."""
        buf = io.BytesIO()
        torch.save(self.state(), buf)
        write_bytes_atomic(folder / CHECKPOINT, buf.getvalue())
        meta = {"training": self.config.to_dict(), "step": self.step, "processes": world()[1],
                "data": self.data.manifest}
        save_generator(folder / GENERATOR, self.G_ema, self.config.kind, MAP_UNITS, meta)

    # ------------------------------------------------------------------ samples
    @torch.no_grad()
    def sample_grid(self, n: int = 4) -> np.ndarray:
        """``[rows * R, 3 * R, 3] uint8``: for ``n`` fixed training pairs, the condition, the EMA
        generator's output (fixed z and noise) and the target, as textures (``G_detail``) and
        as normal maps."""
        n = min(n, len(self.data))
        pairs = [self.data.pair(i) for i in range(n)]
        cond = torch.cat([b.condition for b in pairs]).to(self.device)
        target = torch.cat([b.target for b in pairs]).to(self.device)
        gen = torch.Generator().manual_seed(1234)
        z = torch.randn(n, self.config.net.z_dim, generator=gen).to(self.device)
        noise = [t.to(self.device) for t in self.G_ema.random_noise(n, gen)]
        out = self.G_ema(cond, z, noise, mask=self.mask)
        rows = []
        for k in range(n):
            columns = [cond[k:k + 1], out[k:k + 1], target[k:k + 1]]
            normal_row = [(self.normals(x) * 0.5 + 0.5) * self.mask for x in columns]
            row = [np.concatenate([_image(x[0]) for x in normal_row], 1)]
            if self.config.kind == "detail":
                row.append(np.concatenate([_image(from_net_texture(x[0, 3:6]) * self.mask[0]) for x in columns], 1))
            rows += row
        return np.concatenate(rows, 0)


def _f(t: torch.Tensor) -> float:
    return float(t.detach())


def _image(x: torch.Tensor) -> np.ndarray:
    """``[3, R, R]`` in [0, 1] -> ``[R, R, 3] uint8``."""
    return np.round(np.clip(x.permute(1, 2, 0).cpu().numpy(), 0, 1) * 255).astype(np.uint8)


def train(config: TrainConfig, data_dir: Path | str, run_dir: Path | str, device: str = "cpu",
          progress=None) -> DetailTrainer:
    """Train (or go on training) a generator into ``run_dir`` (the module docstring's layout).

    Raises:
        TrainConfigError: ``run_dir`` holds a run of other settings.
        DetailDataError: ``data_dir`` is not a detail data folder of the kind's data.
    """
    import cv2

    device = init_distributed(device)
    rank, size = world()
    run = Path(run_dir)
    data = DetailDataset(data_dir, config.kind, "train")
    trainer = DetailTrainer(config, data, device)
    if (run / CHECKPOINT).is_file():
        trainer.load_state(torch.load(run / CHECKPOINT, map_location=device, weights_only=False))
        log.info("resuming %s at step %d of %d", run, trainer.step, config.iterations)
    if rank == 0:
        (run / "samples").mkdir(parents=True, exist_ok=True)
        write_text_atomic(run / CONFIG, json.dumps({**config.to_dict(), "net": config.net.to_dict(),
                                                     "processes": size}, indent=2) + "\n")
    t0, done = time.perf_counter(), trainer.step
    while trainer.step < config.iterations:
        stats = trainer.train_step()
        step = trainer.step
        if rank == 0:
            if step % config.log_interval == 0 or step == config.iterations:
                line = {"step": step, **{k: round(v, 5) for k, v in stats.items()},
                        "seconds": round(time.perf_counter() - t0, 2)}
                with open(run / LOG, "a", encoding="utf-8") as fh:
                    fh.write(json.dumps(line) + "\n")
            if step % config.sample_interval == 0 or step == config.iterations:
                grid = trainer.sample_grid()
                ok, png = cv2.imencode(".png", cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
                if ok:
                    write_bytes_atomic(run / "samples" / f"step_{step:06d}.png", png.tobytes())
            if step % config.checkpoint_interval == 0 or step == config.iterations:
                trainer.save(run)
        if progress:
            progress(step, config.iterations, (step - done) / max(time.perf_counter() - t0, 1e-9))
    return trainer
