//! `ewam serve` end to end, as a separate process on a loopback port:
//! replies against `ewam infer` and `Engine::run` on the same inputs (bit for
//! bit), openpi's real Python client, 8 concurrent clients batched into one
//! forward pass with every reply exactly what its observation gets alone,
//! every kind of bad input closing only its own connection, and a clean
//! shutdown on SIGTERM that still answers the request in flight.
//!
//! Model: the `tiny-isolated` fixture; plans padded to 16 VL tokens.

mod common;

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use ewam::models::ewam::call::{CallOptions, Outputs};
use ewam::models::ewam::{Config, WeightFile};
use ewam::Engine;
use rmpv::Value;
use tokio_tungstenite::tungstenite::Message;

use common::files::{self, tiny_weights};
use common::serve::{
    action_phase, bits, concurrently, encode, encode_with, f32_nd, hex_f32s, infer_command,
    json_spec, meta, ndarray, openpi_client_check, openpi_python, run_infer, runtime, Client, Obs,
    Rejected, Reply, ServerProcess,
};

const VL: usize = 16;

/// An observation's entries, as `Obs::fields` gives them.
type Fields = Vec<(String, Value)>;

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_ewam")
}

fn cfg() -> Config {
    WeightFile::open(tiny_weights()).unwrap().config().clone()
}

/// The reference engine of this test binary (calls serialised).
fn engine() -> &'static Mutex<Engine> {
    static E: OnceLock<Mutex<Engine>> = OnceLock::new();
    E.get_or_init(|| {
        let file = WeightFile::open(tiny_weights()).unwrap();
        Mutex::new(Engine::new(ewam::Context::new().unwrap(), &file, false).unwrap())
    })
}

/// What this observation gets alone: batch 1, unpadded, `Engine::run`.
fn alone(obs: &Obs, steps: usize) -> Outputs {
    let call = CallOptions {
        steps,
        ..Default::default()
    };
    alone_on(engine(), obs, &call)
}

fn alone_on(engine: &Mutex<Engine>, obs: &Obs, call: &CallOptions) -> Outputs {
    let e = engine.lock().unwrap();
    let inputs = obs.to_inputs(e.config());
    e.run(&inputs, call).unwrap()
}

fn cross_weights() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-cross/model.safetensors")
}

/// The reference engine of the cross-attention fixture.
fn cross_engine() -> &'static Mutex<Engine> {
    static E: OnceLock<Mutex<Engine>> = OnceLock::new();
    E.get_or_init(|| {
        let file = WeightFile::open(cross_weights()).unwrap();
        Mutex::new(Engine::new(ewam::Context::new().unwrap(), &file, false).unwrap())
    })
}

fn assert_exact(what: &str, reply: &Reply, out: &Outputs) {
    assert_eq!(reply.shape, vec![16, 16], "{what}: actions shape");
    assert_eq!(
        bits(&reply.actions),
        bits(&out.action),
        "{what}: actions differ from the observation alone"
    );
    assert_eq!(
        reply.phase.to_bits(),
        out.phase[0].to_bits(),
        "{what}: phase"
    );
}

/// `ewam infer --steps S --seed SEED` on the observation's arrays.
fn ewam_infer(obs: &Obs, steps: usize, dir: &Path, name: &str) -> (Vec<f32>, f32) {
    let arrays = obs.to_arrays(&cfg());
    let seed = obs.seed.unwrap_or(0);
    action_phase(&run_infer(infer_command(
        exe(),
        &tiny_weights(),
        &arrays,
        steps,
        seed,
        dir,
        name,
    )))
}

