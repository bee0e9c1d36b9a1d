#!/usr/bin/env python3
"""ewam_ref.py -- independent float64 NumPy oracle for one EWAM policy call.

This is a plain, unoptimised, float64 re-implementation of the model contract in
SPEC.md (sections 1-8).  It exists to pin down the spec's ambiguities against the
reference fixtures (shared/fixtures/tiny-*) and to serve as the project's
independent oracle: it shares no code with the Rust engine.

Usage:
    python3 tools/ewam_ref.py --case DIR [--steps 5]
        [--rtc inpaint|guided --rtc-horizon 5 --rtc-beta 5]
        [--explore]          # also show that rejected interpretations fail
        [--save OUT.safetensors]

It prints the relative L2 error ||ours - expected|| / ||expected|| of every output
in DIR/expected.safetensors.

Only numpy is needed (safetensors files are parsed by hand, which also covers bf16;
`pip install numpy`).  All computation is float64; weights/inputs are read in their
stored dtype (f32, f16 or bf16) and widened to float64.

The fixtures are float64 results stored as f32, so the error floor of this tool is
the f32 rounding of `expected` (~2-3e-8); with the interpretation below every
output of every fixture is *bit-identical* after rounding to f32.

Interpretation switches live in the `Interp` dataclass: the defaults are the
interpretation that reproduces the fixtures, and `--explore` flips one switch at a
time and prints the resulting error, documenting how strongly each choice is pinned
("REJECTED by this case" = worst error > 1e-6; "no effect" = unobservable there).

INTERPRETATION DECISIONS  (V = verified by fixtures, U = unverified, my choice)
 1 V  Timesteps are per token, t = 1000*sigma.  Video condition tokens t = 0,
      future tokens t = 1000*sigma_v[j]  (cond_time=step is rejected).
 2 V  Action stream: state token and registers take the action timestep like the
      chunk tokens (state_reg_time=zero is rejected).
 3 V  e = time_embedding.2(SiLU(time_embedding.0(sinusoid)))  (un-projected) feeds
      the heads; e0 = time_projection.1(SiLU(e)) -> [6, dim] feeds block modulation.
 4 V  Video head on the future tokens only, each with its own e; action head on the
      chunk tokens (stream indices 1..chunk) with their own e.
 5 V  full mode: condition rows are recomputed every step (they read the current
      future keys); freezing them after step 0 is rejected.  isolated mode: the
      condition rows are step-invariant, so caching == recomputing (no effect).
 6 V* VL padded rows (>= vl.lengths) are not run as queries.  Unobservable by
      construction (they are never keys), so either choice gives the same outputs.
 7 V  Image/text split = vl.image_mask restricted to valid tokens; image_mask==1 is
      vl_image.  (The fixture marks a padded token as image; it never gets mass.)
 8 V  Allocation: ALL action-stream queries (state + chunk + registers) count;
      softmax mass summed over heads and those queries, normalised to sum 1 per
      (sample, step, layer); output keeps the sample and step axes (no averaging).
      Per-head / per-query normalise-then-average variants are identical because
      every softmax row sums to 1.  chunk-only / state+chunk are rejected.
 9 V  rope3d: future frames continue the frame index after the condition frames;
      pairs interleaved; split dt/dh/dw = d-4*floor(d/6), 2*floor(d/6) x2.
10 V  rope1d over the whole action stream, positions 0..n-1 (state, chunk, regs).
11 V  Cross-attn (tiny-cross): on ALL video tokens (condition too), after the
      self-attn residual, before the FFN:  x += o(Attn(RMS(q(LN3(x)), norm_q),
      RMS(k(ctx), norm_k), v(ctx)))  with LN3 = LayerNorm(eps, norm3.weight,
      norm3.bias); all q/k/v/o have biases; no gate, no rope, all Lt rows visible;
      ctx = text_embedding.2(GELU_tanh(text_embedding.0(text))) with biases.
      Skipping condition tokens / dropping norm3 / erf GELU are rejected.
12 V  Phase = phase_head.2(SiLU(phase_head.0(mean over ALL action-stream tokens of
      the residual after the last block))) from the forward of the last step
      (sigma_{N-1}); no final norm.  Chunk-only mean / extra forward at sigma_N
      are rejected.
13 V  Step j evaluates the model at sigma_j and does x += (sigma_{j+1}-sigma_j) v,
      separate schedules for video (shift 5) and action (shift 1); x starts at noise.
14 V  RTC inpaint: before every step x[:d] = Y[:d] and those chunk tokens get t = 0
      (state/registers keep the action time); output[:d] = Y[:d] bit-exactly.
      Whether the Euler step touches x[:d] is unobservable (no effect).
15 V  RTC guided: x0_hat and w(sigma) use the current sigma_j (the one the model was
      evaluated at; w = beta at sigma = 1); e = W (Y - x0_hat) row-wise with the
      sample's own delay d, H = chunk, s = --rtc-horizon; only the action velocity
      is guided; the output prefix is NOT overwritten.  sigma_{j+1} and
      overwriting are rejected.
16 V  LayerNorm: biased variance, eps inside the sqrt; RMS: eps inside the sqrt;
      attention scale 1/sqrt(head_dim); GELU tanh in FFN and text MLP.
17 U  Seeded noise (section 6; fixtures carry explicit noise): standard SplitMix64,
      state = seed, each draw adds 0x9E3779B97F4A7C15 then mixes; u64 -> uniform
      ((x >> 11) + 1) * 2^-53 in (0, 1]; a Box-Muller pair consumes two draws (u1,
      then u2), r = sqrt(-2 ln u1), th = 2 pi u2, and yields BOTH r cos th then
      r sin th, in f64, each rounded to f32; one continuous stream: all of
      video.noise [B,C,F,H,W] in C order (= sample by sample), then all of
      action.noise [B,chunk,action_dim]; an odd total drops the last sine.
      For B = 1 this equals "per sample: video then action".
18 U  Missing optional inputs: vl.lengths -> all N valid; vl.image_mask -> all text;
      action.state -> zeros; noise -> drawn from --seed (default 0).
19 U  phase_head_dim == 0 -> phase output 0.0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import struct
import sys
from typing import Dict, Optional, Tuple

import numpy as np

# --------------------------------------------------------------------------------
# safetensors I/O (parsed by hand so that bf16 works without torch / ml_dtypes)
# --------------------------------------------------------------------------------

_DTYPES = {
    "F64": np.float64, "F32": np.float32, "F16": np.float16,
    "I64": np.int64, "I32": np.int32, "I16": np.int16, "I8": np.int8,
    "U64": np.uint64, "U32": np.uint32, "U16": np.uint16, "U8": np.uint8,
    "BOOL": np.bool_,
}


def read_safetensors(path: str) -> Tuple[Dict[str, np.ndarray], Dict[str, str]]:
    """Return ({name: array}, metadata).  Floats are returned as float64."""
    with open(path, "rb") as f:
        data = f.read()
    (hlen,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + hlen].decode("utf-8"))
    base = 8 + hlen
    meta = header.pop("__metadata__", {}) or {}
    out = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        raw = data[base + start: base + end]
        shape = tuple(info["shape"])
        dt = info["dtype"]
        if dt == "BF16":
            # bf16 -> f32 is bitcast(u32 << 16)  (SPEC section 9)
            u16 = np.frombuffer(raw, dtype="<u2").astype(np.uint32)
            arr = (u16 << 16).view(np.float32).reshape(shape)
        else:
            arr = np.frombuffer(raw, dtype=np.dtype(_DTYPES[dt]).newbyteorder("<")).reshape(shape)
        if arr.dtype.kind == "f":
            arr = arr.astype(np.float64)
        else:
            arr = arr.copy()
        out[name] = arr
    return out, meta


def write_safetensors(path: str, tensors: Dict[str, np.ndarray], meta: Optional[Dict[str, str]] = None):
    """Write float tensors as F32 (used by --save)."""
    header = {}
    blobs = []
    off = 0
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        if a.dtype.kind == "f":
            a = a.astype("<f4")
            dt = "F32"
        elif a.dtype == np.int32:
            dt = "I32"
        else:
            raise ValueError(f"unsupported dtype for {name}: {a.dtype}")
        b = a.tobytes()
        header[name] = {"dtype": dt, "shape": list(a.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    if meta:
        header["__metadata__"] = meta
    h = json.dumps(header).encode("utf-8")
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)


# --------------------------------------------------------------------------------
# Interpretation switches.  The defaults are the interpretation that matches the
# fixtures; the alternatives exist only so that --explore can show they do not.
# --------------------------------------------------------------------------------

@dataclasses.dataclass
class Interp:
    # full mode: condition rows recomputed every step (True) or frozen after step 0
    full_recompute_condition: bool = True
    # which action-stream queries count in the allocation telemetry:
    # "all" (state + chunk + registers), "chunk" (the action_dim chunk tokens only)
    alloc_queries: str = "all"
    # phase head mean over "all" action-stream tokens or "chunk" tokens only
    phase_tokens: str = "all"
    # phase from the forward at the last step ("last_step") or from an extra
    # forward at sigma_N ("extra")
    phase_from: str = "last_step"
    # RTC guided: which sigma enters x0_hat and w(sigma): "current" = sigma_j
    guided_sigma: str = "current"
    # RTC guided: does output[:d] get overwritten with the prefix as well?
    guided_overwrite_prefix: bool = False
    # RTC inpaint: pinned tokens take time 0 (True) or the step's time (False)
    inpaint_time0: bool = True
    # cross-attention: applied to condition tokens as well as future tokens
    cross_on_condition: bool = True
    # cross-attention pre-norm: "norm3" (LayerNorm with norm3 affine) or "none"
    cross_prenorm: str = "norm3"
    # allocation: image/text split uses image_mask restricted to valid tokens
    # "mask" = image iff image_mask==1 ; "not_mask" (swapped) just for explore
    image_split: str = "mask"
    # condition tokens' timestep: "zero" (t = 0) or "step" (the video step's t)
    cond_time: str = "zero"
    # state token and registers: "action" (the action timestep) or "zero"
    state_reg_time: str = "action"
    # run the padded VL rows as queries too (their keys stay masked)
    vl_pad_queries: bool = False
    # rope3d frame index of the first future frame: "continue" (= cond_frames) or "zero"
    future_frame_index: str = "continue"
    # GELU of the text embedding MLP: "tanh" (SPEC 3) or "erf"
    text_gelu: str = "tanh"


# --------------------------------------------------------------------------------
# Shared pieces (SPEC section 3)
# --------------------------------------------------------------------------------

def linear(x, w, b=None):
    """Linear(x) = x W^T + b, W stored [out, in]."""
    y = x @ w.T
    if b is not None:
        y = y + b
    return y


def layer_norm(x, eps, weight=None, bias=None):
    """LayerNorm over the last dim (biased variance); affine only if given."""
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    y = (x - mu) / np.sqrt(var + eps)
    if weight is not None:
        y = y * weight
    if bias is not None:
        y = y + bias
    return y


def rms_norm(x, w, eps):
    """RMS(x, w) = x / sqrt(mean(x^2) + eps) * w, over the last (full) dim."""
    return x / np.sqrt((x * x).mean(-1, keepdims=True) + eps) * w


def gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


def gelu_erf(x):
    return 0.5 * x * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


def silu(x):
    return x / (1.0 + np.exp(-x))


def sinusoidal(t, freq_dim):
    """Time embedding input: t [n] -> [n, freq_dim], cos first, w_j = 10000^(-j/half)."""
    half = freq_dim // 2
    w = np.power(10000.0, -np.arange(half, dtype=np.float64) / half)
    a = np.asarray(t, dtype=np.float64)[:, None] * w[None, :]
    return np.concatenate([np.cos(a), np.sin(a)], axis=1)


def time_embed(W, prefix, t, freq_dim, dim):
    """Per-token time embedding.

    t: [n] timesteps (= 1000 * sigma).  Returns e [n, dim] (un-projected, used by the
    heads) and e0 [n, 6, dim] (projected, used by block modulation).
    """
    emb = sinusoidal(t, freq_dim)
    h = linear(emb, W[prefix + "time_embedding.0.weight"], W[prefix + "time_embedding.0.bias"])
    e = linear(silu(h), W[prefix + "time_embedding.2.weight"], W[prefix + "time_embedding.2.bias"])
    e0 = linear(silu(e), W[prefix + "time_projection.1.weight"], W[prefix + "time_projection.1.bias"])
    return e, e0.reshape(-1, 6, dim)


# ---- RoPE (interleaved pairs) ----------------------------------------------------

def rope_apply(x, angles):
    """x [n, heads, head_dim], angles [n, head_dim/2] -> rotated x (pairs (2k, 2k+1))."""
    a = x[..., 0::2]
    b = x[..., 1::2]
    c = np.cos(angles)[:, None, :]
    s = np.sin(angles)[:, None, :]
    out = np.empty_like(x)
    out[..., 0::2] = a * c - b * s
    out[..., 1::2] = a * s + b * c
    return out


def axis_freqs(da, theta):
    """w_j = theta^(-2j/da), j < da/2."""
    return np.power(theta, -2.0 * np.arange(da // 2, dtype=np.float64) / da)


def rope3d_angles(frames, rows, cols, head_dim, theta, frame_offset=0):
    """Angles [frames*rows*cols, head_dim/2] for tokens ordered (f, row, col)."""
    d = head_dim
    dh = dw = 2 * (d // 6)
    dt = d - 2 * dh
    wt, wh, ww = axis_freqs(dt, theta), axis_freqs(dh, theta), axis_freqs(dw, theta)
    f, r, c = np.meshgrid(np.arange(frames) + frame_offset, np.arange(rows), np.arange(cols), indexing="ij")
    f, r, c = f.reshape(-1, 1), r.reshape(-1, 1), c.reshape(-1, 1)
    return np.concatenate([f * wt[None], r * wh[None], c * ww[None]], axis=1)


def rope1d_angles(n, head_dim, theta):
    p = np.arange(n, dtype=np.float64)[:, None]
    return p * axis_freqs(head_dim, theta)[None]


# --------------------------------------------------------------------------------
# Patchify / unpatchify (SPEC section 4, "Video tokens" and "Heads")
# --------------------------------------------------------------------------------

def patchify(lat, patch):
    """lat [C, F, H, W] -> features [tokens, C*pt*ph*pw], tokens (f,row,col), feature (c,p,q,r)."""
    C, F, H, Wd = lat.shape
    pt, ph, pw = patch
    x = lat.reshape(C, F // pt, pt, H // ph, ph, Wd // pw, pw)
    x = x.transpose(1, 3, 5, 0, 2, 4, 6)  # (f, row, col, c, p, q, r)
    return x.reshape((F // pt) * (H // ph) * (Wd // pw), C * pt * ph * pw)


def unpatchify(v, C, F, H, Wd, patch):
    """v [tokens, pt*ph*pw*C] laid out (p,q,r,c) -> out[c, f*pt+p, row*ph+q, col*pw+r]."""
    pt, ph, pw = patch
    x = v.reshape(F // pt, H // ph, Wd // pw, pt, ph, pw, C)  # (f,row,col,p,q,r,c)
    x = x.transpose(6, 0, 3, 1, 4, 2, 5)  # (c, f, p, row, q, col, r)
    return x.reshape(C, F, H, Wd)


# --------------------------------------------------------------------------------
# Flow schedule and RTC weights (SPEC section 7)
# --------------------------------------------------------------------------------

def flow_sigmas(n_steps, shift):
    u = 1.0 - np.arange(n_steps + 1, dtype=np.float64) / n_steps
    return shift * u / (1.0 + (shift - 1.0) * u)


def rtc_prefix_weights(H, s, d):
    """Guided-RTC soft mask W_i, i < H."""
    w = np.zeros(H)
    for i in range(H):
        if i < d:
            w[i] = 1.0
        elif i < H - s:
            c = (H - s - i) / (H - s - d + 1)
            w[i] = c * (math.exp(c) - 1.0) / (math.e - 1.0)
    return w


def rtc_guidance_weight(sigma, beta):
    """w(sigma) = min(beta, ((1-s)^2 + s^2) / ((1-s) s)); beta at sigma = 1 (and 0)."""
    if sigma >= 1.0 or sigma <= 0.0:
        return beta
    return min(beta, ((1.0 - sigma) ** 2 + sigma ** 2) / ((1.0 - sigma) * sigma))


# --------------------------------------------------------------------------------
# Seeded noise (SPEC section 6).  Fixtures carry explicit noise, so this is
# unverified; see decision 17 in the module docstring.
# --------------------------------------------------------------------------------

_M64 = (1 << 64) - 1


class SplitMix64:
    """Standard SplitMix64 (Vigna): state += golden gamma; mix; return."""

    def __init__(self, seed: int):
        self.state = seed & _M64

    def next_u64(self) -> int:
        self.state = (self.state + 0x9E3779B97F4A7C15) & _M64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
        return z ^ (z >> 31)


def u64_to_uniform(x: int) -> float:
    """Top 53 bits -> uniform in (0, 1]:  ((x >> 11) + 1) * 2^-53  (never 0, so log is safe)."""
    return ((x >> 11) + 1) * (1.0 / 9007199254740992.0)


def gaussian_stream(seed: int, n: int) -> np.ndarray:
    """n standard normals as f32.

    Each Box-Muller pair consumes two u64 (u1 then u2) and yields BOTH outputs, in the
    order r*cos(2 pi u2), r*sin(2 pi u2), with r = sqrt(-2 ln u1), computed in f64 and
    rounded to f32.  If n is odd the last sine is dropped.
    """
    g = SplitMix64(seed)
    out = np.empty(n, dtype=np.float32)
    i = 0
    while i < n:
        u1 = u64_to_uniform(g.next_u64())
        u2 = u64_to_uniform(g.next_u64())
        r = math.sqrt(-2.0 * math.log(u1))
        out[i] = np.float32(r * math.cos(2.0 * math.pi * u2))
        i += 1
        if i < n:
            out[i] = np.float32(r * math.sin(2.0 * math.pi * u2))
            i += 1
    return out


def seeded_noise(seed: int, B: int, video_shape, action_shape):
    """Noise for a batch from one seed: one continuous stream; all of video.noise
    [B, *video_shape] in C order (sample by sample), then all of action.noise
    [B, *action_shape] in C order.  Returns (video_noise, action_noise) as f32."""
    nv = B * int(np.prod(video_shape))
    na = B * int(np.prod(action_shape))
    z = gaussian_stream(seed, nv + na)
    return z[:nv].reshape((B,) + tuple(video_shape)), z[nv:].reshape((B,) + tuple(action_shape))


# --------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------

class EwamRef:
    def __init__(self, weights: Dict[str, np.ndarray], cfg: dict, interp: Interp = Interp()):
        self.W = weights
        self.cfg = cfg
        self.it = interp
        self.L = cfg["layers"]
        self.nh = cfg["heads"]
        self.hd = cfg["head_dim"]
        self.eps = cfg["eps"]
        self.theta = cfg["rope_theta"]
        self.v = cfg["video"]
        self.a = cfg["action"]
        self.vl = cfg["vl"]
        pt, ph, pw = self.v["patch"]
        self.gh = self.v["latent_height"] // ph
        self.gw = self.v["latent_width"] // pw
        self.tpf = self.gh * self.gw                     # tokens per latent frame
        self.n_cond = (self.v["cond_frames"] // pt) * self.tpf
        self.n_fut = (self.v["future_frames"] // pt) * self.tpf
        self.n_act = 1 + self.a["chunk"] + self.a["registers"]
        # rope tables (video: condition frames first, then future frames)
        fc, ff = self.v["cond_frames"] // pt, self.v["future_frames"] // pt
        off = fc if interp.future_frame_index == "continue" else 0
        self.rope_video = np.concatenate([
            rope3d_angles(fc, self.gh, self.gw, self.hd, self.theta, 0),
            rope3d_angles(ff, self.gh, self.gw, self.hd, self.theta, off)], 0)
        self.rope_action = rope1d_angles(self.n_act, self.hd, self.theta) if self.a["rope"] == "1d" else None

    # ---- small helpers --------------------------------------------------------
    def heads(self, x):
        return x.reshape(x.shape[0], self.nh, self.hd)

    def qkv(self, p, h, rope):
        """Stream projections: Q,K,V with bias, RMS q/k norms over the full vector, rope."""
        W = self.W
        q = rms_norm(linear(h, W[p + "q.weight"], W[p + "q.bias"]), W[p + "norm_q.weight"], self.eps)
        k = rms_norm(linear(h, W[p + "k.weight"], W[p + "k.bias"]), W[p + "norm_k.weight"], self.eps)
        v = linear(h, W[p + "v.weight"], W[p + "v.bias"])
        q, k, v = self.heads(q), self.heads(k), self.heads(v)
        if rope is not None:
            q, k = rope_apply(q, rope), rope_apply(k, rope)
        return q, k, v

    @staticmethod
    def attend(q, k, v, mask, hd):
        """q [nq,h,d], k/v [nk,h,d], mask [nq,nk] bool -> (out [nq,h*d], probs [h,nq,nk])."""
        s = np.einsum("qhd,khd->hqk", q, k) / math.sqrt(hd)
        s = np.where(mask[None], s, -np.inf)
        s = s - s.max(-1, keepdims=True)
        p = np.exp(s)
        p = p / p.sum(-1, keepdims=True)
        o = np.einsum("hqk,khd->qhd", p, v)
        return o.reshape(o.shape[0], -1), p

    # ---- VL stream (once per call) -------------------------------------------
    def vl_stream(self, hidden, n_valid):
        """hidden [source_layers, N, vl.dim] -> per-layer (K, V) of the valid tokens.

        Decision 6: only the valid tokens (< vl.lengths) are run as VL queries; padded
        rows are never keys, so they cannot influence anything that is output.
        """
        W, eps = self.W, self.eps
        kv = []
        z = None
        nq = hidden.shape[1] if self.it.vl_pad_queries else n_valid
        for l in range(self.L):
            src = hidden[self.vl["layer_map"][l], :nq]
            x = src if l == 0 else 0.5 * (src + z)
            p = f"vl.blocks.{l}."
            h = rms_norm(x, W[p + "norm.weight"], eps)
            q = rms_norm(h @ W[p + "self_attn.q.weight"].T, W[p + "self_attn.norm_q.weight"], eps)
            k = rms_norm(h @ W[p + "self_attn.k.weight"].T, W[p + "self_attn.norm_k.weight"], eps)
            v = h @ W[p + "self_attn.v.weight"].T
            q, k, v = self.heads(q), self.heads(k), self.heads(v)
            # self.vl["rope"] == "none" in every preset; no VL rope is defined.
            mask = np.zeros((nq, nq), bool)
            mask[:, :n_valid] = True          # padded VL tokens are never keys
            o, _ = self.attend(q, k, v, mask, self.hd)
            z = x + o @ W[p + "self_attn.o.weight"].T
            kv.append((k[:n_valid], v[:n_valid]))
        return kv

    # ---- cross-attention (Wan text conditioning) ------------------------------
    def text_context(self, text):
        W = self.W
        act = gelu_tanh if self.it.text_gelu == "tanh" else gelu_erf
        h = act(linear(text, W["video.text_embedding.0.weight"], W["video.text_embedding.0.bias"]))
        return linear(h, W["video.text_embedding.2.weight"], W["video.text_embedding.2.bias"])

    def cross_kv(self, ctx):
        """Per-layer cross-attention K/V of the projected text context (cached per call)."""
        W, eps = self.W, self.eps
        out = []
        for l in range(self.L):
            p = f"video.blocks.{l}.cross_attn."
            k = rms_norm(linear(ctx, W[p + "k.weight"], W[p + "k.bias"]), W[p + "norm_k.weight"], eps)
            v = linear(ctx, W[p + "v.weight"], W[p + "v.bias"])
            out.append((self.heads(k), self.heads(v)))
        return out

    def cross_attn(self, l, x, ckv):
        W, eps = self.W, self.eps
        p = f"video.blocks.{l}."
        if self.it.cross_prenorm == "norm3":
            h = layer_norm(x, eps, W[p + "norm3.weight"], W[p + "norm3.bias"])
        else:
            h = x
        q = rms_norm(linear(h, W[p + "cross_attn.q.weight"], W[p + "cross_attn.q.bias"]),
                     W[p + "cross_attn.norm_q.weight"], eps)
        k, v = ckv[l]
        o, _ = self.attend(self.heads(q), k, v, np.ones((x.shape[0], k.shape[0]), bool), self.hd)
        return linear(o, W[p + "cross_attn.o.weight"], W[p + "cross_attn.o.bias"])

    # ---- one joint forward over all blocks -------------------------------------
    def forward(self, xv, e0v, xa, e0a, vl_kv, vl_src, ckv, cond_cache=None):
        """One pass through all blocks for one sample.

        xv [n_cond+n_fut, vdim] video tokens (condition first), e0v [n, 6, vdim]
        xa [n_act, adim] action tokens, e0a [n_act, 6, adim]
        vl_kv: per-layer (K, V) of valid VL tokens; vl_src: per-VL-key source id
        (0 = text, 1 = image).  ckv: cross-attention K/V or None.
        cond_cache: if given (list per layer of (k, v, x_after_block)), the condition
        rows are taken from it instead of being recomputed (full-mode alternative).
        Returns (xv_out, xa_out, alloc [layers, 5], cond_record).
        """
        W, eps, it = self.W, self.eps, self.it
        nc, nf, na = self.n_cond, self.n_fut, self.n_act
        nv = nc + nf
        n_q = nv + na
        full = self.v["condition_attention"] == "full"
        alloc = np.zeros((self.L, 5))
        cond_record = []

        for l in range(self.L):
            kvl, vvl = vl_kv[l]
            # --- video pre-attention (SPEC 4, video step 1) ---
            pv = f"video.blocks.{l}."
            mv = W[pv + "modulation"].reshape(1, 6, -1) + e0v  # [n, 6, dim]
            hv = layer_norm(xv, eps) * (1.0 + mv[:, 1]) + mv[:, 0]
            qv, kv_, vv = self.qkv(pv + "self_attn.", hv, self.rope_video)
            if cond_cache is not None:
                kv_[:nc], vv[:nc] = cond_cache[l][0], cond_cache[l][1]
            # --- action pre-attention ---
            pa = f"action.blocks.{l}."
            ma = W[pa + "modulation"].reshape(1, 6, -1) + e0a
            ha = layer_norm(xa, eps) * (1.0 + ma[:, 1]) + ma[:, 0]
            qa, ka, va = self.qkv(pa + "self_attn.", ha, self.rope_action)

            # --- joint masked attention: keys [cond | future | action | VL] ---
            Q = np.concatenate([qv, qa], 0)
            K = np.concatenate([kv_, ka, kvl], 0)
            V = np.concatenate([vv, va, vvl], 0)
            nk = K.shape[0]
            mask = np.zeros((n_q, nk), bool)
            mask[:nc, :nc] = True                     # condition <- condition
            if full:
                mask[:nc, nc:nv] = True               # condition <- future (full only)
            mask[nc:nv, :nv] = True                   # future <- all video
            mask[nv:, :] = True                       # action <- video, action, valid VL
            O, P = self.attend(Q, K, V, mask, self.hd)

            # --- attention allocation of the action queries (SPEC 8) ---
            pa_rows = P[:, nv:, :]  # [heads, n_act, nk]
            if it.alloc_queries == "chunk":
                pa_rows = pa_rows[:, 1:1 + self.a["chunk"], :]
            elif it.alloc_queries == "state_chunk":
                pa_rows = pa_rows[:, :1 + self.a["chunk"], :]
            mass = pa_rows.sum(axis=(0, 1))  # per key
            vl_mass = mass[nv + na:]
            alloc[l, 0] = vl_mass[vl_src == 0].sum()
            alloc[l, 1] = vl_mass[vl_src == 1].sum()
            alloc[l, 2] = mass[:nc].sum()
            alloc[l, 3] = mass[nc:nv].sum()
            alloc[l, 4] = mass[nv:nv + na].sum()
            alloc[l] /= alloc[l].sum()

            # --- video residual, cross-attn, FFN (steps 2-4) ---
            xv_new = xv + mv[:, 2] * linear(O[:nv], W[pv + "self_attn.o.weight"], W[pv + "self_attn.o.bias"])
            if self.v["cross_attn"]:
                if it.cross_on_condition:
                    xv_new = xv_new + self.cross_attn(l, xv_new, ckv)
                else:
                    xv_new = xv_new.copy()
                    xv_new[nc:] = xv_new[nc:] + self.cross_attn(l, xv_new[nc:], ckv)
            hf = layer_norm(xv_new, eps) * (1.0 + mv[:, 4]) + mv[:, 3]
            ff = linear(gelu_tanh(linear(hf, W[pv + "ffn.0.weight"], W[pv + "ffn.0.bias"])),
                        W[pv + "ffn.2.weight"], W[pv + "ffn.2.bias"])
            xv_new = xv_new + mv[:, 5] * ff
            if cond_cache is not None:
                xv_new[:nc] = cond_cache[l][2]
            cond_record.append((kv_[:nc].copy(), vv[:nc].copy(), xv_new[:nc].copy()))
            xv = xv_new

            # --- action residual and FFN ---
            xa = xa + ma[:, 2] * linear(O[nv:], W[pa + "self_attn.o.weight"], W[pa + "self_attn.o.bias"])
            hf = layer_norm(xa, eps) * (1.0 + ma[:, 4]) + ma[:, 3]
            ff = linear(gelu_tanh(linear(hf, W[pa + "ffn.0.weight"], W[pa + "ffn.0.bias"])),
                        W[pa + "ffn.2.weight"], W[pa + "ffn.2.bias"])
            xa = xa + ma[:, 5] * ff
        return xv, xa, alloc, cond_record

    # ---- heads ---------------------------------------------------------------
    def head(self, prefix, x, e):
        """(shift, scale) = head.modulation + e  (e un-projected, per token)."""
        W = self.W
        m = W[prefix + "head.modulation"].reshape(1, 2, -1) + e[:, None, :]
        h = layer_norm(x, self.eps) * (1.0 + m[:, 1]) + m[:, 0]
        return linear(h, W[prefix + "head.head.weight"], W[prefix + "head.head.bias"])

    def phase(self, xa):
        W = self.W
        if self.it.phase_tokens == "chunk":
            xa = xa[1:1 + self.a["chunk"]]
        m = xa.mean(0)
        h = silu(linear(m, W["action.phase_head.0.weight"], W["action.phase_head.0.bias"]))
        return linear(h, W["action.phase_head.2.weight"], W["action.phase_head.2.bias"])[0]

    # ---- one policy call, one sample ------------------------------------------
    def run_sample(self, inp: dict, b: int, steps: int, rtc: Optional[dict]):
        W, it = self.W, self.it
        v, a = self.v, self.a
        C = v["latent_channels"]
        patch = v["patch"]
        vdim, adim = v["dim"], a["dim"]
        chunk = a["chunk"]

        # --- VL (once) ---
        hidden = inp["vl.hidden"][b]
        N = hidden.shape[1]
        n_valid = int(inp["vl.lengths"][b]) if "vl.lengths" in inp else N
        vl_kv = self.vl_stream(hidden, n_valid)
        if "vl.image_mask" in inp:
            img = inp["vl.image_mask"][b][:n_valid].astype(bool)
        else:
            img = np.zeros(n_valid, bool)
        if it.image_split == "not_mask":
            img = ~img
        vl_src = img.astype(int)  # 0 = text, 1 = image

        # --- text context (once) ---
        ckv = self.cross_kv(self.text_context(inp["text.context"][b])) if v["cross_attn"] else None

        # --- video tokens ---
        pe_w = W["video.patch_embedding.weight"].reshape(vdim, -1)
        pe_b = W["video.patch_embedding.bias"]
        x_cond_tok = linear(patchify(inp["video.cond_latent"][b], patch), pe_w, pe_b)
        Fv = v["future_frames"]
        H, Wd = v["latent_height"], v["latent_width"]
        xvid = inp["video.noise"][b].copy()           # future latent, starts at noise
        xact = inp["action.noise"][b].copy()          # action chunk, starts at noise
        state = inp["action.state"][b] if "action.state" in inp else np.zeros(a["state_dim"])
        state_tok = linear(state[None], W["action.state_embedding.weight"], W["action.state_embedding.bias"])
        regs = W["action.registers"]

        sig_v = flow_sigmas(steps, v["shift"])
        sig_a = flow_sigmas(steps, a["shift"])

        mode = rtc["mode"] if rtc else None
        if mode:
            Y = inp["rtc.prefix"][b]
            d = int(inp["rtc.delay"][b])
            Wrtc = rtc_prefix_weights(chunk, rtc["horizon"], d)

        allocs = []
        cond_cache = None
        full = v["condition_attention"] == "full"
        xa_last = None
        for j in range(steps):
            sv, sa = sig_v[j], sig_a[j]
            # RTC inpaint: pin x[:d] = Y[:d] before every step (time 0 for them)
            if mode == "inpaint":
                xact[:d] = Y[:d]

            # per-token timesteps (t = 1000 sigma); condition tokens t = 0
            tc = 0.0 if it.cond_time == "zero" else 1000.0 * sv
            tv = np.concatenate([np.full(self.n_cond, tc), np.full(self.n_fut, 1000.0 * sv)])
            ta = np.full(self.n_act, 1000.0 * sa)
            if it.state_reg_time == "zero":
                ta[0] = 0.0
                ta[1 + chunk:] = 0.0
            if mode == "inpaint" and it.inpaint_time0:
                ta[1:1 + d] = 0.0
            ev, e0v = time_embed(W, "video.", tv, v["freq_dim"], vdim)
            ea, e0a = time_embed(W, "action.", ta, a["freq_dim"], adim)

            x_fut_tok = linear(patchify(xvid, patch), pe_w, pe_b)
            xv = np.concatenate([x_cond_tok, x_fut_tok], 0)
            act_tok = linear(xact, W["action.action_embedding.weight"], W["action.action_embedding.bias"])
            xa = np.concatenate([state_tok, act_tok, regs], 0)

            use_cache = cond_cache if (full and not it.full_recompute_condition and j > 0) else None
            xv_o, xa_o, alloc, rec = self.forward(xv, e0v, xa, e0a, vl_kv, vl_src, ckv, use_cache)
            if j == 0:
                cond_cache = rec
            allocs.append(alloc)
            xa_last = xa_o

            # heads: video head on future tokens, action head on chunk tokens
            vhat_v = unpatchify(self.head("video.", xv_o[self.n_cond:], ev[self.n_cond:]), C, Fv, H, Wd, patch)
            vhat_a = self.head("action.", xa_o[1:1 + chunk], ea[1:1 + chunk])

            if mode == "guided":
                sg = sa if it.guided_sigma == "current" else sig_a[j + 1]
                x0_hat = xact - sg * vhat_a
                err = Wrtc[:, None] * (Y - x0_hat)
                vhat_a = vhat_a - rtc_guidance_weight(sg, rtc["beta"]) * err

            # Euler steps, each stream with its own schedule
            xvid = xvid + (sig_v[j + 1] - sv) * vhat_v
            xact = xact + (sig_a[j + 1] - sa) * vhat_a

        if mode == "inpaint" or (mode == "guided" and it.guided_overwrite_prefix):
            xact[:d] = Y[:d]

        if it.phase_from == "extra":
            # alternative: one more forward at the final sigma (0)
            tv = np.concatenate([np.zeros(self.n_cond), np.full(self.n_fut, 1000.0 * sig_v[-1])])
            ta = np.full(self.n_act, 1000.0 * sig_a[-1])
            _, e0v = time_embed(W, "video.", tv, v["freq_dim"], vdim)
            _, e0a = time_embed(W, "action.", ta, a["freq_dim"], adim)
            xv = np.concatenate([x_cond_tok, linear(patchify(xvid, patch), pe_w, pe_b)], 0)
            xa = np.concatenate([state_tok, linear(xact, W["action.action_embedding.weight"],
                                                  W["action.action_embedding.bias"]), regs], 0)
            _, xa_last, _, _ = self.forward(xv, e0v, xa, e0a, vl_kv, vl_src, ckv)

        ph = self.phase(xa_last) if a.get("phase_head_dim", 0) else 0.0
        return xact, xvid, ph, np.stack(allocs)

    def run(self, inp: dict, steps: int, rtc: Optional[dict] = None):
        B = inp["vl.hidden"].shape[0]
        outs = [self.run_sample(inp, b, steps, rtc) for b in range(B)]
        return {
            "action": np.stack([o[0] for o in outs]),
            "video.future_latent": np.stack([o[1] for o in outs]),
            "phase": np.array([o[2] for o in outs]),
            "attention.allocation": np.stack([o[3] for o in outs]),
        }


# --------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------

def rel_l2(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    n = np.linalg.norm(b.ravel())
    return float(np.linalg.norm((a - b).ravel()) / (n if n > 0 else 1.0))


def load_case(case):
    W, meta = read_safetensors(os.path.join(case, "model.safetensors"))
    cfg = json.loads(meta["ewam.config"])
    inp, _ = read_safetensors(os.path.join(case, "inputs.safetensors"))
    exp_path = os.path.join(case, "expected.safetensors")
    exp = read_safetensors(exp_path)[0] if os.path.exists(exp_path) else None
    return W, cfg, inp, exp


def fill_noise(cfg, inp, seed):
    """Draw video/action noise from the seed when the inputs do not carry them."""
    if "video.noise" in inp and "action.noise" in inp:
        return
    v, a = cfg["video"], cfg["action"]
    B = inp["vl.hidden"].shape[0]
    vs = (v["latent_channels"], v["future_frames"], v["latent_height"], v["latent_width"])
    as_ = (a["chunk"], a["action_dim"])
    zv, za = seeded_noise(seed, B, vs, as_)
    inp.setdefault("video.noise", zv.astype(np.float64))
    inp.setdefault("action.noise", za.astype(np.float64))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", required=True)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--rtc", choices=["inpaint", "guided"])
    ap.add_argument("--rtc-horizon", type=int, default=5)
    ap.add_argument("--rtc-beta", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--explore", action="store_true", help="also evaluate rejected interpretations")
    ap.add_argument("--save", help="write our outputs to this safetensors file")
    args = ap.parse_args(argv)

    W, cfg, inp, exp = load_case(args.case)
    fill_noise(cfg, inp, args.seed)
    rtc = {"mode": args.rtc, "horizon": args.rtc_horizon, "beta": args.rtc_beta} if args.rtc else None

    def evaluate(interp):
        out = EwamRef(W, cfg, interp).run(inp, args.steps, rtc)
        errs = {k: rel_l2(out[k], exp[k]) for k in sorted(exp)} if exp is not None else {}
        return out, errs

    out, errs = evaluate(Interp())
    if args.save:
        write_safetensors(args.save, out, {"steps": str(args.steps)})
    if exp is None:
        print("no expected.safetensors; outputs computed" + (f", saved to {args.save}" if args.save else ""))
        return 0
    for k, e in errs.items():
        # The fixtures are float64 results stored as f32, so the raw f64 error floor
        # is the f32 rounding of `expected` (~3e-8).  We also count elements whose
        # f32 rounding is bit-identical to the stored value.
        same = int((out[k].astype(np.float32) == exp[k].astype(np.float32)).sum())
        print(f"{k:24s} rel L2 = {e:.3e}   f32-identical elements {same}/{exp[k].size}")
    if args.explore:
        print("rejected interpretations (one switch flipped at a time):")
        for field in dataclasses.fields(Interp):
            for alt in EXPLORE_ALTERNATIVES.get(field.name, []):
                _, e2 = evaluate(dataclasses.replace(Interp(), **{field.name: alt}))
                worst = max(e2.values())
                tag = "no effect on this case" if worst < 1e-6 else "REJECTED by this case"
                name = f"{field.name}={alt}"
                print(f"  {name:32s} worst rel L2 = {worst:.3e}  ({tag}: "
                      + ", ".join(f"{k} {v:.1e}" for k, v in e2.items()) + ")")
    ok = all(e < 1e-4 for e in errs.values())
    print("PASS" if ok else "FAIL", "(threshold 1e-4)")
    return 0 if ok else 1


EXPLORE_ALTERNATIVES = {
    "full_recompute_condition": [False],
    "alloc_queries": ["chunk", "state_chunk"],
    "phase_tokens": ["chunk"],
    "phase_from": ["extra"],
    "guided_sigma": ["next"],
    "guided_overwrite_prefix": [True],
    "inpaint_time0": [False],
    "cross_on_condition": [False],
    "cross_prenorm": ["none"],
    "image_split": ["not_mask"],
    "cond_time": ["step"],
    "state_reg_time": ["zero"],
    "vl_pad_queries": [True],
    "future_frame_index": ["zero"],
    "text_gelu": ["erf"],
}

if __name__ == "__main__":
    sys.exit(main())
