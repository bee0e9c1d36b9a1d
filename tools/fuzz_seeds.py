#!/usr/bin/env python3
"""Write the `observation` fuzz target's seed corpus (fuzz/corpus/observation/):
a few valid observations for the `tiny` config, encoded by openpi-client's own
msgpack_numpy exactly as a robot sends them. Run with the set-up script's venv:
    .venv-openpi/bin/python tools/fuzz_seeds.py
"""
import os
import sys

import numpy as np
from openpi_client import msgpack_numpy

OUT = os.path.join(os.path.dirname(__file__), "..", "fuzz", "corpus", "observation")


def observation(rng, n, cross=False, rtc=False, f16=False, extras=True):
    dt = np.float16 if f16 else np.float32
    obs = {
        "vl/hidden": rng.standard_normal((2, n, 40)).astype(dt),
        "video/cond_latent": rng.standard_normal((4, 1, 4, 6)).astype(np.float32),
    }
    if extras:
        obs["vl/image_mask"] = (np.arange(n) < n // 2).astype(np.bool_ if f16 else np.uint8)
        obs["vl/lengths"] = np.int64(n - 1)
        obs["action/state"] = rng.standard_normal(8).astype(np.float32)
        obs["action/noise"] = rng.standard_normal((16, 16)).astype(np.float32)
        obs["video/noise"] = rng.standard_normal((4, 2, 4, 6)).astype(np.float32)
        obs["seed"] = np.int64(7)
    if cross:
        obs["text/context"] = rng.standard_normal((5, 24)).astype(np.float32)
    if rtc:
        obs["rtc/prefix"] = rng.standard_normal((16, 16)).astype(np.float32)
        obs["rtc/delay"] = 3
    return obs


def main():
    os.makedirs(OUT, exist_ok=True)
    rng = np.random.default_rng(0)
    seeds = {
        "minimal": observation(rng, 3, extras=False),
        "full": observation(rng, 9),
        "f16-bool-mask": observation(rng, 4, f16=True),
        "cross": observation(rng, 5, cross=True, extras=False),
        "rtc": observation(rng, 6, rtc=True, extras=False),
    }
    for name, obs in seeds.items():
        with open(os.path.join(OUT, name), "wb") as f:
            f.write(msgpack_numpy.packb(obs))
    print(f"wrote {len(seeds)} seeds to {os.path.normpath(OUT)}", file=sys.stderr)


if __name__ == "__main__":
    main()
