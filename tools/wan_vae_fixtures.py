#!/usr/bin/env python3
"""wan_vae_fixtures.py -- Wan2.2 VAE reference fixtures from diffusers.

Writes `tests/fixtures/wan_vae/<name>/` for each tiny random `AutoencoderKLWan` below
(the Wan2.2 / TI2V-5B layout: is_residual, 12 = 3 * 2 * 2 patchified channels, 16x
spatial compression) and rewrites those directories completely. Deterministic (fixed
seeds).

Usage (from the repository root; torch, diffusers 0.43, pillow, safetensors):

    /work/venv-torch/bin/python tools/wan_vae_fixtures.py

CI never runs this script: the engine's tests read the committed files only, and
neither the Rust build nor its tests need torch.

Each fixture directory is a `save_pretrained` directory (SPEC section 11's `vae/` part
of a bundle) plus the input and diffusers' float32 results:

- `config.json`, `diffusion_pytorch_model.safetensors` (f32; every parameter
  re-initialised: conv weights N(0, 1/fan_in_spatial), biases N(0, 0.1^2), norm gammas
  1 + N(0, 0.1^2), the decoder's conv_out halved; `latents_mean`/`latents_std` random, std in [0.5, 2])
- `image.png` (smooth synthetic RGB, H x W non-square)
- `expected.safetensors` (all f32):
  - `image [1, 3, 1, H, W]` = png / 127.5 - 1 (the encoder input, in [-1, 1])
  - `mu [1, z, 1, H/16, W/16]` = `encode(image).latent_dist.mode()`
  - `cond_latent [1, z, 1, H/16, W/16]` = (mu - latents_mean) / latents_std
  - `decoded_1 [1, 3, 1, H, W]` = `decode(cond_latent * std + mean).sample` (clamped)
  - `latent_3 [1, z, 3, H/16, W/16]` (random N(0, 1), normalised space) and
    `decoded_3 [1, 3, 9, H, W]` = `decode(latent_3 * std + mean).sample` (diffusers'
    causal chunking: the first latent frame alone gives 1 frame, each later one 4)
  - encoder intermediates of the single-frame encode (`[1, C, 1, h, w]`):
    `enc.patchify` (12 channels, channel = c*4 + pw*2 + ph), `enc.conv_in`,
    `enc.down.{i}` (output of down block i), `enc.mid`, `enc.out` (the encoder's
    output before `quant_conv`, 2z channels), `enc.quant` (after `quant_conv`)
  - decoder intermediates of the `decoded_1` decode: `dec1.post_quant`,
    `dec1.conv_in`, `dec1.mid`, `dec1.up.{i}`, `dec1.out` (12 channels before
    unpatchify and clamp)
"""

import json
import shutil
from pathlib import Path

import numpy as np
import torch
from diffusers import AutoencoderKLWan
from PIL import Image
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "tests" / "fixtures" / "wan_vae"

# The Wan2.2 layout every fixture shares (TI2V-5B's values except the widths).
COMMON = dict(
    is_residual=True,
    in_channels=12,
    out_channels=12,
    patch_size=2,
    scale_factor_spatial=16,
    scale_factor_temporal=4,
    temperal_downsample=[False, True, True],
    attn_scales=[],
)

# name -> (config, image height, image width, seed)
FIXTURES = {
    # two residual blocks per level, 4x widest level, z 8
    "a": (dict(base_dim=8, decoder_base_dim=8, z_dim=8, dim_mult=[1, 2, 4, 4], num_res_blocks=2), 64, 96, 1),
    # one residual block per level, decoder wider than the encoder, z 4, odd latent grid
    "b": (dict(base_dim=8, decoder_base_dim=16, z_dim=4, dim_mult=[1, 2, 2, 2], num_res_blocks=1), 48, 80, 2),
}


