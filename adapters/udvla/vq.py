"""Image tokenizers: images in [-1, 1] -> code grids (8x spatial downsampling) and back.

``Emu3ImageTokenizer`` wraps transformers' ``Emu3VQVAE`` (the real one: codebook 32768).
``TinyVQ`` is a small VQ-VAE with the same interface, trainable on CPU for tests and small experiments.
``preprocess`` is UD-VLA's resize to grid*8 (bicubic, rescale, mean=std=0.5), done with torch.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from vla_bench.types import VlaBenchError


def preprocess(image: np.ndarray, grid_h: int, grid_w: int, factor: int = 8) -> torch.Tensor:
    """uint8 (H, W, 3) -> float [3, grid_h*factor, grid_w*factor] in [-1, 1] (bicubic, antialiased)."""
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise VlaBenchError(f"expected an RGB image (H, W, 3), got shape {arr.shape}")
    x = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)[None].float() / 255.0
    size = (grid_h * factor, grid_w * factor)
    if tuple(x.shape[-2:]) != size:
        x = torch.nn.functional.interpolate(x, size=size, mode="bicubic", antialias=True, align_corners=False)
    return ((x.clamp(0, 1) - 0.5) / 0.5)[0]


def to_uint8(x: torch.Tensor) -> np.ndarray:
    """[3, H, W] in [-1, 1] -> uint8 (H, W, 3)."""
    return ((x.detach().float().clamp(-1, 1) + 1) * 127.5).round().byte().permute(1, 2, 0).cpu().numpy()


class Emu3ImageTokenizer:
    """The Emu3 VQ-VAE (``transformers.Emu3VQVAE``) behind the image-tokenizer interface."""

    def __init__(self, vqvae) -> None:
        self.vq = vqvae.eval()
        self.codebook_size = int(vqvae.config.codebook_size)
        self.factor = int(vqvae.vision_spatial_factor)

    @classmethod
    def tiny(cls, codebook_size: int = 64, seed: int = 0) -> "Emu3ImageTokenizer":
        """A random small Emu3VQVAE (factor 8, no attention, one res block) for id/shape tests."""
        from transformers import Emu3VQVAE, Emu3VQVAEConfig

        cfg = Emu3VQVAEConfig(codebook_size=codebook_size, base_channels=32, hidden_size=32,
                              channel_multiplier=[1, 1, 1, 1], attn_resolutions=[], num_res_blocks=1,
                              temporal_downsample_factor=2, embed_dim=4, latent_channels=4)
        torch.manual_seed(seed)
        return cls(Emu3VQVAE(cfg))

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        sizes = torch.tensor([list(images.shape[-2:])] * images.shape[0])
        out = self.vq.encode(images.to(next(self.vq.parameters()).dtype), sizes)
        return torch.stack(list(out.image_tokens)).long()

    @torch.no_grad()
    def decode(self, codes: torch.Tensor) -> torch.Tensor:
        return self.vq.decode(codes.long()).float().clamp(-1, 1)


class TinyVQ(nn.Module):
    """A small VQ-VAE: three stride-2 convs (8x), nearest-codebook quantiser, transposed-conv decoder."""

    factor = 8

    def __init__(self, codebook_size: int = 64, channels: int = 32, embed_dim: int = 8, beta: float = 0.25) -> None:
        super().__init__()
        c = channels
        self.codebook_size, self.beta = codebook_size, beta
        self.enc = nn.Sequential(nn.Conv2d(3, c, 4, 2, 1), nn.ReLU(), nn.Conv2d(c, c, 4, 2, 1), nn.ReLU(),
                                 nn.Conv2d(c, embed_dim, 4, 2, 1))
        self.codebook = nn.Embedding(codebook_size, embed_dim)
        nn.init.uniform_(self.codebook.weight, -1 / codebook_size, 1 / codebook_size)
        self.dec = nn.Sequential(nn.ConvTranspose2d(embed_dim, c, 4, 2, 1), nn.ReLU(),
                                 nn.ConvTranspose2d(c, c, 4, 2, 1), nn.ReLU(), nn.ConvTranspose2d(c, 3, 4, 2, 1))

    def _nearest(self, z: torch.Tensor) -> torch.Tensor:
        flat = z.permute(0, 2, 3, 1).reshape(-1, z.shape[1])
        d = torch.cdist(flat, self.codebook.weight)
        return d.argmin(-1).view(z.shape[0], z.shape[2], z.shape[3])

    def _check(self, images: torch.Tensor) -> None:
        if images.dim() != 4 or images.shape[1] != 3 or images.shape[2] % 8 or images.shape[3] % 8:
            raise VlaBenchError(f"TinyVQ expects [B, 3, H, W] with H, W multiples of 8, got {tuple(images.shape)}")

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        self._check(images)
        return self._nearest(self.enc(images))

    @torch.no_grad()
    def decode(self, codes: torch.Tensor) -> torch.Tensor:
        q = self.codebook(codes.long()).permute(0, 3, 1, 2)
        return torch.tanh(self.dec(q))

    def loss(self, images: torch.Tensor) -> torch.Tensor:
        """Reconstruction + codebook + commitment loss, straight-through estimator."""
        self._check(images)
        z = self.enc(images)
        q = self.codebook(self._nearest(z)).permute(0, 3, 1, 2)
        recon = torch.tanh(self.dec(z + (q - z).detach()))
        return (nn.functional.mse_loss(recon, images) + nn.functional.mse_loss(q, z.detach())
                + self.beta * nn.functional.mse_loss(z, q.detach()))

    def fit(self, images: torch.Tensor, steps: int = 100, lr: float = 2e-3, seed: int = 0) -> list[float]:
        torch.manual_seed(seed)
        opt = torch.optim.Adam(self.parameters(), lr=lr)
        losses = []
        self.train()
        for _ in range(steps):
            loss = self.loss(images)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        self.eval()
        return losses
