#!/usr/bin/env python3
"""qwen3vl_fixtures.py -- Qwen3-VL reference fixtures from Hugging Face transformers.

Writes `tests/fixtures/qwen3vl/<name>/` (one directory per tiny random config) and
`assets/qwen3vl-tokenizer.json`. It is deterministic (fixed seeds, a tokenizer trained
on the corpus embedded below) and rewrites those paths completely (the hand-written
`tests/fixtures/qwen3vl/README.md` is left alone).

Usage (from the repository root; torch, transformers 5.27, tokenizers, pillow):

    /work/venv-torch/bin/python tools/qwen3vl_fixtures.py

CI never runs this script: the engine's tests read the committed files only, and
neither the Rust build nor its tests need torch.

Each fixture directory is a `save_pretrained` checkpoint directory (SPEC section 11's
`vl/` part of a bundle) plus the inputs and transformers' results:

- `config.json`, `model.safetensors` (a) or shards + `model.safetensors.index.json` (b), f32
- `tokenizer.json` (a copy of `assets/qwen3vl-tokenizer.json`), `preprocessor_config.json`
- `image0.png` [, `image1.png`], `prompt.txt` (the instruction)
- `expected.safetensors`:
  `vl.hidden [1, L, N, D] f32` = `hidden_states[1..=L]` of `Qwen3VLModel` (decoder layer
  outputs before the DeepStack add, the last one final-normed), `vl.image_mask [1, N] u8`,
  `vl.tokens [1, N] i32`, `pixel_values [Np, 3*T*P*P] f32`, `image_grid_thw [n, 3] i32`,
  `position_ids [3, N] i32` (mRoPE t/h/w), `vision.embeds [n_tok, D]` (merger output),
  `vision.deepstack [n_ds, n_tok, D]` (DeepStack merger outputs), `embeds [N, D]`
  (token embeddings with the image features scattered in, = `hidden_states[0]`).
"""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
from transformers import Qwen2VLImageProcessor, Qwen3VLConfig, Qwen3VLForConditionalGeneration

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "tests" / "fixtures" / "qwen3vl"
ASSET = ROOT / "assets" / "qwen3vl-tokenizer.json"

# Qwen2's pre-tokenizer split pattern (tokenizer.json of Qwen2/2.5/3 and Qwen3-VL).
SPLIT = (
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"
    r"|\s*[\r\n]+|\s+(?!\S)|\s+"
)
SPECIALS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
]
BPE_VOCAB = 450  # 256 byte symbols + merges; the special tokens come after
VOCAB = 512  # the models' embedding rows (covers BPE_VOCAB + specials)

CORPUS = """\
Pick up the red block and place it in the bowl.
Put the blue cup on the plate next to the sink.
Open the top drawer and take out the spoon.
Close the drawer slowly.
Move the green sponge to the left side of the table.
Stack the yellow block on top of the red block.
Push the button on the microwave, then open the door.
Pour the water from the bottle into the glass.
Wipe the table with the towel.
Pick up the banana and put it in the basket.
Turn the knob to the right until it clicks.
Place the fork to the left of the plate and the knife to the right.
Grasp the handle of the mug and lift it 10 cm.
Rotate the lid counterclockwise and remove it from the jar.
Fold the cloth in half, then fold it again.
Slide the box toward the robot.
Put 2 apples and 3 oranges into the bag.
Hang the towel on the hook near the window.
Throw the paper into the trash can.
Press the switch to turn off the light.
Insert the plug into the socket carefully.
Hand me the screwdriver, please!
Don't drop the egg; hold it gently.
Where's the marker? It's under the book.
Sort the blocks by color: red, green, blue and yellow.
Put the carrot in the pot and put the pot on the stove.
Take the lid off the pan and set it aside.
Move the robot arm up, then down, then left.
Open the fridge and put the milk on the second shelf.
Pick the pen from the cup and write on the paper.
Water the plant with the small can.
Put the shoes under the bed and the socks in the drawer.
Clean the window with the cloth and the spray bottle.
Bring the remote control to the sofa.
Stir the soup in the pot for 30 seconds.
Put the dishes in the dishwasher and close it.
"""

PROMPTS = {
    "a": "pick up the red block and place it in the bowl",
    # Capitals, digits, punctuation, a decomposed e + combining acute (NFC -> U+00E9).
    "b": "Open the top drawer, then put the 2 apples in the cafe\u0301 bag!",
}