def reinit(model: torch.nn.Module, gen: torch.Generator) -> None:
    """Re-initialise every parameter so that activations stay O(1)."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("gamma"):
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=gen))
            elif name.endswith("bias"):
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
            elif name.endswith("weight") and p.dim() >= 4:
                # fan-in over the spatial taps only: one frame meets only the last
                # temporal tap of each causal conv
                fan_in = p.shape[1] * p.shape[-1] * p.shape[-2]
                p.copy_(torch.randn(p.shape, generator=gen) / fan_in**0.5)
            else:
                raise ValueError(f"unexpected parameter {name} {tuple(p.shape)}")
        # a smaller decoder head keeps most decoded pixels inside the [-1, 1] clamp
        model.decoder.conv_out.weight.mul_(0.5)


def synthetic_image(h: int, w: int, seed: int) -> np.ndarray:
    """Smooth RGB uint8 [h, w, 3]: gradients and low-frequency waves."""
    y, x = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    ph = 0.7 * seed
    r = 0.5 + 0.35 * np.sin(2 * np.pi * (1.3 * x + 0.4 * y) + ph)
    g = 0.5 + 0.35 * np.cos(2 * np.pi * (0.6 * x - 1.1 * y) + 2 * ph) * y
    b = 0.2 + 0.6 * x * (1 - y) + 0.1 * np.sin(6 * np.pi * x * y)
    img = np.stack([r, g, b], -1)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def hook_outputs(store: dict, modules: dict) -> list:
    handles = []
    for key, mod in modules.items():

        def hook(_m, _inp, out, key=key):
            store[key] = out.detach().clone()

        handles.append(mod.register_forward_hook(hook))
    return handles


def build(name: str, cfg: dict, h: int, w: int, seed: int) -> None:
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    z = cfg["z_dim"]
    mean = (0.5 * torch.randn(z, generator=gen)).tolist()
    std = (0.5 + 1.5 * torch.rand(z, generator=gen)).tolist()
    mean = [round(v, 4) for v in mean]
    std = [round(v, 4) for v in std]
    model = AutoencoderKLWan(**COMMON, **cfg, latents_mean=mean, latents_std=std).eval().float()
    reinit(model, gen)

    d = OUT / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    model.save_pretrained(d, safe_serialization=True)

    img = synthetic_image(h, w, seed)
    Image.fromarray(img).save(d / "image.png")
    x = torch.from_numpy(img.astype(np.float32) / 127.5 - 1.0).permute(2, 0, 1)[None, :, None]

    mean_t = torch.tensor(mean, dtype=torch.float32).view(1, z, 1, 1, 1)
    std_t = torch.tensor(std, dtype=torch.float32).view(1, z, 1, 1, 1)
    out = {"image": x}
    enc = model.encoder
    mods = {"enc.conv_in": enc.conv_in, "enc.mid": enc.mid_block, "enc.out": enc, "enc.quant": model.quant_conv}
    mods.update({f"enc.down.{i}": blk for i, blk in enumerate(enc.down_blocks)})
    store = {}
    handles = hook_outputs(store, mods)
    with torch.no_grad():
        mu = model.encode(x).latent_dist.mode()
    for hd in handles:
        hd.remove()
    out.update(store)
    from diffusers.models.autoencoders.autoencoder_kl_wan import patchify

    out["enc.patchify"] = patchify(x, 2)
    out["mu"] = mu
    cond = (mu - mean_t) / std_t
    out["cond_latent"] = cond

    dec = model.decoder
    mods = {"dec1.post_quant": model.post_quant_conv, "dec1.conv_in": dec.conv_in, "dec1.mid": dec.mid_block}
    mods["dec1.out"] = dec
    mods.update({f"dec1.up.{i}": blk for i, blk in enumerate(dec.up_blocks)})
    store = {}
    handles = hook_outputs(store, mods)
    with torch.no_grad():
        out["decoded_1"] = model.decode(cond * std_t + mean_t).sample
    for hd in handles:
        hd.remove()
    out.update(store)

    lat3 = torch.randn((1, z, 3, h // 16, w // 16), generator=gen)
    out["latent_3"] = lat3
    with torch.no_grad():
        out["decoded_3"] = model.decode(lat3 * std_t + mean_t).sample

    out = {k: v.contiguous().float() for k, v in sorted(out.items())}
    save_file(out, str(d / "expected.safetensors"))
    cfg_saved = json.loads((d / "config.json").read_text())
    print(f"{name}: {json.dumps({k: cfg_saved[k] for k in cfg})} image {h}x{w}")
    for k, v in out.items():
        sat = (v.abs() >= 1.0).float().mean().item() if k.startswith("decoded") else float("nan")
        print(f"  {k:16s} {str(list(v.shape)):24s} rms {v.pow(2).mean().sqrt().item():8.4f} sat {sat:.3f}")
    size = sum(f.stat().st_size for f in d.iterdir())
    print(f"  dir size {size / 1e6:.2f} MB")


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for name, (cfg, h, w, seed) in FIXTURES.items():
        build(name, cfg, h, w, seed)


if __name__ == "__main__":
    main()