/// Healthz (and 426 for plain HTTP), metadata, and a sweep of observations (VL lengths, optional
/// inputs, float16 / bool / int64 wire dtypes, seeds) against `Engine::run`
/// alone and, for some, the `ewam infer` binary; bit for bit.
#[test]
fn replies_match_ewam_infer_bit_for_bit() {
    if common::ctx().is_none() {
        return;
    }
    let steps = 3;
    let mut server = ServerProcess::start(
        exe(),
        &tiny_weights(),
        &[
            "--steps",
            "3",
            "--max-batch",
            "2",
            "--batch-window-ms",
            "0",
            "--vl-tokens",
            "16",
        ],
    );
    // GET /healthz on the same port.
    {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(server.addr).unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
            .unwrap();
        let mut resp = String::new();
        s.read_to_string(&mut resp).unwrap();
        assert!(resp.starts_with("HTTP/1.1 200"), "{resp}");
        // Plain HTTP elsewhere is told to upgrade.
        let mut s = std::net::TcpStream::connect(server.addr).unwrap();
        s.write_all(b"GET / HTTP/1.1\r\nHost: localhost\r\n\r\n")
            .unwrap();
        let mut resp = String::new();
        s.read_to_string(&mut resp).unwrap();
        assert!(resp.starts_with("HTTP/1.1 426"), "{resp}");
    }
    let cfg = cfg();
    let dir = files::scratch("serve-infer");
    let rt = runtime();
    rt.block_on(async {
        let mut c = Client::connect(server.addr).await;
        let m = &c.metadata;
        assert_eq!(
            meta(m, "action_shape"),
            &Value::Array(vec![Value::from(16), Value::from(16)])
        );
        assert_eq!(meta(m, "steps").as_u64(), Some(3));
        assert_eq!(meta(m, "vl_tokens").as_u64(), Some(VL as u64));
        assert!(meta(m, "adapter").as_str().is_some());
        assert_eq!(
            meta(meta(m, "model"), "layers").as_u64(),
            Some(cfg.layers as u64)
        );
        for (i, n) in [1usize, 16, 9, 5, 12, 16, 3, 8, 16, 2, 7, 11]
            .into_iter()
            .enumerate()
        {
            let obs = Obs::random(&cfg, n, 100 + i as u64, i);
            let reply = c.infer(obs.to_msg(&cfg)).await.unwrap();
            assert_eq!(reply.batch_size, 1);
            assert!(
                reply.infer_ms >= reply.gpu_ms && reply.gpu_ms > 0.0,
                "{reply:?}"
            );
            let what = format!("observation {i} (n {n}, variant {i})");
            assert_exact(&what, &reply, &alone(&obs, steps));
            if i % 4 == 1 || i == 6 {
                let (action, phase) = ewam_infer(&obs, steps, &dir, &format!("o{i}"));
                assert_eq!(bits(&reply.actions), bits(&action), "{what}: vs ewam infer");
                assert_eq!(
                    reply.phase.to_bits(),
                    phase.to_bits(),
                    "{what}: phase vs ewam infer"
                );
            }
        }
    });
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
    assert!(log.contains("stopped: 1 connections, 12 requests"), "{log}");
}