def build_tokenizer() -> Tokenizer:
    """A byte-level BPE tokenizer in Qwen's tokenizer.json shape, trained on CORPUS."""
    tok = Tokenizer(models.BPE(unk_token=None, fuse_unk=False, byte_fallback=False))
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(SPLIT), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()  # its flags are set as Qwen's in save_tokenizer
    # Qwen's post-processor: ByteLevel offsets only, it adds no tokens.
    tok.post_processor = processors.ByteLevel(add_prefix_space=False, trim_offsets=False, use_regex=False)
    trainer = trainers.BpeTrainer(
        vocab_size=BPE_VOCAB,
        min_frequency=2,
        show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=[],
    )
    tok.train_from_iterator(CORPUS.splitlines(), trainer=trainer)

    tok.add_special_tokens([AddedToken(s, special=True, normalized=False) for s in SPECIALS])
    assert tok.get_vocab_size() <= VOCAB, tok.get_vocab_size()
    # No post-processor may add tokens.
    assert tok.encode("hi", add_special_tokens=True).ids == tok.encode("hi", add_special_tokens=False).ids
    return tok


def save_tokenizer(tok: Tokenizer, path: Path) -> Tokenizer:
    """Save with Qwen's decoder flags (the Python binding takes none) and reload."""
    doc = json.loads(tok.to_str())
    doc["decoder"] = {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": False, "use_regex": False}
    path.write_text(json.dumps(doc, indent=2, ensure_ascii=False) + "\n")
    return Tokenizer.from_file(str(path))


def smooth_image(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A smooth random RGB uint8 [H, W, 3] image: low-frequency sinusoids plus a gradient."""
    y, x = np.meshgrid(np.arange(height) / height, np.arange(width) / width, indexing="ij")
    img = np.zeros((height, width, 3))
    for c in range(3):
        acc = 0.3 * (x * rng.uniform(-1, 1) + y * rng.uniform(-1, 1))
        for _ in range(3):
            fx, fy = rng.uniform(0.5, 3.0, size=2)
            acc += rng.uniform(0.1, 0.3) * np.sin(2 * math.pi * (fx * x + fy * y) + rng.uniform(0, 2 * math.pi))
        img[..., c] = acc
    img = (img - img.min()) / (img.max() - img.min())
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


CONFIGS = {
    "a": dict(
        seed=1,
        text=dict(
            hidden_size=64,
            intermediate_size=96,
            num_hidden_layers=4,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=16,
            mrope_section=[4, 2, 2],
        ),
        vision=dict(
            depth=4,
            hidden_size=32,
            num_heads=2,
            intermediate_size=64,
            patch_size=16,
            num_position_embeddings=64,
            deepstack_visual_indexes=[1, 3],
        ),
        images=[(64, 96)],  # (height, width)
        shard=None,
        tie=True,  # as Qwen3-VL-2B: no lm_head.weight in the checkpoint
    ),
    "b": dict(
        seed=2,
        text=dict(
            hidden_size=48,
            intermediate_size=80,
            num_hidden_layers=3,
            num_attention_heads=8,
            num_key_value_heads=2,
            head_dim=8,
            mrope_section=[2, 1, 1],
        ),
        vision=dict(
            depth=5,
            hidden_size=32,
            num_heads=4,
            intermediate_size=48,
            patch_size=8,
            num_position_embeddings=36,
            deepstack_visual_indexes=[0, 2, 4],
        ),
        images=[(48, 64), (32, 32)],
        shard="300KB",
        tie=False,
    ),
}


def make_config(spec: dict, tok: Tokenizer) -> Qwen3VLConfig:
    t, v = spec["text"], spec["vision"]
    text_config = dict(
        vocab_size=VOCAB,
        hidden_size=t["hidden_size"],
        intermediate_size=t["intermediate_size"],
        num_hidden_layers=t["num_hidden_layers"],
        num_attention_heads=t["num_attention_heads"],
        num_key_value_heads=t["num_key_value_heads"],
        head_dim=t["head_dim"],
        hidden_act="silu",
        max_position_embeddings=4096,
        rms_norm_eps=1e-6,
        attention_bias=False,
        rope_parameters=dict(
            rope_type="default",
            rope_theta=5000000.0,
            mrope_section=t["mrope_section"],
            mrope_interleaved=True,
        ),
    )
    vision_config = dict(
        depth=v["depth"],
        hidden_size=v["hidden_size"],
        hidden_act="gelu_pytorch_tanh",
        intermediate_size=v["intermediate_size"],
        num_heads=v["num_heads"],
        in_channels=3,
        patch_size=v["patch_size"],
        spatial_merge_size=2,
        temporal_patch_size=2,
        out_hidden_size=t["hidden_size"],
        num_position_embeddings=v["num_position_embeddings"],
        deepstack_visual_indexes=v["deepstack_visual_indexes"],
    )
    return Qwen3VLConfig(
        text_config=text_config,
        vision_config=vision_config,
        image_token_id=tok.token_to_id("<|image_pad|>"),
        video_token_id=tok.token_to_id("<|video_pad|>"),
        vision_start_token_id=tok.token_to_id("<|vision_start|>"),
        vision_end_token_id=tok.token_to_id("<|vision_end|>"),
        tie_word_embeddings=spec["tie"],
    )


@torch.no_grad()
def randomize(model: torch.nn.Module, gen: torch.Generator) -> None:
    """Re-initialise every parameter so that every path matters.

    Norm weights 1 + 0.1 N(0,1), biases 0.05 N(0,1), embeddings 0.2 N(0,1), other
    matrices N(0, s^2) with s = 0.6 / sqrt(fan_in) clipped to [0.02, 0.2].
    """
    for name, p in sorted(model.named_parameters()):
        noise = torch.randn(p.shape, generator=gen, dtype=torch.float32)
        if "norm" in name and name.endswith("weight"):
            p.copy_(1.0 + 0.1 * noise)
        elif name.endswith("bias"):
            p.copy_(0.05 * noise)
        elif "embed_tokens" in name or "pos_embed.weight" in name:
            p.copy_(0.2 * noise)
        else:
            fan_in = p[0].numel()
            p.copy_(min(0.2, max(0.02, 0.6 / math.sqrt(fan_in))) * noise)


def prompt_text(instruction: str, image_tokens: list[int]) -> str:
    """SPEC 11's prompt template."""
    parts = ["<|im_start|>user\n"]
    for n in image_tokens:
        parts.append("<|vision_start|>" + "<|image_pad|>" * n + "<|vision_end|>")
    parts.append(instruction + "<|im_end|>\n<|im_start|>assistant\n")
    return "".join(parts)


def manual_patches(img: np.ndarray, p: int, t: int, m: int) -> np.ndarray:
    """Qwen2VLImageProcessor's patchify by hand (no resize), as a check on the processor."""
    x = (img.astype(np.float32).transpose(2, 0, 1) - np.float32(127.5)) / np.float32(127.5)
    c, h, w = x.shape
    gh, gw = h // p, w // p
    x = x.reshape(c, gh // m, m, p, gw // m, m, p).transpose(1, 4, 2, 5, 0, 3, 6)
    x = np.repeat(x[:, :, :, :, :, None], t, axis=5)
    return x.reshape(gh * gw, c * t * p * p)


def build_fixture(name: str, spec: dict, tok: Tokenizer) -> None:
    out = OUT / name
    out.mkdir(parents=True)
    torch.manual_seed(spec["seed"])
    gen = torch.Generator().manual_seed(1000 + spec["seed"])
    rng = np.random.default_rng(spec["seed"])

    cfg = make_config(spec, tok)
    model = Qwen3VLForConditionalGeneration(cfg).to(torch.float32).eval()
    randomize(model, gen)
    vc = cfg.vision_config
    p, t, m = vc.patch_size, vc.temporal_patch_size, vc.spatial_merge_size

    proc = Qwen2VLImageProcessor(
        size={"shortest_edge": (p * m) ** 2, "longest_edge": 1024 * (p * m) ** 2},
        patch_size=p,
        temporal_patch_size=t,
        merge_size=m,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
    )
    proc.save_pretrained(out)

    images = []
    for i, (h, w) in enumerate(spec["images"]):
        assert h % (p * m) == 0 and w % (p * m) == 0
        Image.fromarray(smooth_image(rng, h, w), mode="RGB").save(out / f"image{i}.png")
        images.append(Image.open(out / f"image{i}.png").convert("RGB"))
    feats = proc(images=images, return_tensors="pt")
    pv, thw = feats["pixel_values"].to(torch.float32), feats["image_grid_thw"]
    manual = np.concatenate([manual_patches(np.asarray(im), p, t, m) for im in images])
    err = np.abs(manual - pv.numpy()).max()
    assert err <= 1e-6, f"{name}: processor pixel_values differ from the unresized patchify by {err}"

    image_tokens = [int(g.prod()) // (m * m) for g in thw]
    instruction = PROMPTS[name]
    (out / "prompt.txt").write_text(instruction)
    enc = tok.encode(prompt_text(instruction, image_tokens), add_special_tokens=False)
    ids = torch.tensor([enc.ids], dtype=torch.long)
    assert enc.ids[0] == tok.token_to_id("<|im_start|>"), "something was prepended"
    image_mask = ids == cfg.image_token_id
    assert int(image_mask.sum()) == sum(image_tokens)

    mm = model.model
    out_m = mm(
        input_ids=ids,
        attention_mask=torch.ones_like(ids),
        pixel_values=pv,
        image_grid_thw=thw,
        mm_token_type_ids=image_mask.long(),
        output_hidden_states=True,
    )
    n_layers = cfg.text_config.num_hidden_layers
    hs = out_m.hidden_states
    assert len(hs) == n_layers + 1, len(hs)
    assert torch.equal(hs[-1], out_m.last_hidden_state), "last hidden state is not the normed output"
    n, d = ids.shape[1], cfg.text_config.hidden_size
    hidden = torch.stack(hs[1:], dim=1)
    assert hidden.shape == (1, n_layers, n, d), hidden.shape

    vis = mm.get_image_features(pv, thw, return_dict=True)
    vis_embeds = torch.cat(vis.pooler_output, dim=0)
    deepstack = torch.stack([torch.cat(f, dim=0) for f in vis.deepstack_features])
    assert vis_embeds.shape == (sum(image_tokens), d)
    assert deepstack.shape == (len(vc.deepstack_visual_indexes), sum(image_tokens), d)
    embeds = mm.get_input_embeddings()(ids)[0].clone()
    embeds[image_mask[0]] = vis_embeds
    assert torch.allclose(embeds, hs[0][0], atol=0, rtol=0), "embeds != hidden_states[0]"
    pos, _ = mm.get_rope_index(ids, image_mask.long(), image_grid_thw=thw, attention_mask=torch.ones_like(ids))
    for x in [hidden, vis_embeds, deepstack]:
        assert torch.isfinite(x).all() and x.abs().max() < 1e3

    model.save_pretrained(out, **({"max_shard_size": spec["shard"]} if spec["shard"] else {}))
    shutil.copyfile(ASSET, out / "tokenizer.json")
    save_file(
        {
            "vl.hidden": hidden.contiguous(),
            "vl.image_mask": image_mask.to(torch.uint8).contiguous(),
            "vl.tokens": ids.to(torch.int32).contiguous(),
            "pixel_values": pv.contiguous(),
            "image_grid_thw": thw.to(torch.int32).contiguous(),
            "position_ids": pos[:, 0, :].to(torch.int32).contiguous(),
            "vision.embeds": vis_embeds.contiguous(),
            "vision.deepstack": deepstack.contiguous(),
            "embeds": embeds.contiguous(),
        },
        out / "expected.safetensors",
    )
    stats = ", ".join(f"h{l}: std {hs[l + 1].std():.3f}" for l in range(n_layers))
    print(f"{name}: N={n}, image tokens {image_tokens}, grids {thw.tolist()}, {stats}")


def main() -> None:
    ASSET.parent.mkdir(parents=True, exist_ok=True)
    tok = save_tokenizer(build_tokenizer(), ASSET)
    OUT.mkdir(parents=True, exist_ok=True)
    for name, spec in CONFIGS.items():
        if (OUT / name).exists():
            shutil.rmtree(OUT / name)  # README.md beside the fixture dirs is kept
        build_fixture(name, spec, tok)
    print(json.dumps({"tokenizer_vocab": tok.get_vocab_size(), "specials": {s: tok.token_to_id(s) for s in SPECIALS}}))


if __name__ == "__main__":
    main()
