"""`import ewam` against the engine's own command line and server.

Run by `tools/python-tests.sh` (CI: `.ci/run`) after `cargo test --release`
built `target/release/ewam`; `EWAM_BIN` names another binary. The fixtures
are the repository's `tests/fixtures` (no torch anywhere).
"""

from __future__ import annotations

import gc
import json
import os
import re
import struct
import subprocess
import sys
import threading
import weakref
from pathlib import Path

import numpy as np
import pytest

import ewam

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures"
EWAM_BIN = Path(os.environ.get("EWAM_BIN", ROOT / "target" / "release" / "ewam"))
TINY = FIXTURES / "tiny-isolated" / "model.safetensors"

_DTYPES = {"F32": np.float32, "I32": np.int32, "U8": np.uint8}


def read_safetensors(path: Path) -> dict:
    """The arrays of a safetensors file (F32, I32, U8), copied."""
    raw = path.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    data = raw[8 + n :]
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(data[a:b], dtype=_DTYPES[t["dtype"]]).reshape(t["shape"]).copy()
    return out


def cli(*args: str) -> subprocess.CompletedProcess:
    assert EWAM_BIN.is_file(), f"{EWAM_BIN} missing: run `cargo build --release` (or set EWAM_BIN)"
    return subprocess.run([str(EWAM_BIN), *args], capture_output=True, text=True, timeout=600)


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def tiny_obs(n: int = 9, seed: int = 0) -> dict:
    """A random observation of the tiny model (precomputed VL stream)."""
    rng = np.random.default_rng(seed)
    return {
        "vl/hidden": rng.standard_normal((2, n, 40)).astype(np.float32),
        "video/cond_latent": rng.standard_normal((4, 1, 4, 6)).astype(np.float32),
        "action/state": rng.standard_normal(8).astype(np.float32),
        "seed": seed,
    }


@pytest.fixture(scope="module")
def policy() -> ewam.Policy:
    return ewam.Policy(str(TINY), steps=3, vl_tokens=16, max_batch=4, batch_window_ms=20.0)


def test_adapter_info_names_the_adapter():
    info = ewam.adapter_info()
    assert info["name"] and info["backend"] in ("vulkan", "metal", "dx12")
    assert info["precision"] in ("f32", "f16")
    assert isinstance(info["cooperative_matrices"], list)


CASES = [
    ("tiny-isolated", [], {}),
    ("tiny-full", ["--intervene", "future@0-1"], {"intervene": ["future@0-1"]}),
    ("tiny-cross", [], {}),
    ("tiny-bidirectional", [], {}),
    ("tiny-subtask", [], {}),
    (
        "tiny-rtc-guided",
        ["--rtc", "guided", "--rtc-horizon", "5", "--rtc-beta", "5"],
        {"rtc": "guided", "rtc_horizon": 5, "rtc_beta": 5.0},
    ),
]


@pytest.mark.parametrize("case,flags,kwargs", CASES, ids=[c[0] for c in CASES])
def test_infer_equals_the_cli_bit_for_bit(tmp_path, case, flags, kwargs):
    model = FIXTURES / case / "model.safetensors"
    inputs = FIXTURES / case / "inputs.safetensors"
    out = tmp_path / "out.safetensors"
    args = ["infer", "--weights", str(model), "--inputs", str(inputs), "--out", str(out)]
    r = cli(*args, "--steps", "5", "--attention-allocation", *flags)
    assert r.returncode == 0, r.stderr
    want = read_safetensors(out)
    got = ewam.infer(str(model), read_safetensors(inputs), steps=5, attention_allocation=True, **kwargs)
    assert sorted(got) == sorted(want)
    for name in want:
        assert same_bits(got[name], want[name]), name
        assert got[name].flags.writeable
        got[name][...] = 0  # numpy's own memory, writable


def test_infer_takes_any_layout_and_converts_dtypes():
    inputs = read_safetensors(FIXTURES / "tiny-isolated" / "inputs.safetensors")
    base = ewam.infer(str(TINY), inputs, steps=2)
    odd = dict(inputs)
    odd["vl.hidden"] = np.asfortranarray(inputs["vl.hidden"])  # not C-contiguous
    odd["video.cond_latent"] = inputs["video.cond_latent"].astype(np.float64)
    odd["vl.lengths"] = inputs["vl.lengths"].astype(np.int64)
    wide = np.zeros(inputs["action.noise"].shape[:-1] + (32,), np.float32)
    wide[..., ::2] = inputs["action.noise"]
    odd["action.noise"] = wide[..., ::2]  # a strided view
    got = ewam.infer(str(TINY), odd, steps=2)
    for name in base:
        assert same_bits(got[name], base[name]), name
    with pytest.raises(ewam.EwamError, match="vl.hidden.*<c8"):
        ewam.infer(str(TINY), {**inputs, "vl.hidden": inputs["vl.hidden"].astype(np.complex64)})