/// `attention_allocation: true` (or 1) adds the sample's allocation of the
/// action queries and of every query stream to the reply, bit-identical to
/// the observation's call alone with telemetry, on a bidirectional model in
/// a batch with a request that did not ask (which gets none); a value other
/// than 0/1/bool is named.
#[test]
fn the_attention_allocation_is_replied_on_request() {
    if common::ctx().is_none() {
        return;
    }
    let weights = files::fixture("tiny-bidirectional", "model");
    let mut server = ServerProcess::start(
        exe(),
        &weights,
        &[
            "--steps",
            "2",
            "--max-batch",
            "2",
            "--batch-window-ms",
            "500",
            "--vl-tokens",
            "16",
        ],
    );
    let file = WeightFile::open(&weights).unwrap();
    let cfg = file.config().clone();
    let engine = Engine::new(ewam::Context::new().unwrap(), &file, false).unwrap();
    let call = CallOptions {
        steps: 2,
        telemetry: true,
        ..Default::default()
    };
    let (asks, quiet) = (Obs::random(&cfg, 9, 41, 0), Obs::random(&cfg, 12, 42, 1));
    let rt = runtime();
    rt.block_on(async {
        let (mut a, mut b) = (
            Client::connect(server.addr).await,
            Client::connect(server.addr).await,
        );
        for flag in [Value::Boolean(true), Value::from(1)] {
            let (ra, rb) = tokio::join!(
                a.infer(encode_with(asks.fields(&cfg), "attention_allocation", flag)),
                b.infer(quiet.to_msg(&cfg)),
            );
            let (ra, rb) = (ra.unwrap(), rb.unwrap());
            let want = engine.run(&asks.to_inputs(&cfg), &call).unwrap();
            assert_eq!(bits(&ra.actions), bits(&want.action), "actions");
            let (alloc, shape) = ra.allocation.clone().expect("no attention/allocation");
            assert_eq!(shape, vec![2, cfg.layers, 5]);
            assert_eq!(bits(&alloc), bits(want.allocation.as_ref().unwrap()));
            let (q, shape) = ra
                .allocation_queries
                .clone()
                .expect("no allocation_queries");
            assert_eq!(shape, vec![2, cfg.layers, 4, 5]);
            assert_eq!(bits(&q), bits(want.allocation_queries.as_ref().unwrap()));
            // Bidirectional: the VL queries read every source.
            assert!(q.chunks(5).all(|row| row.iter().all(|&m| m > 0.0)), "{q:?}");
            assert!(rb.allocation.is_none() && rb.allocation_queries.is_none());
            eprintln!(
                "batch of {}: allocation replied to the request that asked",
                ra.batch_size
            );
        }
        let bad = encode_with(asks.fields(&cfg), "attention_allocation", Value::from(2));
        let e = a.infer(bad).await.unwrap_err();
        assert!(e.text.contains("attention_allocation"), "{e:?}");
    });
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
}

/// 8 clients, 3 to 8 requests each (so later calls are partial batches), all
/// different: every reply is bit-identical to its observation run alone, and
/// calls carried several clients.
#[test]
fn concurrent_clients_share_calls_and_get_their_own_answers() {
    if common::ctx().is_none() {
        return;
    }
    const CLIENTS: usize = 8;
    let steps = 2;
    let mut server = ServerProcess::start(
        exe(),
        &tiny_weights(),
        &[
            "--steps",
            "2",
            "--max-batch",
            "8",
            "--batch-window-ms",
            "25",
            "--vl-tokens",
            "16",
        ],
    );
    let cfg = cfg();
    let observations: Vec<Vec<Obs>> = (0..CLIENTS)
        .map(|c| {
            (0..3 + c * 5 / 7)
                .map(|r| {
                    let n = 1 + (c * 5 + r * 3) % VL;
                    Obs::random(&cfg, n, (1000 + c * 100 + r) as u64, c + r)
                })
                .collect()
        })
        .collect();
    let msgs = observations
        .iter()
        .map(|list| list.iter().map(|o| o.to_msg(&cfg)).collect())
        .collect();
    let replies = concurrently(server.addr, msgs);
    let mut sizes = vec![0usize; 9];
    for (c, list) in replies.iter().enumerate() {
        for (r, reply) in list.iter().enumerate() {
            sizes[reply.batch_size] += 1;
            let o = &observations[c][r];
            assert_exact(
                &format!("client {c} request {r} (batch {})", reply.batch_size),
                reply,
                &alone(o, steps),
            );
        }
    }
    eprintln!("replies by batch size (1..=8): {:?}", &sizes[1..]);
    assert!(
        sizes[2..].iter().sum::<usize>() > 0,
        "no call carried more than one client: {sizes:?}"
    );
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
    eprintln!("{}", log.lines().last().unwrap_or(""));
}

