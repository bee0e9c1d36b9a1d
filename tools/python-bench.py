#!/usr/bin/env python3
"""In-process `ewam.Policy.infer` against the same call through `ewam serve`
and openpi's WebSocket client: the time a robot loop sees per call.

    .venv-python/bin/python tools/python-bench.py [WEIGHTS] [--calls N] [--steps S]

Prints min and median milliseconds of each path over N calls on one random
observation (after two warm-up calls), and the difference (the transport:
msgpack both ways, the WebSocket frames, the loopback hop). Needs the
package installed (`tools/python-tests.sh` does it) and openpi-client.
"""

import argparse
import re
import statistics
import subprocess
import threading
import time
from pathlib import Path

import numpy as np

import ewam
from openpi_client.websocket_client_policy import WebsocketClientPolicy

ROOT = Path(__file__).resolve().parents[1]


def timed(fn, calls):
    for _ in range(2):
        fn()
    ms = []
    for _ in range(calls):
        t = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t) * 1e3)
    return min(ms), statistics.median(ms)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("weights", nargs="?", default=str(ROOT / "tests/fixtures/tiny-isolated/model.safetensors"))
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--vl-tokens", type=int, default=16)
    a = ap.parse_args()
    policy = ewam.Policy(a.weights, steps=a.steps, vl_tokens=a.vl_tokens, max_batch=1, batch_window_ms=0.0)
    m = policy.metadata
    obs = {}
    rng = np.random.default_rng(0)
    for key, spec in m["observation"].items():
        if spec.get("required") and "shape" in spec:
            shape = [a.vl_tokens if d is None or d < 0 else d for d in spec["shape"]]
            obs[key] = rng.standard_normal(shape).astype(np.float32)
    proc = subprocess.Popen(
        [str(ROOT / "target/release/ewam"), "serve", "--weights", a.weights, "--port", "0", "--steps", str(a.steps),
         "--vl-tokens", str(a.vl_tokens), "--max-batch", "1", "--batch-window-ms", "0"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            hit = re.search(r"listening on ws://([\d.]+):(\d+)", line)
            if hit:
                threading.Thread(target=proc.stderr.read, daemon=True).start()
                break
        remote = WebsocketClientPolicy(host=hit.group(1), port=int(hit.group(2)))
        local = timed(lambda: policy.infer(obs), a.calls)
        ws = timed(lambda: remote.infer(obs), a.calls)
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    print(f"adapter: {m['adapter']}; {a.weights}, {a.steps} steps, {a.calls} calls")
    print(f"ewam.Policy.infer (in process)      min {local[0]:8.2f} ms  median {local[1]:8.2f} ms")
    print(f"ewam serve + WebsocketClientPolicy  min {ws[0]:8.2f} ms  median {ws[1]:8.2f} ms")
    print(f"transport                           min {ws[0] - local[0]:8.2f} ms  median {ws[1] - local[1]:8.2f} ms")


if __name__ == "__main__":
    main()