def start_server(*args: str):
    proc = subprocess.Popen(
        [str(EWAM_BIN), "serve", "--host", "127.0.0.1", "--port", "0", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    for line in proc.stderr:
        m = re.search(r"listening on ws://([\d.]+):(\d+)", line)
        if m:
            threading.Thread(target=lambda: proc.stderr.read(), daemon=True).start()
            return proc, m.group(1), int(m.group(2))
    proc.kill()
    raise AssertionError("ewam serve did not start")


def test_policy_replies_what_ewam_serve_replies(policy):
    client = pytest.importorskip("openpi_client.websocket_client_policy")
    proc, host, port = start_server(
        "--weights", str(TINY), "--steps", "3", "--vl-tokens", "16", "--max-batch", "4", "--batch-window-ms", "20"
    )
    try:
        remote = client.WebsocketClientPolicy(host=host, port=port)
        meta = remote.get_server_metadata()
        mine = policy.metadata
        for key in ("model", "action_shape", "steps", "vl_tokens", "observation", "adapter", "max_batch"):
            assert mine[key] == meta[key], key
        for i, n in enumerate([9, 16, 3]):
            obs = tiny_obs(n, seed=10 + i)
            if i == 2:
                obs["attention_allocation"] = True
            a, b = policy.infer(obs), remote.infer(obs)
            assert same_bits(a["actions"], b["actions"]), i
            assert a["phase"] == b["phase"]
            assert set(a) == set(b)
            assert set(a["server_timing"]) == set(b["server_timing"])
            if i == 2:
                assert same_bits(a["attention/allocation_queries"], b["attention/allocation_queries"])
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def test_openpi_action_chunk_broker_steps_through_the_chunk(policy):
    broker_mod = pytest.importorskip("openpi_client.action_chunk_broker")
    from openpi_client.base_policy import BasePolicy

    assert isinstance(policy, BasePolicy)
    obs = tiny_obs(7, seed=3)
    chunk = policy.infer(obs)["actions"]
    broker = broker_mod.ActionChunkBroker(policy, action_horizon=4)
    for t in range(10):
        step = broker.infer(obs)["actions"]
        assert same_bits(step, chunk[t % 4]), t
    broker.reset()
    assert same_bits(broker.infer(obs)["actions"], chunk[0])


def test_infer_batch_is_one_call_with_every_reply(policy):
    obs = [tiny_obs(n, seed=20 + n) for n in (4, 9, 16)]
    alone = [policy.infer(o) for o in obs]
    before = policy.counts()
    batch = policy.infer_batch(obs)
    after = policy.counts()
    assert after[0] - before[0] == 3 and after[1] - before[1] == 1, (before, after)
    for a, b in zip(alone, batch):
        assert same_bits(a["actions"], b["actions"])
        assert b["server_timing"]["batch_size"] == 3


def test_threads_get_their_own_answers(policy):
    obs = [tiny_obs(5 + i, seed=100 + i) for i in range(8)]
    want = [policy.infer(o)["actions"] for o in obs]
    got = [None] * len(obs)
    errors = []

    def run(i):
        try:
            for _ in range(3):
                a = policy.infer(obs[i])["actions"]
                assert same_bits(a, want[i]), i
            got[i] = a
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(obs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert all(g is not None for g in got)


def test_errors_are_named_ewam_errors(policy):
    assert issubclass(ewam.EwamError, ValueError)
    obs = tiny_obs()
    cases = [
        ({**obs, "vl/hiden": obs["vl/hidden"]}, "vl/hiden"),
        ({**obs, "vl/hidden": obs["vl/hidden"][:, :, :8]}, "vl/hidden"),
        ({k: v for k, v in obs.items() if k != "video/cond_latent"}, "video/cond_latent"),
        ({**obs, "seed": -1}, "seed"),
        ({**obs, "attention_allocation": 2}, "attention_allocation"),
        ({**obs, "prompt": object()}, "prompt"),
    ]
    for bad, needle in cases:
        with pytest.raises(ewam.EwamError, match=re.escape(needle)):
            policy.infer(bad)
    with pytest.raises(ewam.EwamError, match="No such file"):
        ewam.Policy("/no/such/policy.safetensors")
    with pytest.raises(ewam.EwamError, match="weights"):
        ewam.Policy()
    with pytest.raises(ewam.EwamError, match="precision|f64"):
        ewam.infer(str(TINY), {}, precision="f64")
    with pytest.raises(ewam.EwamError, match="--steps"):
        ewam.infer(str(TINY), read_safetensors(FIXTURES / "tiny-isolated" / "inputs.safetensors"), steps=0)
    # The policy still answers after every refusal.
    assert policy.infer(obs)["actions"].shape == (16, 16)


def test_no_reference_leaks_over_1000_calls():
    p = ewam.Policy(str(TINY), steps=1, vl_tokens=16, max_batch=1, seed=5)
    assert p.metadata["default_seed"] == 5
    obs = tiny_obs(9, seed=5)
    # An observation without `seed` gets the policy's.
    unseeded = {k: v for k, v in obs.items() if k != "seed"}
    assert same_bits(p.infer(unseeded)["actions"], p.infer(obs)["actions"])
    arrays = [v for v in obs.values() if isinstance(v, np.ndarray)]
    p.infer(obs)
    gc.collect()
    refs = [sys.getrefcount(a) for a in arrays]
    objects = len(gc.get_objects())
    first = p.infer(obs)["actions"]
    for _ in range(1000):
        reply = p.infer(obs)
    gc.collect()
    assert [sys.getrefcount(a) for a in arrays] == refs
    assert len(gc.get_objects()) - objects < 100
    assert same_bits(reply["actions"], first)
    # The outputs are numpy's own: freed with the reply, no view into the engine.
    assert reply["actions"].flags.owndata and reply["actions"].base is None
    freed = weakref.ref(reply["actions"])
    del reply
    gc.collect()
    assert freed() is None


def test_probe_tables_follow_the_call():
    inputs = read_safetensors(FIXTURES / "tiny-bidirectional" / "inputs.safetensors")
    model = str(FIXTURES / "tiny-bidirectional" / "model.safetensors")
    p = ewam.probe(model, inputs, steps=5, intervene=["future@1-2"])
    out = ewam.infer(model, inputs, steps=5, attention_allocation=True)
    assert same_bits(p["allocation"], out["attention.allocation"])
    assert same_bits(p["queries"]["vl"]["allocation"], out["attention.allocation_queries"][:, :, :, 3])
    assert p["keys"].shape == (2, 5) and p["stage_allocation"].shape == (len(p["stage_names"]), 8)
    np.testing.assert_allclose(p["blocks"], p["allocation"].astype(np.float64).mean(axis=(0, 1)), rtol=1e-12)
    hidden = p["intervened"]["allocation"][:, :, 1:, 3]
    assert np.all(hidden == 0.0) and np.all(np.isnan(p["intervened"]["enrichment"][:, :, 1:, 3]))


@pytest.fixture(scope="module")
def front_dirs(tmp_path_factory):
    """A random tiny Qwen3-VL checkpoint and Wan2.2 VAE, and a camera image."""
    d = tmp_path_factory.mktemp("front")
    r = cli("init-weights", "--preset", "tiny", "--seed", "2", "--vl-out", str(d / "vl"), "--vae-out", str(d / "vae"))
    assert r.returncode == 0, r.stderr
    from PIL import Image

    image = np.random.default_rng(4).integers(0, 256, size=(64, 96, 3), dtype=np.uint8)
    Image.fromarray(image).save(d / "camera.png")
    return d, image


def test_front_end_parts_equal_their_commands(tmp_path, front_dirs):
    d, image = front_dirs
    out = tmp_path / "vl.safetensors"
    r = cli("vl", "--vl", str(d / "vl"), "--image", str(d / "camera.png"), "--prompt", "stack the cups", "--out", str(out))
    assert r.returncode == 0, r.stderr
    want = read_safetensors(out)
    got = ewam.vl(str(d / "vl"), [np.asfortranarray(image)], "stack the cups")
    assert sorted(got) == sorted(want)
    for name in want:
        assert same_bits(got[name], want[name]), name

    out = tmp_path / "latent.safetensors"
    r = cli("vae", "encode", "--vae", str(d / "vae"), "--image", str(d / "camera.png"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    latent = read_safetensors(out)["video.cond_latent"]
    got = ewam.vae_encode(str(d / "vae"), image)["video.cond_latent"]
    assert same_bits(got, latent)

    frames = tmp_path / "frames.safetensors"
    r = cli("vae", "decode", "--vae", str(d / "vae"), "--latent", str(out), "--out", str(tmp_path / "png"), "--arrays", str(frames))
    assert r.returncode == 0, r.stderr
    want = read_safetensors(frames)["video.frames"][0]
    assert same_bits(ewam.vae_decode(str(d / "vae"), latent[0]), want)

    with pytest.raises(ewam.EwamError, match=r"images\[0\].*uint8 \[H, W, 3\]"):
        ewam.vl(str(d / "vl"), [image.astype(np.float32)], "x")
    with pytest.raises(ewam.EwamError, match="z_dim"):
        ewam.vae_decode(str(d / "vae"), np.zeros((3, 1, 2, 2), np.float32))


def test_tune_measures_or_reads_every_shape_class(tmp_path, monkeypatch):
    monkeypatch.setenv("EWAM_TUNE_CACHE", str(tmp_path / "tune.json"))
    first = ewam.tune(str(TINY), batch=[1], vl_tokens=9)
    assert first["report"] and first["cached"] >= first["measured"] > 0
    again = ewam.tune(str(TINY), batch=[1], vl_tokens=9)
    assert again["measured"] == 0 and again["cached"] == first["cached"]
    with pytest.raises(ewam.EwamError, match="batch"):
        ewam.tune(str(TINY), batch=[0])


def test_probe_captures_and_injects_kv_as_arrays(tmp_path):
    inputs = read_safetensors(FIXTURES / "tiny-isolated" / "inputs.safetensors")
    p = ewam.probe(str(TINY), inputs, steps=3, capture="future@0-1")
    kv = p["captured"]
    assert kv["source"] == "future" and kv["kv"].shape[:2] == (2, 3)
    # The CLI's capture file holds the same K/V.
    r = cli("probe", "--weights", str(TINY), "--inputs", str(FIXTURES / "tiny-isolated" / "inputs.safetensors"),
            "--steps", "3", "--capture", "future@0-1", "--out", str(tmp_path / "probe"))
    assert r.returncode == 0, r.stderr
    assert same_bits(kv["kv"], read_safetensors(tmp_path / "probe" / "kv-future-0-1.safetensors")["kv"])
    # Own K/V injected: the same actions; another observation's: different ones.
    own = ewam.probe(str(TINY), inputs, steps=3, inject=kv)
    assert same_bits(own["injected"]["action"], p["action"])
    other = {**inputs, "video.cond_latent": inputs["video.cond_latent"][::-1].copy()}
    foreign = ewam.probe(str(TINY), other, steps=3, capture="future@0-1")["captured"]
    swapped = ewam.probe(str(TINY), inputs, steps=3, inject=foreign)
    assert not same_bits(swapped["injected"]["action"], p["action"])
    with pytest.raises(ewam.EwamError, match="inject"):
        ewam.probe(str(TINY), inputs, steps=3, inject={"source": "future"})


@pytest.mark.parametrize("dtype,mask", [("bf16", "bidirectional"), ("f16", "asymmetric")])
def test_an_unseen_random_policy_equals_the_cli(tmp_path, dtype, mask):
    w, i, o = tmp_path / "w.safetensors", tmp_path / "i.safetensors", tmp_path / "o.safetensors"
    r = cli("init-weights", "--preset", "tiny", "--seed", "9", "--dtype", dtype, "--attention-mask", mask, "--out", str(w))
    assert r.returncode == 0, r.stderr
    r = cli("init-inputs", "--weights", str(w), "--batch", "3", "--vl-tokens", "11", "--seed", "4", "--out", str(i))
    assert r.returncode == 0, r.stderr
    r = cli("infer", "--weights", str(w), "--inputs", str(i), "--out", str(o), "--steps", "3", "--seed", "7",
            "--attention-allocation", "--intervene", "vl@1")
    assert r.returncode == 0, r.stderr
    want = read_safetensors(o)
    got = ewam.infer(str(w), read_safetensors(i), steps=3, seed=7, attention_allocation=True, intervene=["vl@1"])
    for name in want:
        assert same_bits(got[name], want[name]), name


def test_policy_takes_any_layout(policy):
    obs = tiny_obs(12, seed=31)
    want = policy.infer(obs)["actions"]
    odd = dict(obs)
    odd["vl/hidden"] = np.asfortranarray(obs["vl/hidden"])
    wide = np.zeros((4, 1, 4, 12), np.float32)
    wide[..., ::2] = obs["video/cond_latent"]
    odd["video/cond_latent"] = wide[..., ::2]
    odd["action/state"] = obs["action/state"][::-1][::-1]  # a view
    odd["seed"] = np.int64(obs["seed"])
    assert same_bits(policy.infer(odd)["actions"], want)
    # The server's dtype rules hold in process too: float64 is named, not cast.
    with pytest.raises(ewam.EwamError, match="action/state.*float64"):
        policy.infer({**obs, "action/state": obs["action/state"].astype(np.float64)})


def test_a_bundle_policy_takes_pixels_and_a_prompt(tmp_path):
    bundle = tmp_path / "bundle"
    r = cli("init-weights", "--preset", "tiny", "--seed", "3", "--bundle-out", str(bundle))
    assert r.returncode == 0, r.stderr
    p = ewam.Policy(bundle=str(bundle), steps=2, max_batch=2)
    assert p.metadata["front_end"]["models"] == ["qwen3-vl", "wan2.2-vae"]
    h, w = p.metadata["front_end"]["cond_latent"]["canvas"]
    image = np.random.default_rng(8).integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    obs = {"observation/image": image, "prompt": "put the block in the bowl", "observation/state": np.zeros(8, np.float32)}
    a, b = p.infer(obs), p.infer(dict(obs))
    assert a["actions"].shape == (16, 16) and np.isfinite(a["actions"]).all()
    assert same_bits(a["actions"], b["actions"])
    with pytest.raises(ewam.EwamError, match="prompt"):
        p.infer({**obs, "prompt": 3})
    with pytest.raises(ewam.EwamError, match="bundle"):
        ewam.Policy(str(TINY), bundle=str(bundle))


def test_a_post_trained_policy_replies_its_subtask(tmp_path):
    """The subtask decoder (SPEC 12) through `Policy`: `subtask_tokens` as
    `ewam serve` replies them; with a bundle's tokenizer, the text too."""
    model = FIXTURES / "tiny-subtask" / "model.safetensors"
    want = read_safetensors(FIXTURES / "tiny-subtask" / "expected.safetensors")
    inputs = read_safetensors(FIXTURES / "tiny-subtask" / "inputs.safetensors")
    p = ewam.Policy(str(model), steps=5, max_batch=1, vl_tokens=16)
    n = int(inputs["vl.lengths"][0]) if "vl.lengths" in inputs else inputs["vl.hidden"].shape[2]
    obs = {
        "vl/hidden": inputs["vl.hidden"][0][:, :n],
        "vl/image_mask": inputs["vl.image_mask"][0][:n],
        "video/cond_latent": inputs["video.cond_latent"][0],
        "action/state": inputs["action.state"][0],
        "action/noise": inputs["action.noise"][0],
        "video/noise": inputs["video.noise"][0],
    }
    r = p.infer(obs)
    length = int(want["subtask.length"][0])
    assert r["subtask_tokens"].dtype == np.int32
    assert r["subtask_tokens"].tolist() == want["subtask.tokens"][0][:length].tolist()
    assert "subtask" not in r  # no tokenizer without a bundle or vl=
    bundle = tmp_path / "bundle"
    c = cli("init-weights", "--preset", "tiny", "--seed", "4", "--subtask", "--bundle-out", str(bundle))
    assert c.returncode == 0, c.stderr
    b = ewam.Policy(bundle=str(bundle), steps=2, max_batch=1)
    h, w = b.metadata["front_end"]["cond_latent"]["canvas"]
    image = np.random.default_rng(9).integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    rb = b.infer({"observation/image": image, "prompt": "stack the cups"})
    assert isinstance(rb["subtask"], str) and rb["subtask_tokens"].ndim == 1


def test_vl_generates_transformers_ids(tmp_path):
    """`ewam.vl(..., generate=16)` on the transformers generation fixture
    (tests/fixtures/qwen3vl/generate-b: untied head, two images): the ids of
    `generate(do_sample=False, max_new_tokens=16)`."""
    d = FIXTURES / "qwen3vl" / "generate-b"
    want = read_safetensors(d / "generated.safetensors")["vl.generated"]
    prompt = (d / "prompt.txt").read_text()
    images = sorted(d.glob("image*.png"))
    args = ["--precision", "f32", "vl", "--vl", str(d), "--prompt", prompt, "--generate", "16"]
    for i in images:
        args += ["--image", str(i)]
    out = tmp_path / "vl.safetensors"
    r = cli(*args, "--out", str(out))
    assert r.returncode == 0, r.stderr
    cli_arrays = read_safetensors(out)
    assert same_bits(cli_arrays["vl.generated"], want)
    from PIL import Image

    pixels = [np.asarray(Image.open(i).convert("RGB")) for i in images]
    got = ewam.vl(str(d), pixels, prompt, generate=16, precision="f32")
    assert same_bits(got["vl.generated"], want)
    assert same_bits(got["vl.hidden"], cli_arrays["vl.hidden"])
    with pytest.raises(ewam.EwamError, match="generate"):
        ewam.vl(str(d), pixels, prompt, generate=0)