/// Requests that cannot share a call are grouped apart within one batch
/// window: with `--rtc guided`, observations with and without `rtc/prefix`;
/// on a cross-attention model, observations with different text-context
/// rows (their plans are built on first use). Every reply is exactly the
/// observation alone, with the matching call options.
#[test]
fn rtc_and_text_context_requests_are_grouped_and_exact() {
    if common::ctx().is_none() {
        return;
    }
    let steps = 2;
    let cfg = cfg();
    // RTC: guided with horizon 5, delays 0..=5, mixed with plain requests.
    let mut server = ServerProcess::start(
        exe(),
        &tiny_weights(),
        &[
            "--steps",
            "2",
            "--max-batch",
            "8",
            "--batch-window-ms",
            "150",
            "--vl-tokens",
            "16",
            "--rtc",
            "guided",
            "--rtc-horizon",
            "5",
            "--rtc-beta",
            "5",
        ],
    );
    let rtc = ewam::models::ewam::flow::Rtc {
        mode: ewam::models::ewam::flow::RtcMode::Guided,
        horizon: 5,
        beta: 5.0,
    };
    let obs: Vec<Vec<Obs>> = (0..6)
        .map(|c| {
            (0..2)
                .map(|r| {
                    let mut o = Obs::random(&cfg, 4 + c + r, (300 + c * 10 + r) as u64, c);
                    if (c + r) % 2 == 0 {
                        let prefix = ewam::kernels::rng::SplitMix64::new(400 + c as u64)
                            .normals(cfg.chunk_len());
                        o.rtc = Some((prefix, (c + r) % 6));
                    }
                    o
                })
                .collect()
        })
        .collect();
    let replies = concurrently(
        server.addr,
        obs.iter()
            .map(|l| l.iter().map(|o| o.to_msg(&cfg)).collect())
            .collect(),
    );
    let mut shared = 0;
    for (c, list) in replies.iter().enumerate() {
        for (r, reply) in list.iter().enumerate() {
            let o = &obs[c][r];
            let call = CallOptions {
                steps,
                rtc: o.rtc.as_ref().map(|_| rtc),
                ..Default::default()
            };
            assert_exact(
                &format!("rtc client {c} request {r}"),
                reply,
                &alone_on(engine(), o, &call),
            );
            shared += usize::from(reply.batch_size > 1);
        }
    }
    assert!(shared > 0, "no call carried several RTC or plain requests");
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");

    // Cross-attention: text rows 3 and 5 in the same windows.
    let cross_cfg = WeightFile::open(cross_weights()).unwrap().config().clone();
    let mut server = ServerProcess::start(
        exe(),
        &cross_weights(),
        &[
            "--steps",
            "2",
            "--max-batch",
            "4",
            "--batch-window-ms",
            "150",
            "--vl-tokens",
            "16",
        ],
    );
    let obs: Vec<Vec<Obs>> = (0..4)
        .map(|c| {
            (0..2)
                .map(|r| {
                    let mut o =
                        Obs::random(&cross_cfg, 3 + 2 * c + r, (500 + c * 10 + r) as u64, c + r);
                    let lt = if c % 2 == 0 { 3 } else { 5 };
                    let text = ewam::kernels::rng::SplitMix64::new(600 + c as u64)
                        .normals(lt * cross_cfg.video.text_dim);
                    o.text = Some((lt, text));
                    o
                })
                .collect()
        })
        .collect();
    let replies = concurrently(
        server.addr,
        obs.iter()
            .map(|l| l.iter().map(|o| o.to_msg(&cross_cfg)).collect())
            .collect(),
    );
    for (c, list) in replies.iter().enumerate() {
        for (r, reply) in list.iter().enumerate() {
            let call = CallOptions {
                steps,
                ..Default::default()
            };
            let want = alone_on(cross_engine(), &obs[c][r], &call);
            assert_exact(&format!("text client {c} request {r}"), reply, &want);
            assert!(reply.batch_size <= 2, "text rows 3 and 5 shared a call");
        }
    }
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
}

