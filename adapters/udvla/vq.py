"""Image tokenizers: images in [-1, 1] -> code grids (8x spatial downsampling) and back.

``Emu3ImageTokenizer`` wraps transformers' ``Emu3VQVAE`` (the real one: codebook 32768).
``TinyVQ`` is a small VQ-VAE with the same interface, trainable on CPU for tests and small experiments.
``preprocess`` is UD-VLA's resize to grid*8 (bicubic, rescale, mean=std=0.5), done with torch.
``load_vq`` reads either an HF-format ``Emu3VQVAE`` folder or BAAI's original ``Emu3-VisionTokenizer``
folder (remote-code parameter names), converting the latter (``convert_baai_vq_state_dict``).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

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


# ---- BAAI Emu3-VisionTokenizer -> transformers Emu3VQVAE
# The renames transformers applies in models/emu3/convert_emu3_weights_to_hf.py (KEYS_TO_MODIFY_MAPPING), in
# the same order, for a standalone VQ-VAE: that script also prefixes model.vqmodel. because it builds the
# whole Emu3ForConditionalGeneration; Emu3VQVAE's own keys have no prefix. BAAI's attention projections are
# 1x1 convolutions ([C, C, 1, 1]); transformers uses linear layers ([C, C]).
BAAI_VQ_RENAMES = (
    (r"\.q\.", ".q_proj."),
    (r"\.k\.", ".k_proj."),
    (r"\.v\.", ".v_proj."),
    (r"\.proj_out\.", ".out_proj."),
    (r"mid\.attn_1\.norm\.", "mid.attn_norm."),
    (r"attn\.0\.norm\.", "attn_norms.0."),
    (r"attn\.1\.norm\.", "attn_norms.1."),
    (r"attn\.2\.norm\.", "attn_norms.2."),
    (r"attn\.3\.norm\.", "attn_norms.3."),
    (r"\.down\.", ".down_block.down."),
    (r"\.up\.", ".up_block.up."),
    (r"\.mid\.", ".middle_block."),
)
_ATTN_CONV = ("q", "k", "v", "proj_out")
# BAAI config field -> Emu3VQVAEConfig field
BAAI_VQ_CONFIG = {"codebook_size": "codebook_size", "embed_dim": "embed_dim", "z_channels": "latent_channels",
                  "double_z": "double_latent", "in_channels": "in_channels", "out_channels": "out_channels",
                  "temporal_downsample_factor": "temporal_downsample_factor", "ch": "base_channels",
                  "ch_mult": "channel_multiplier", "num_res_blocks": "num_res_blocks",
                  "attn_resolutions": "attn_resolutions"}


def baai_vq_key_to_hf(key: str) -> str:
    for old, new in BAAI_VQ_RENAMES:
        key = re.sub(old, new, key)
    return key


def convert_baai_vq_state_dict(state: dict) -> dict:
    """BAAI remote-code VQ-VAE parameter names/shapes -> ``transformers.Emu3VQVAE`` ones."""
    out = {}
    for key, value in state.items():
        parts = key.split(".")
        if len(parts) > 1 and parts[-1] == "weight" and parts[-2] in _ATTN_CONV and value.ndim == 4:
            if tuple(value.shape[2:]) != (1, 1):
                raise VlaBenchError(f"BAAI VQ attention weight {key} is not a 1x1 convolution: {tuple(value.shape)}")
            value = value.reshape(value.shape[0], value.shape[1])
        new = baai_vq_key_to_hf(key)
        if new in out:
            raise VlaBenchError(f"BAAI VQ conversion maps two parameters onto {new!r}")
        out[new] = value
    return out


def is_baai_vq_config(cfg: dict) -> bool:
    return "ch" in cfg or "ch_mult" in cfg or str(cfg.get("model_type", "")).lower() == "emu3visionvq"


def hf_vq_config_from_baai(cfg: dict):
    """A BAAI ``config.json`` dict -> ``Emu3VQVAEConfig``. The attention width (HF ``hidden_size``) is the
    channel count at the attention levels, which is base * the last multiplier for the released config."""
    from transformers import Emu3VQVAEConfig

    kw = {new: cfg[old] for old, new in BAAI_VQ_CONFIG.items() if old in cfg}
    ch, mult = int(cfg.get("ch", 256)), list(cfg.get("ch_mult", [1, 2, 2, 4]))
    widths = {ch * mult[i] for i in cfg.get("attn_resolutions", [3]) if i < len(mult)} | {ch * mult[-1]}
    if len(widths) != 1:
        raise VlaBenchError(f"BAAI VQ config has attention at levels of different widths {sorted(widths)}; "
                            "Emu3VQVAE uses one attention width")
    return Emu3VQVAEConfig(**kw, hidden_size=widths.pop(), num_attention_heads=1,
                           attention_dropout=float(cfg.get("dropout", 0.0)))


def _read_weights(folder: Path) -> dict:
    import torch as _torch
    from safetensors.torch import load_file

    index = folder / "model.safetensors.index.json"
    if index.exists():
        state = {}
        for f in sorted(set(json.loads(index.read_text())["weight_map"].values())):
            state.update(load_file(str(folder / f)))
        return state
    if (folder / "model.safetensors").exists():
        return load_file(str(folder / "model.safetensors"))
    if (folder / "pytorch_model.bin").exists():
        return _torch.load(folder / "pytorch_model.bin", map_location="cpu", weights_only=True)
    raise VlaBenchError(f"{folder} has no model.safetensors(.index.json) or pytorch_model.bin")


def load_baai_vq(folder, device: str = "cpu", dtype: torch.dtype = torch.float32):
    """BAAI's ``Emu3-VisionTokenizer`` folder (config.json + weights under the original names) -> Emu3VQVAE,
    loaded strictly after conversion."""
    from transformers import Emu3VQVAE

    folder = Path(folder)
    cfg = json.loads((folder / "config.json").read_text())
    model = Emu3VQVAE(hf_vq_config_from_baai(cfg))
    state = convert_baai_vq_state_dict(_read_weights(folder))
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise VlaBenchError(f"converted BAAI VQ weights do not match Emu3VQVAE: {exc}") from exc
    return model.to(device=device, dtype=dtype).eval()


def load_vq(folder, device: str = "cpu", dtype: torch.dtype = torch.float32) -> Emu3ImageTokenizer:
    """An image tokenizer folder in either format: HF ``Emu3VQVAE`` (model_type emu3_vqgan) or BAAI's."""
    from transformers import Emu3VQVAE

    folder = Path(folder)
    if not (folder / "config.json").exists():
        raise VlaBenchError(f"VQ folder {folder} has no config.json")
    cfg = json.loads((folder / "config.json").read_text())
    if is_baai_vq_config(cfg):
        return Emu3ImageTokenizer(load_baai_vq(folder, device, dtype))
    return Emu3ImageTokenizer(Emu3VQVAE.from_pretrained(folder).to(device=device, dtype=dtype))
