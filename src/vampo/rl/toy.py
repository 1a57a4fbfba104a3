"""A small self-contained video denoiser and a synthetic latent dataset with the project's interfaces.

They let the trainer, the tests and the smoke preset run without the real VPM or latent cache: the denoiser
has the VPM signature `policy(x (B, F, C, h, w), sigma (B,), cond) -> denoised` (an `EDMDenoiser` with SVD's
v-prediction) and items carry `latents` (F, C, h, w) and `lang_emb` (D,) like `vampo.data.latents`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from vampo.diffusion import SVD_VPRED, EDMDenoiser
from vampo.models.text import SentenceEmbeddingText, cond_from_batch


@dataclass(frozen=True)
class ToySize:
    """Shapes of the toy model and data."""

    frames: int = 4  # F, clip length (frame 0 is the conditioning frame)
    channels: int = 2  # C, latent channels
    size: int = 8  # h = w, latent side
    text_dim: int = 16  # D, language-embedding width
    hidden: int = 16  # conv width of the toy net
    num_tasks: int = 4  # distinct motions in the synthetic data


class TinyVideoNet(nn.Module):
    """F_θ(c_in·x, c_noise, cond): 3-D convs over (F, h, w) on [x, first frame], FiLM from σ and the text."""

    def __init__(self, size: ToySize):
        super().__init__()
        c, h = size.channels, size.hidden
        self.inp = nn.Conv3d(2 * c, h, 3, padding=1)
        self.mid = nn.Conv3d(h, h, 3, padding=1)
        self.out = nn.Conv3d(h, c, 3, padding=1)
        self.film = nn.Sequential(nn.Linear(1 + size.text_dim, h), nn.SiLU(), nn.Linear(h, 2 * h))
        self.act = nn.SiLU()

    def forward(self, x_in: Tensor, c_noise: Tensor, cond: dict[str, Tensor]) -> Tensor:
        b, f = x_in.shape[:2]
        first = cond["first_latent"][:, None].expand(-1, f, -1, -1, -1)  # (B, F, C, h, w)
        z = torch.cat([x_in, first.to(x_in.dtype)], dim=2).transpose(1, 2)  # (B, 2C, F, h, w)
        text = cond["text"].mean(dim=1)  # (B, D) pooled tokens
        scale, shift = self.film(torch.cat([c_noise[:, None].to(text.dtype), text], dim=1)).chunk(2, dim=1)
        hdn = self.act(self.inp(z))
        hdn = hdn * (1 + scale[:, :, None, None, None]) + shift[:, :, None, None, None]
        hdn = self.act(self.mid(hdn)) + hdn
        return self.out(hdn).transpose(1, 2)  # (B, F, C, h, w)


def toy_policy(size: ToySize = ToySize(), seed: int = 0) -> EDMDenoiser:
    """The toy VPM: EDM v-prediction (σ_data = 1) around `TinyVideoNet`; weights from `seed`."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return EDMDenoiser(TinyVideoNet(size), SVD_VPRED)


def vpm_cond(batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """The toy's cond through the one conditioning path (`cond_from_batch`): `lang_emb` (B, D) as one text token."""
    return cond_from_batch(batch, SentenceEmbeddingText(batch["lang_emb"].shape[-1]), batch["latents"].device)


class SyntheticLatents(Dataset):
    """Clips of a Gaussian blob translated by a task-dependent velocity; the task is encoded in `lang_emb`.

    Deterministic in (seed, index). Item: `latents` float32 (F, C, h, w), `lang_emb` float32 (D,), `task` str,
    `lang` str, `index` int — the latent-cache keys the trainer reads.
    """

    def __init__(self, n: int, size: ToySize = ToySize(), seed: int = 0):
        if n < 1:
            raise ValueError(f"synthetic dataset size must be >= 1, got {n}")
        self.n, self.size, self.seed = n, size, seed
        g = torch.Generator().manual_seed(seed)
        self.task_emb = torch.nn.functional.normalize(torch.randn(size.num_tasks, size.text_dim, generator=g), dim=1)
        angles = torch.arange(size.num_tasks, dtype=torch.float32) * (2 * torch.pi / size.num_tasks)
        self.velocity = torch.stack([angles.cos(), angles.sin()], dim=1)  # (T, 2) pixels per frame

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.n:
            raise IndexError(f"index {index} out of range for {self.n} synthetic clips")
        s = self.size
        g = torch.Generator().manual_seed(self.seed * 100_003 + index + 1)
        task = int(torch.randint(s.num_tasks, (1,), generator=g))
        centre = torch.rand(2, generator=g) * (s.size - 1)
        amp = torch.randn(s.channels, generator=g)
        coords = torch.arange(s.size, dtype=torch.float32)
        frames = []
        for f in range(s.frames):
            cy, cx = centre + f * self.velocity[task]
            blob = torch.exp(-((coords[:, None] - cy) ** 2 + (coords[None, :] - cx) ** 2) / (2 * 1.5**2))  # (h, w)
            frames.append(amp[:, None, None] * blob)  # (C, h, w)
        return {
            "latents": torch.stack(frames),  # (F, C, h, w)
            "lang_emb": self.task_emb[task].clone(),
            "task": f"move_{task}",
            "lang": f"move the blob in direction {task}",
            "index": index,
        }