/// A bad observation of each kind gets a text frame naming the problem and
/// close 1011; a fresh connection then succeeds, and a bystander connection
/// open all along still works. A client that vanishes with a request in
/// flight disturbs nobody.
#[test]
fn bad_inputs_close_only_their_own_connection() {
    if common::ctx().is_none() {
        return;
    }
    let steps = 1;
    let mut server = ServerProcess::start(
        exe(),
        &tiny_weights(),
        &[
            "--steps",
            "1",
            "--max-batch",
            "2",
            "--batch-window-ms",
            "0",
            "--vl-tokens",
            "16",
        ],
    );
    let cfg = cfg();
    let good = Obs::random(&cfg, 9, 7, 0);
    let expected = alone(&good, steps);
    let with = |edit: &dyn Fn(&mut Fields)| {
        let mut f = good.fields(&cfg);
        edit(&mut f);
        Message::Binary(encode(&f).into())
    };
    let set = |key: &'static str, v: Value| {
        move |f: &mut Fields| {
            f.retain(|(k, _)| k != key);
            f.push((key.to_string(), v.clone()));
        }
    };
    let mut nan = good.cond.clone();
    nan[5] = f32::NAN;
    let mut inf_hidden = good.hidden.clone();
    inf_hidden[3] = f32::INFINITY;
    let big = Obs::random(&cfg, 16, 1, 0);
    let mut oversized = big.fields(&cfg);
    oversized.retain(|(k, _)| k != "vl/hidden");
    oversized.push((
        "vl/hidden".into(),
        f32_nd(&[2, 1000, 40], &vec![0.0; 2 * 1000 * 40]),
    ));
    let v = &cfg.video;
    let cases: Vec<(&str, Message, &str)> = vec![
        (
            "not msgpack",
            Message::Binary(vec![0xc1, 0x00].into()),
            "malformed message",
        ),
        (
            "not a map",
            Message::Binary(vec![0x2a].into()),
            "malformed message",
        ),
        ("a text frame", Message::Text("{}".into()), "text frame"),
        (
            "missing vl/hidden",
            with(&|f| f.retain(|(k, _)| k != "vl/hidden")),
            "`vl/hidden`: missing",
        ),
        (
            "misshapen cond_latent",
            with(&set(
                "video/cond_latent",
                f32_nd(
                    &[v.latent_channels, 1, v.latent_height, v.latent_width - 1],
                    &vec![0.0; 4 * 4 * 5],
                ),
            )),
            "`video/cond_latent`: shape [4, 1, 4, 5], expected [4, 1, 4, 6]",
        ),
        (
            "float64 state",
            with(&set("action/state", ndarray("<f8", &[8], vec![0; 64]))),
            "`action/state`: dtype <f8 (float64)",
        ),
        (
            "float32 mask",
            with(&set("vl/image_mask", f32_nd(&[9], &[0.0; 9]))),
            "`vl/image_mask`: dtype <f4",
        ),
        (
            "NaN in cond_latent",
            with(&set("video/cond_latent", f32_nd(&[4, 1, 4, 6], &nan))),
            "`video/cond_latent`: holds a non-finite value (NaN) at flat index 5",
        ),
        (
            "Inf in vl/hidden",
            with(&set("vl/hidden", f32_nd(&[2, 9, 40], &inf_hidden))),
            "`vl/hidden`: holds a non-finite value (inf) at flat index 3",
        ),
        (
            "oversized message",
            Message::Binary(encode(&oversized).into()),
            "oversized message",
        ),
        (
            "VL longer than the plan",
            with(&set(
                "vl/hidden",
                f32_nd(&[2, 17, 40], &vec![0.0; 2 * 17 * 40]),
            )),
            "`vl/hidden`: 17 VL tokens",
        ),
        (
            "unknown key",
            with(&set("vl/hiden", Value::from(1))),
            "`vl/hiden`: not an observation key",
        ),
        (
            "length 0",
            with(&set("vl/lengths", Value::from(0))),
            "`vl/lengths`: 0 is outside 1..=9",
        ),
        (
            "mask value 2",
            with(&set("vl/image_mask", ndarray("|u1", &[9], vec![2; 9]))),
            "`vl/image_mask`: value 2",
        ),
        (
            "data shorter than the shape",
            with(&set("action/state", ndarray("<f4", &[8], vec![0; 28]))),
            "`action/state`: `data` holds 28 bytes",
        ),
        (
            "negative seed",
            with(&set("seed", Value::from(-1))),
            "`seed`: -1 is outside",
        ),
        (
            "rtc without --rtc",
            with(&|f| {
                f.push(("rtc/prefix".into(), f32_nd(&[16, 16], &[0.0; 256])));
                f.push(("rtc/delay".into(), Value::from(2)));
            }),
            "`rtc/prefix`: this server runs without real-time chunking",
        ),
        (
            "a list instead of an array",
            with(&set(
                "action/state",
                Value::Array(vec![Value::from(1.0); 8]),
            )),
            "`action/state`: expected a NumPy array",
        ),
    ];
    let rt = runtime();
    let n_cases = cases.len();
    rt.block_on(async {
        let mut bystander = Client::connect(server.addr).await;
        assert_exact(
            "bystander",
            &bystander.infer(good.to_msg(&cfg)).await.unwrap(),
            &expected,
        );
        for (name, msg, want) in cases {
            let mut c = Client::connect(server.addr).await;
            match c.send(msg).await {
                Ok(r) => panic!("{name}: got a reply {r:?}"),
                Err(Rejected { text, close_code }) => {
                    assert!(
                        text.contains(want),
                        "{name}: `{text}` does not contain `{want}`"
                    );
                    assert_eq!(close_code, Some(1011), "{name}: close code ({text})");
                }
            }
            let mut fresh = Client::connect(server.addr).await;
            let r = fresh
                .infer(good.to_msg(&cfg))
                .await
                .unwrap_or_else(|e| panic!("after {name}: {e:?}"));
            assert_exact(&format!("after {name}"), &r, &expected);
        }
        // Clients that vanish with a request in flight.
        for _ in 0..3 {
            let mut gone = Client::connect(server.addr).await;
            use futures_util::SinkExt;
            gone.ws
                .send(Message::Binary(good.to_msg(&cfg).into()))
                .await
                .unwrap();
            drop(gone);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert_exact(
            "bystander after all",
            &bystander.infer(good.to_msg(&cfg)).await.unwrap(),
            &expected,
        );
    });
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
    assert!(log.contains(&format!("{n_cases} rejected")), "{log}");
}

