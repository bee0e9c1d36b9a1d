#!/usr/bin/env python3
"""vae_layer_fixtures.py -- Wan2.2 VAE layer references from diffusers, for the kernel tests.

Writes `tests/fixtures/vae_layers/layers.safetensors`: small random inputs, weights and
diffusers' outputs (float32) of the single layers the engine's VAE kernels implement, each
array in the engine's frame-major layout `[F, C, H, W]` (diffusers' `[1, C, T, H, W]` with
`T` moved to the front), read by `tests/kernel_vae_layers.rs`. Deterministic (seed 0);
rewrites that file completely.

Usage (from the repository root; torch, diffusers 0.4x):

    /work/venv-torch/bin/python tools/vae_layer_fixtures.py

CI never runs this script: the tests read the committed file only.

Cases (prefix of the array names):
- `causal3`: `WanCausalConv3d(6, 10, 3, padding=1)` on one frame (cache None: two zero
  frames of causal padding), `.weight [10, 6, 3, 3, 3]`, `.bias`, `.x`, `.y`.
- `causal1`: `WanCausalConv3d(6, 10, 1)` (the residual block's shortcut).
- `down`: `WanResample(6, "downsample2d").resample` (ZeroPad2d(0, 1, 0, 1) + 3x3 stride 2)
  on a 9 x 13 frame: `.weight [6, 6, 3, 3]`, `.bias`, `.x`, `.y`.
- `norm`: `WanRMS_norm(10, images=False)` with random gamma, `.gamma [10, 1, 1, 1]`, `.x`,
  `.y` and `.y_silu` (followed by `nn.SiLU`).
- `avgdown_t2`: `AvgDown3D(8, 16, factor_t=2, factor_s=2)` on one frame; `avgdown_t1`:
  `AvgDown3D(16, 16, factor_t=1, factor_s=2)`.
- `dupup_first`: `DupUp3D(16, 16, factor_t=2, factor_s=2)(x, first_chunk=True)` on one
  frame; `dupup_chunk`: the same module, first_chunk=False, on two frames; `dupup_t1`:
  `DupUp3D(16, 8, factor_t=1, factor_s=2)`.
- `patchify`, `unpatchify`: patch size 2 on a 3-channel 6 x 10 frame and back.
- `upsample`: `WanUpsample(scale_factor=(2.0, 2.0), mode="nearest-exact")` on 2 frames.
"""

from pathlib import Path

import torch
from diffusers.models.autoencoders import autoencoder_kl_wan as wan
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "tests" / "fixtures" / "vae_layers" / "layers.safetensors"


def fm(x):
    """diffusers' [1, C, T, H, W] -> frame-major [T, C, H, W]."""
    assert x.dim() == 5 and x.shape[0] == 1
    return x[0].permute(1, 0, 2, 3).contiguous()


def main():
    torch.manual_seed(0)
    out = {}
    with torch.no_grad():
        x = torch.randn(1, 6, 1, 9, 13)
        for name, k, pad in [("causal3", 3, 1), ("causal1", 1, 0)]:
            conv = wan.WanCausalConv3d(6, 10, k, padding=pad)
            out[f"{name}.weight"] = conv.weight.clone()
            out[f"{name}.bias"] = conv.bias.clone()
            out[f"{name}.x"] = fm(x)
            out[f"{name}.y"] = fm(conv(x))

        res = wan.WanResample(6, "downsample2d").resample
        x2 = torch.randn(1, 6, 9, 13)
        out["down.weight"] = res[1].weight.clone()
        out["down.bias"] = res[1].bias.clone()
        out["down.x"] = x2
        out["down.y"] = res(x2)

        norm = wan.WanRMS_norm(10, images=False)
        norm.gamma.copy_(torch.randn(10, 1, 1, 1))
        xn = torch.randn(1, 10, 1, 5, 7) * 3.0
        out["norm.gamma"] = norm.gamma.clone()
        out["norm.x"] = fm(xn)
        out["norm.y"] = fm(norm(xn))
        out["norm.y_silu"] = fm(torch.nn.SiLU()(norm(xn)))

        for name, m, shape in [
            ("avgdown_t2", wan.AvgDown3D(8, 16, factor_t=2, factor_s=2), (1, 8, 1, 6, 10)),
            ("avgdown_t1", wan.AvgDown3D(16, 16, factor_t=1, factor_s=2), (1, 16, 1, 4, 6)),
        ]:
            xa = torch.randn(*shape)
            out[f"{name}.x"] = fm(xa)
            out[f"{name}.y"] = fm(m(xa))

        up = wan.DupUp3D(16, 16, factor_t=2, factor_s=2)
        for name, t, first in [("dupup_first", 1, True), ("dupup_chunk", 2, False)]:
            xd = torch.randn(1, 16, t, 3, 5)
            out[f"{name}.x"] = fm(xd)
            out[f"{name}.y"] = fm(up(xd, first_chunk=first))
        xd = torch.randn(1, 16, 1, 2, 3)
        out["dupup_t1.x"] = fm(xd)
        out["dupup_t1.y"] = fm(wan.DupUp3D(16, 8, factor_t=1, factor_s=2)(xd))

        xp = torch.randn(1, 3, 1, 6, 10)
        p = wan.patchify(xp, 2)
        out["patchify.x"] = fm(xp)
        out["patchify.y"] = fm(p)
        xq = torch.randn(1, 12, 1, 3, 5)
        out["unpatchify.x"] = fm(xq)
        out["unpatchify.y"] = fm(wan.unpatchify(xq, 2))

        xu = torch.randn(2, 5, 3, 4)
        out["upsample.x"] = xu
        out["upsample.y"] = wan.WanUpsample(scale_factor=(2.0, 2.0), mode="nearest-exact")(xu)

    OUT.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.float().clone().contiguous() for k, v in out.items()}, str(OUT))
    print(f"wrote {OUT} ({len(out)} arrays)")


if __name__ == "__main__":
    main()
