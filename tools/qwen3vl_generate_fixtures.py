#!/usr/bin/env python3
"""qwen3vl_generate_fixtures.py -- greedy generation fixtures of Qwen3-VL from transformers.

The hidden-state fixtures' random checkpoints (`tests/fixtures/qwen3vl/{a,b}`, written
by `tools/qwen3vl_fixtures.py`; run that first when regenerating everything) continue
any prompt with one token repeated, which would not tell a wrong position from a right
one. So for each of them this writes `tests/fixtures/qwen3vl/generate-<name>/`: the same
checkpoint with the language model's projection matrices scaled by 3 (`save_pretrained`,
sharded and untied like its source for `b`), the same tokenizer, preprocessor, images and
prompt, a `generation_config.json` with the end ids the engine stops before
(`eos_token_id`: `<|im_end|>` and `<|endoftext|>`), and transformers'
`generate(do_sample=False, max_new_tokens=16)` of the prompt in `generated.safetensors`:

- `vl.generated [1, n] i32`: the new ids (without the prompt; without the end token,
  which stops generation before it is counted, SPEC section 12),
- `vl.first_logits [1, vocab] f32`: the logits of the first generated position.

It checks that the continuation is not one token repeated and prints the smallest
top-1/top-2 logit margin over the generated positions.

Usage (from the repository root; torch, transformers 5.27, tokenizers, pillow):

    /work/venv-torch/bin/python tools/qwen3vl_generate_fixtures.py

CI never runs this script: the engine's tests read the committed files only.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from tokenizers import Tokenizer
from transformers import Qwen2VLImageProcessor, Qwen3VLForConditionalGeneration

from qwen3vl_fixtures import prompt_text  # SPEC 11's template, one copy

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "tests" / "fixtures" / "qwen3vl"
NEW_TOKENS = 16
SCALE = 3.0
SHARD = {"a": None, "b": "300KB"}


def build(src: Path) -> None:
    d = FIXTURES / f"generate-{src.name}"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    for f in ["tokenizer.json", "preprocessor_config.json", "prompt.txt", *[p.name for p in src.glob("image*.png")]]:
        shutil.copyfile(src / f, d / f)
    tok = Tokenizer.from_file(str(d / "tokenizer.json"))
    eos = [tok.token_to_id("<|im_end|>"), tok.token_to_id("<|endoftext|>")]
    assert all(e is not None for e in eos), eos

    model = Qwen3VLForConditionalGeneration.from_pretrained(src, dtype=torch.float32).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "language_model.layers" in name and name.endswith("proj.weight"):
                p.mul_(SCALE)
    model.generation_config.eos_token_id = eos
    shard = SHARD[src.name]
    model.save_pretrained(d, **({"max_shard_size": shard} if shard else {}))
    cfg = json.loads((d / "generation_config.json").read_text())
    assert cfg["eos_token_id"] == eos, cfg

    model = Qwen3VLForConditionalGeneration.from_pretrained(d, dtype=torch.float32).eval()
    proc = Qwen2VLImageProcessor.from_pretrained(d)
    images = [Image.open(p).convert("RGB") for p in sorted(d.glob("image*.png"))]
    m = model.config.vision_config.spatial_merge_size
    if images:
        feats = proc(images=images, return_tensors="pt")
        pv, thw = feats["pixel_values"].to(torch.float32), feats["image_grid_thw"]
        image_tokens = [int(g.prod()) // (m * m) for g in thw]
    else:
        pv, thw, image_tokens = None, None, []
    enc = tok.encode(prompt_text((d / "prompt.txt").read_text(), image_tokens), add_special_tokens=False)
    ids = torch.tensor([enc.ids], dtype=torch.long)
    image_mask = ids == model.config.image_token_id
    kwargs = dict(input_ids=ids, attention_mask=torch.ones_like(ids), mm_token_type_ids=image_mask.long())
    if pv is not None:
        kwargs.update(pixel_values=pv, image_grid_thw=thw)
    with torch.no_grad():
        out = model.generate(
            **kwargs,
            do_sample=False,
            max_new_tokens=NEW_TOKENS,
            eos_token_id=eos,
            pad_token_id=eos[0],
            output_logits=True,
            return_dict_in_generate=True,
        )
    new = out.sequences[0, ids.shape[1]:].tolist()
    if new and new[-1] in eos:
        new = new[:-1]
    assert len(set(new)) > 2, f"{d.name}: the continuation repeats itself: {new}"
    first = out.logits[0][0:1].to(torch.float32)
    margin = min(float(t[0] - t[1]) for t in (torch.topk(l[0], 2).values for l in out.logits[: len(new) + 1]))
    save_file(
        {
            "vl.generated": torch.tensor([new], dtype=torch.int32),
            "vl.first_logits": first.contiguous(),
        },
        d / "generated.safetensors",
    )
    print(f"{d.name}: {len(new)} new ids {new}; smallest margin {margin:.4f}; eos {eos}")


def main() -> None:
    for name in SHARD:
        build(FIXTURES / name)


if __name__ == "__main__":
    main()