/// SIGTERM while a request waits in the batch window: its reply still
/// arrives, then the connection closes with 1001 and the process exits 0.
#[test]
fn sigterm_answers_the_request_in_flight_then_exits() {
    if common::ctx().is_none() {
        return;
    }
    let mut server = ServerProcess::start(
        exe(),
        &tiny_weights(),
        &[
            "--steps",
            "1",
            "--max-batch",
            "2",
            "--batch-window-ms",
            "1500",
            "--vl-tokens",
            "16",
        ],
    );
    let cfg = cfg();
    let obs = Obs::random(&cfg, 6, 3, 1);
    let expected = alone(&obs, 1);
    let rt = runtime();
    let addr = server.addr;
    rt.block_on(async {
        let mut c = Client::connect(addr).await;
        use futures_util::SinkExt;
        c.ws.send(Message::Binary(obs.to_msg(&cfg).into()))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(400)).await;
        let term = std::thread::spawn(move || server.terminate());
        let reply = c
            .receive()
            .await
            .expect("the request in flight is answered");
        assert_exact("in flight at SIGTERM", &reply, &expected);
        match c.receive().await {
            Err(Rejected { close_code, .. }) => assert_eq!(close_code, Some(1001)),
            Ok(r) => panic!("a second reply {r:?}"),
        }
        let (status, log) = term.join().unwrap();
        assert!(status.success(), "{log}");
        assert!(log.contains("stopped: 1 connections, 1 requests"), "{log}");
    });
}

/// openpi's own Python client (`openpi-client` from PyPI, in .venv-openpi
/// made by tools/setup.sh): `WebsocketClientPolicy(host, port).infer(obs)`
/// with arrays NumPy packs itself (float32, float16, bool, uint8, int64 and
/// NumPy scalars), an error raised as an exception with close 1011, and the
/// replies bit-identical to `ewam infer`.
#[test]
fn openpi_client_end_to_end() {
    if common::ctx().is_none() {
        return;
    }
    let Some(python) = openpi_python() else {
        return;
    };
    let steps = 3;
    let mut server = ServerProcess::start(
        exe(),
        &tiny_weights(),
        &[
            "--steps",
            "3",
            "--max-batch",
            "2",
            "--batch-window-ms",
            "0",
            "--vl-tokens",
            "16",
        ],
    );
    let cfg = cfg();
    let good: Vec<Obs> = (0..4)
        .map(|i| Obs::random(&cfg, [9, 16, 4, 12][i], 50 + i as u64, i))
        .collect();
    let mut bad = good[0].clone();
    bad.cond[7] = f32::NAN;
    let to_json = |o: &Obs| -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for (k, v) in o.fields(&cfg) {
            m.insert(k, json_spec(&v));
        }
        serde_json::Value::Object(m)
    };
    let cases = serde_json::json!({
        "good": good.iter().map(to_json).collect::<Vec<_>>(),
        "bad": [{"obs": to_json(&bad), "expect": "`video/cond_latent`: holds a non-finite value"}],
    });
    let dir = files::scratch("serve-openpi");
    let res = openpi_client_check(&python, &server, &cases, &dir);
    assert_eq!(res["metadata"]["action_shape"], serde_json::json!([16, 16]));
    assert_eq!(res["metadata"]["server"], "ewam-wgpu");
    let check = |what: &str, r: &serde_json::Value, o: &Obs| {
        assert_eq!(r["shape"], serde_json::json!([16, 16]), "{what}");
        assert_eq!(r["dtype"], "<f4", "{what}");
        let actions = hex_f32s(r["actions_hex"].as_str().unwrap());
        let want = alone(o, steps);
        assert_eq!(
            bits(&actions),
            bits(&want.action),
            "{what}: actions vs Engine::run"
        );
        assert_eq!(
            r["phase"].as_f64().unwrap() as f32,
            want.phase[0],
            "{what}: phase"
        );
        for k in ["infer_ms", "gpu_ms", "queue_ms", "batch_size"] {
            assert!(
                r["server_timing"][k].is_number(),
                "{what}: server_timing.{k}"
            );
        }
        actions
    };
    let replies = res["good"].as_array().unwrap();
    assert_eq!(replies.len(), good.len());
    for (i, (r, o)) in replies.iter().zip(&good).enumerate() {
        let actions = check(&format!("good {i}"), r, o);
        if i < 2 {
            let (action, _) = ewam_infer(o, steps, &dir, &format!("py{i}"));
            assert_eq!(bits(&actions), bits(&action), "good {i}: vs ewam infer");
        }
    }
    let b = &res["bad"][0];
    assert_eq!(b["close_code"], 1011, "{b}");
    assert!(
        b["error"].as_str().unwrap().contains("video/cond_latent"),
        "{b}"
    );
    let after = res["after_bad"].as_array().unwrap();
    check("fresh connection after the error", &after[0], &good[0]);
    check("first connection after the error", &after[1], &good[3]);
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
}
