//! The serve tests' and the load benchmark's side of `ewam serve`: the
//! server process, a minimal openpi-protocol WebSocket client, observations
//! built from seeded data, and their expected replies from `Engine::run`
//! (batch 1, unpadded) on the same arrays.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ewam::files::arrays::{Array, Arrays};
use ewam::kernels::rng::SplitMix64;
use ewam::models::ewam::io::Inputs;
use ewam::models::ewam::Config;
use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

/// A running `ewam serve` process (SIGTERM on drop).
pub struct ServerProcess {
    pub child: Child,
    pub addr: SocketAddr,
    pub stderr: Arc<Mutex<String>>,
}

impl ServerProcess {
    /// Start `ewam serve --weights WEIGHTS --port 0 ARGS` and wait until it listens.
    pub fn start(exe: &str, weights: &Path, args: &[&str]) -> ServerProcess {
        Self::start_from(exe, ("--weights", weights), args)
    }

    /// Start `ewam serve --bundle DIR --port 0 ARGS` and wait until it listens.
    pub fn start_bundle(exe: &str, bundle: &Path, args: &[&str]) -> ServerProcess {
        Self::start_from(exe, ("--bundle", bundle), args)
    }

    /// Start `ewam serve FLAG PATH --port 0 ARGS` (the model's source: a
    /// weights file or a bundle) and wait until it listens.
    fn start_from(exe: &str, (flag, path): (&str, &Path), args: &[&str]) -> ServerProcess {
        // Through the Mesa 26 runner when this test runs under it.
        let mut child = super::command(exe)
            .arg("serve")
            .arg(flag)
            .arg(path)
            .args(["--host", "127.0.0.1", "--port", "0"])
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn ewam serve");
        let stderr = Arc::new(Mutex::new(String::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let pipe = child.stderr.take().unwrap();
        let log = stderr.clone();
        std::thread::spawn(move || {
            let mut tx = Some(tx);
            for line in BufReader::new(pipe).lines() {
                let Ok(line) = line else { break };
                if let Some(rest) = line.split("listening on ws://").nth(1) {
                    let addr: SocketAddr = rest.split_whitespace().next().unwrap().parse().unwrap();
                    if let Some(tx) = tx.take() {
                        let _ = tx.send(addr);
                    }
                }
                let mut l = log.lock().unwrap();
                l.push_str(&line);
                l.push('\n');
            }
        });
        let addr = match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(a) => a,
            Err(_) => {
                let _ = child.kill();
                panic!(
                    "ewam serve did not start listening:\n{}",
                    stderr.lock().unwrap()
                );
            }
        };
        ServerProcess {
            child,
            addr,
            stderr,
        }
    }

    /// SIGTERM; wait for the exit status (and the stderr it printed).
    pub fn terminate(&mut self) -> (std::process::ExitStatus, String) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(50)); // let the reader finish
                return (st, self.stderr.lock().unwrap().clone());
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!(
                    "ewam serve ignored SIGTERM:\n{}",
                    self.stderr.lock().unwrap()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn log(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// One decoded reply.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub actions: Vec<f32>,
    pub shape: Vec<usize>,
    pub phase: f32,
    pub infer_ms: f64,
    pub gpu_ms: f64,
    pub queue_ms: f64,
    pub batch_size: usize,
    /// `attention/allocation` and `attention/allocation_queries` (data, shape)
    /// when the observation asked for them.
    pub allocation: Option<(Vec<f32>, Vec<usize>)>,
    pub allocation_queries: Option<(Vec<f32>, Vec<usize>)>,
    /// `subtask_tokens` (int32) and `subtask` (text) of post-trained models.
    pub subtask_tokens: Option<Vec<i32>>,
    pub subtask: Option<String>,
}

/// What a rejected request got: the text frame and the close code.
#[derive(Debug, Clone, PartialEq)]
pub struct Rejected {
    pub text: String,
    pub close_code: Option<u16>,
}

fn get<'a>(m: &'a Value, key: &[u8]) -> Option<&'a Value> {
    let Value::Map(entries) = m else { return None };
    entries
        .iter()
        .find(|(k, _)| match k {
            Value::String(s) => s.as_bytes() == key,
            Value::Binary(b) => b == key,
            _ => false,
        })
        .map(|(_, v)| v)
}

fn num(v: &Value) -> f64 {
    match v {
        Value::F32(x) => *x as f64,
        Value::F64(x) => *x,
        Value::Integer(i) => i.as_f64().unwrap(),
        other => panic!("not a number: {other:?}"),
    }
}

/// A float32 msgpack-numpy array: its values and shape (binary keys checked).
fn read_f32_nd(a: &Value) -> (Vec<f32>, Vec<usize>) {
    let Value::Map(entries) = a else {
        panic!("not an array map: {a:?}")
    };
    for (k, _) in entries {
        assert!(
            matches!(k, Value::Binary(_)),
            "msgpack-numpy keys must be binary: {k:?}"
        );
    }
    assert_eq!(get(a, b"__ndarray__"), Some(&Value::Boolean(true)));
    assert_eq!(get(a, b"dtype").and_then(|d| d.as_str()), Some("<f4"));
    let shape: Vec<usize> = get(a, b"shape")
        .and_then(|s| s.as_array())
        .unwrap()
        .iter()
        .map(|d| d.as_u64().unwrap() as usize)
        .collect();
    let data = get(a, b"data").and_then(|d| d.as_slice()).unwrap();
    let values = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    (values, shape)
}

/// Decode a reply exactly as msgpack_numpy.unpackb would see it (binary
/// array keys checked).
pub fn decode_reply(bytes: &[u8]) -> Reply {
    let v = rmpv::decode::read_value(&mut &bytes[..]).expect("reply is msgpack");
    let allocation = get(&v, b"attention/allocation").map(read_f32_nd);
    let allocation_queries = get(&v, b"attention/allocation_queries").map(read_f32_nd);
    let (actions, shape) = read_f32_nd(get(&v, b"actions").expect("actions"));
    let t = get(&v, b"server_timing").expect("server_timing");
    Reply {
        actions,
        shape,
        phase: match get(&v, b"phase") {
            Some(Value::F32(p)) => *p,
            other => panic!("phase: {other:?}"),
        },
        infer_ms: num(get(t, b"infer_ms").unwrap()),
        gpu_ms: num(get(t, b"gpu_ms").unwrap()),
        queue_ms: num(get(t, b"queue_ms").unwrap()),
        batch_size: get(t, b"batch_size").unwrap().as_u64().unwrap() as usize,
        allocation,
        allocation_queries,
        subtask_tokens: get(&v, b"subtask_tokens").map(|a| {
            assert_eq!(get(a, b"dtype").and_then(|d| d.as_str()), Some("<i4"));
            let data = get(a, b"data").and_then(|d| d.as_slice()).unwrap();
            data.chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        }),
        subtask: get(&v, b"subtask").map(|s| s.as_str().unwrap().to_string()),
    }
}

/// A minimal client of the openpi protocol.
pub struct Client {
    pub ws: WebSocketStream<TcpStream>,
    pub metadata: Value,
}

impl Client {
    pub async fn connect(addr: SocketAddr) -> Client {
        let stream = TcpStream::connect(addr).await.expect("connect");
        stream.set_nodelay(true).unwrap();
        let (mut ws, _) = tokio_tungstenite::client_async(format!("ws://{addr}/"), stream)
            .await
            .expect("websocket handshake");
        let metadata = match ws.next().await {
            Some(Ok(Message::Binary(b))) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
            other => panic!("expected the metadata message, got {other:?}"),
        };
        Client { ws, metadata }
    }

    /// Send one message; the reply, or the rejection (text + close code).
    pub async fn send(&mut self, msg: Message) -> Result<Reply, Rejected> {
        self.ws.send(msg).await.expect("send");
        self.receive().await
    }

    pub async fn infer(&mut self, bytes: Vec<u8>) -> Result<Reply, Rejected> {
        self.send(Message::Binary(bytes.into())).await
    }

    pub async fn receive(&mut self) -> Result<Reply, Rejected> {
        loop {
            match self.ws.next().await {
                Some(Ok(Message::Binary(b))) => return Ok(decode_reply(&b)),
                Some(Ok(Message::Text(t))) => {
                    let close_code = loop {
                        match self.ws.next().await {
                            Some(Ok(Message::Close(f))) => break f.map(|f| u16::from(f.code)),
                            Some(Ok(_)) => continue,
                            _ => break None,
                        }
                    };
                    return Err(Rejected {
                        text: t.to_string(),
                        close_code,
                    });
                }
                Some(Ok(Message::Close(f))) => {
                    return Err(Rejected {
                        text: String::new(),
                        close_code: f.map(|f| u16::from(f.code)),
                    })
                }
                Some(Ok(_)) => continue,
                other => panic!("connection ended without a reply: {other:?}"),
            }
        }
    }
}

/// An observation, with a choice of wire dtypes.
#[derive(Debug, Clone)]
pub struct Obs {
    /// VL rows n of `vl/hidden [S, n, D]`.
    pub n: usize,
    pub hidden: Vec<f32>,
    pub length: Option<usize>,
    pub mask: Option<Vec<u8>>,
    pub cond: Vec<f32>,
    pub state: Option<Vec<f32>>,
    pub video_noise: Option<Vec<f32>>,
    pub action_noise: Option<Vec<f32>>,
    pub seed: Option<u64>,
    /// `text/context [Lt, text_dim]` (cross-attention models).
    pub text: Option<(usize, Vec<f32>)>,
    /// `rtc/prefix [chunk, action_dim]` and `rtc/delay`.
    pub rtc: Option<(Vec<f32>, usize)>,
    /// Send `vl/hidden` as float16 (its values are then f16-rounded).
    pub hidden_f16: bool,
    /// Send `vl/lengths` as a 0-d int64 array instead of a plain integer.
    pub length_as_array: bool,
    /// Send `vl/image_mask` as bool instead of uint8.
    pub mask_bool: bool,
}

impl Obs {
    /// A seeded observation with `n` VL rows; `variant` picks which optional
    /// inputs are present and which dtypes carry them.
    pub fn random(cfg: &Config, n: usize, seed: u64, variant: usize) -> Obs {
        let mut rng = SplitMix64::new(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xA5A5);
        let s = cfg.vl.source_layers;
        let mut hidden = rng.normals(s * n * cfg.vl.dim);
        let hidden_f16 = variant % 4 == 1;
        if hidden_f16 {
            for x in &mut hidden {
                *x = half::f16::from_f32(*x).to_f32();
            }
        }
        let length = (variant % 3 != 0).then(|| 1 + (seed as usize % n));
        let mask = (variant % 2 == 0).then(|| (0..n).map(|t| u8::from(t % 3 == 0)).collect());
        let cond = rng.normals(cfg.cond_latent_len());
        let state = (variant % 3 != 2).then(|| rng.normals(cfg.action.state_dim));
        let video_noise = (variant % 5 == 3).then(|| rng.normals(cfg.future_latent_len()));
        let action_noise = (variant % 5 == 4).then(|| rng.normals(cfg.chunk_len()));
        Obs {
            n,
            hidden,
            length,
            mask,
            cond,
            state,
            video_noise,
            action_noise,
            seed: (variant % 7 != 6).then_some(seed),
            text: None,
            rtc: None,
            hidden_f16,
            length_as_array: variant % 4 == 2,
            mask_bool: variant % 4 == 3,
        }
    }

    /// The msgpack message, as `openpi_client.msgpack_numpy.Packer` packs it.
    pub fn to_msg(&self, cfg: &Config) -> Vec<u8> {
        encode(&self.fields(cfg))
    }

    /// The observation map's entries.
    pub fn fields(&self, cfg: &Config) -> Vec<(String, Value)> {
        let v = &cfg.video;
        let a = &cfg.action;
        let (c, h, w) = (v.latent_channels, v.latent_height, v.latent_width);
        let mut out = vec![];
        let hidden = if self.hidden_f16 {
            let bytes: Vec<u8> = self
                .hidden
                .iter()
                .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
                .collect();
            ndarray("<f2", &[cfg.vl.source_layers, self.n, cfg.vl.dim], bytes)
        } else {
            f32_nd(&[cfg.vl.source_layers, self.n, cfg.vl.dim], &self.hidden)
        };
        out.push(("vl/hidden".to_string(), hidden));
        if let Some(l) = self.length {
            let val = if self.length_as_array {
                ndarray("<i8", &[], (l as i64).to_le_bytes().to_vec())
            } else {
                Value::from(l as u64)
            };
            out.push(("vl/lengths".into(), val));
        }
        if let Some(m) = &self.mask {
            let dt = if self.mask_bool { "|b1" } else { "|u1" };
            out.push(("vl/image_mask".into(), ndarray(dt, &[self.n], m.clone())));
        }
        out.push((
            "video/cond_latent".into(),
            f32_nd(&[c, v.cond_frames, h, w], &self.cond),
        ));
        if let Some(x) = &self.state {
            out.push(("action/state".into(), f32_nd(&[a.state_dim], x)));
        }
        if let Some(x) = &self.video_noise {
            out.push(("video/noise".into(), f32_nd(&[c, v.future_frames, h, w], x)));
        }
        if let Some(x) = &self.action_noise {
            out.push(("action/noise".into(), f32_nd(&[a.chunk, a.action_dim], x)));
        }
        if let Some((lt, t)) = &self.text {
            out.push(("text/context".into(), f32_nd(&[*lt, v.text_dim], t)));
        }
        if let Some((p, d)) = &self.rtc {
            out.push(("rtc/prefix".into(), f32_nd(&[a.chunk, a.action_dim], p)));
            out.push(("rtc/delay".into(), Value::from(*d as u64)));
        }
        if let Some(sd) = self.seed {
            // As numpy packs np.int64(seed): a `__npgeneric__` map.
            out.push((
                "seed".into(),
                Value::Map(vec![
                    (
                        Value::Binary(b"__npgeneric__".to_vec()),
                        Value::Boolean(true),
                    ),
                    (Value::Binary(b"data".to_vec()), Value::from(sd)),
                    (Value::Binary(b"dtype".to_vec()), Value::from("<i8")),
                ]),
            ));
        }
        out
    }

    /// The same observation as the arrays of a batch-1 inputs file (no
    /// padding), as `ewam infer` would read it.
    pub fn to_arrays(&self, cfg: &Config) -> Arrays {
        let v = &cfg.video;
        let a = &cfg.action;
        let (c, h, w) = (v.latent_channels, v.latent_height, v.latent_width);
        let mut out = Arrays::new();
        out.insert(
            "vl.hidden".into(),
            Array::f32(
                &[1, cfg.vl.source_layers, self.n, cfg.vl.dim],
                self.hidden.clone(),
            ),
        );
        if let Some(l) = self.length {
            out.insert("vl.lengths".into(), Array::i32(&[1], vec![l as i32]));
        }
        if let Some(m) = &self.mask {
            out.insert("vl.image_mask".into(), Array::u8(&[1, self.n], m.clone()));
        }
        out.insert(
            "video.cond_latent".into(),
            Array::f32(&[1, c, v.cond_frames, h, w], self.cond.clone()),
        );
        if let Some(x) = &self.state {
            out.insert(
                "action.state".into(),
                Array::f32(&[1, a.state_dim], x.clone()),
            );
        }
        if let Some(x) = &self.video_noise {
            out.insert(
                "video.noise".into(),
                Array::f32(&[1, c, v.future_frames, h, w], x.clone()),
            );
        }
        if let Some(x) = &self.action_noise {
            out.insert(
                "action.noise".into(),
                Array::f32(&[1, a.chunk, a.action_dim], x.clone()),
            );
        }
        if let Some((lt, t)) = &self.text {
            out.insert(
                "text.context".into(),
                Array::f32(&[1, *lt, v.text_dim], t.clone()),
            );
        }
        if let Some((p, d)) = &self.rtc {
            out.insert(
                "rtc.prefix".into(),
                Array::f32(&[1, a.chunk, a.action_dim], p.clone()),
            );
            out.insert("rtc.delay".into(), Array::i32(&[1], vec![*d as i32]));
        }
        out
    }

    /// The resolved batch-1 inputs (`ewam infer --seed S` on `to_arrays`).
    pub fn to_inputs(&self, cfg: &Config) -> Inputs {
        Inputs::from_arrays(cfg, &self.to_arrays(cfg), self.seed.unwrap_or(0), "test").unwrap()
    }

    /// The observation as the Python drivers' JSON (`tools/openpi_client_check.py`
    /// `build`): each field `{"dtype", "shape", "hex"}` (an array),
    /// `{"npgeneric", "value"}` (a NumPy scalar) or `{"int"}`.
    pub fn to_json(&self, cfg: &Config) -> serde_json::Value {
        let fields = self.fields(cfg);
        let map = fields.iter().map(|(k, v)| (k.clone(), json_spec(v)));
        serde_json::Value::Object(map.collect())
    }
}

/// A msgpack field value as the Python drivers' JSON spec.
pub fn json_spec(v: &Value) -> serde_json::Value {
    let field = |key: &[u8]| get(v, key).unwrap_or_else(|| panic!("no field {key:?} in {v:?}"));
    match v {
        Value::Integer(i) => serde_json::json!({"int": i.as_i64().unwrap()}),
        Value::Map(_) if get(v, b"__ndarray__").is_some() => {
            let hex: String = field(b"data")
                .as_slice()
                .unwrap()
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect();
            let shape: Vec<u64> = field(b"shape")
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap())
                .collect();
            serde_json::json!({"dtype": field(b"dtype").as_str().unwrap(), "shape": shape, "hex": hex})
        }
        Value::Map(_) if get(v, b"__npgeneric__").is_some() => serde_json::json!({
            "npgeneric": field(b"dtype").as_str().unwrap(),
            "value": field(b"data").as_u64().unwrap(),
        }),
        other => panic!("no JSON spec for {other:?}"),
    }
}

pub fn ndarray(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

pub fn f32_nd(shape: &[usize], v: &[f32]) -> Value {
    ndarray(
        "<f4",
        shape,
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

pub fn encode(fields: &[(String, Value)]) -> Vec<u8> {
    let m = Value::Map(
        fields
            .iter()
            .map(|(k, v)| (Value::from(k.as_str()), v.clone()))
            .collect(),
    );
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &m).unwrap();
    out
}

/// A uint8 array in msgpack-numpy encoding (`|u1`), e.g. an image `[H, W, 3]`.
pub fn u8_nd(shape: &[usize], data: Vec<u8>) -> Value {
    ndarray("|u1", shape, data)
}

/// A NumPy int64 scalar as msgpack-numpy packs `np.int64(v)`.
pub fn np_int64(v: u64) -> Value {
    Value::Map(vec![
        (
            Value::Binary(b"__npgeneric__".to_vec()),
            Value::Boolean(true),
        ),
        (Value::Binary(b"data".to_vec()), Value::from(v)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<i8")),
    ])
}

/// The tokio runtime of the serve tests' clients (two workers).
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// The bit patterns of `v`, for exact comparisons that name the index.
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The metadata entry `key` (a string key of the map `m`).
pub fn meta<'a>(m: &'a Value, key: &str) -> &'a Value {
    let Value::Map(e) = m else {
        panic!("metadata is not a map: {m:?}")
    };
    e.iter()
        .find(|(k, _)| k.as_str() == Some(key))
        .map(|(_, v)| v)
        .unwrap_or_else(|| panic!("metadata has no `{key}`: {m:?}"))
}

/// `EXE infer --steps STEPS --seed SEED --weights W --inputs I --out O`,
/// with `arrays` written to `I = DIR/NAME-inputs.safetensors` and
/// `O = DIR/NAME-out.safetensors`; the command (to add flags to) and `O`.
pub fn infer_command(
    exe: &str,
    weights: &Path,
    arrays: &Arrays,
    steps: usize,
    seed: u64,
    dir: &Path,
    name: &str,
) -> (Command, PathBuf) {
    let inputs = dir.join(format!("{name}-inputs.safetensors"));
    let out = dir.join(format!("{name}-out.safetensors"));
    ewam::files::arrays::write_arrays(&inputs, arrays, &Default::default()).unwrap();
    let mut cmd = Command::new(exe);
    cmd.args(["infer", "--steps", &steps.to_string()])
        .args(["--seed", &seed.to_string()])
        .arg("--weights")
        .arg(weights)
        .arg("--inputs")
        .arg(&inputs)
        .arg("--out")
        .arg(&out);
    (cmd, out)
}

/// Run an [`infer_command`] (asserting success, its stderr the message)
/// and read its outputs.
pub fn run_infer((mut cmd, out): (Command, PathBuf)) -> Arrays {
    super::cli::run_ok(&mut cmd);
    ewam::files::arrays::read_arrays(&out).unwrap()
}

/// `(action, phase[0])` of `ewam infer`'s outputs.
pub fn action_phase(a: &Arrays) -> (Vec<f32>, f32) {
    (
        a["action"].as_f32().unwrap().to_vec(),
        a["phase"].as_f32().unwrap()[0],
    )
}

/// The Python of `.venv-openpi` when it imports `openpi_client`, else
/// `None` after a skip (see [`super::skip`]) saying to run
/// `tools/setup.sh`.
pub fn openpi_python() -> Option<PathBuf> {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-openpi/bin/python");
    let usable = python.exists()
        && Command::new(&python)
            .args(["-c", "import openpi_client.websocket_client_policy"])
            .status()
            .is_ok_and(|s| s.success());
    if !usable {
        super::skip(&format!(
            "{} cannot import openpi_client (run tools/setup.sh)",
            python.display()
        ));
        return None;
    }
    Some(python)
}

/// Run `tools/openpi_client_check.py` with `python` against `server` on
/// the cases `{"good": [obs..], "bad": [{"obs", "expect"}..]}` (written to
/// `DIR/cases.json`); its JSON answer (metadata and one reply per case).
pub fn openpi_client_check(
    python: &Path,
    server: &ServerProcess,
    cases: &serde_json::Value,
    dir: &Path,
) -> serde_json::Value {
    let path = dir.join("cases.json");
    std::fs::write(&path, serde_json::to_vec(cases).unwrap()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/openpi_client_check.py");
    let out = Command::new(python)
        .arg(&script)
        .arg(server.addr.ip().to_string())
        .arg(server.addr.port().to_string())
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "openpi client script failed:\n{}\nserver:\n{}",
        String::from_utf8_lossy(&out.stderr),
        server.log()
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The little-endian f32 values of a hex string (the script's
/// `actions_hex`).
pub fn hex_f32s(hex: &str) -> Vec<f32> {
    let bytes: Vec<u8> = (0..hex.len() / 2)
        .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap())
        .collect();
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// Concurrent clients, each sending its list of messages in order.
pub fn concurrently(addr: SocketAddr, msgs: Vec<Vec<Vec<u8>>>) -> Vec<Vec<Reply>> {
    runtime().block_on(async {
        let tasks: Vec<_> = msgs
            .into_iter()
            .map(|list| {
                tokio::spawn(async move {
                    let mut c = Client::connect(addr).await;
                    let mut out = Vec::new();
                    for m in list {
                        out.push(c.infer(m).await.expect("reply"));
                    }
                    out
                })
            })
            .collect();
        let mut all = Vec::new();
        for t in tasks {
            all.push(t.await.unwrap());
        }
        all
    })
}

/// An observation's fields: `(key, value)` in the order they are sent.
pub type Fields = Vec<(String, Value)>;

/// A camera image `[H, W, 3]` of a pixel observation: rows top to bottom,
/// RGB interleaved.
#[derive(Debug, Clone)]
pub struct Image {
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

impl Image {
    /// Seeded pixels (SplitMix64 of `seed` as given).
    pub fn random(height: usize, width: usize, seed: u64) -> Image {
        let mut rng = SplitMix64::new(seed);
        let data = (0..height * width * 3)
            .map(|_| (rng.next_u64() >> 56) as u8)
            .collect();
        Image {
            height,
            width,
            data,
        }
    }

    /// One image per `(height, width)` of `sizes`, image `i` seeded with
    /// `(seed * 10 + i) ^ salt` (each test binary its own salt).
    pub fn list(sizes: &[(usize, usize)], seed: u64, salt: u64) -> Vec<Image> {
        sizes
            .iter()
            .enumerate()
            .map(|(i, &(h, w))| Image::random(h, w, (seed * 10 + i as u64) ^ salt))
            .collect()
    }

    /// The msgpack-numpy `uint8` array.
    pub fn value(&self) -> Value {
        u8_nd(&[self.height, self.width, 3], self.data.clone())
    }

    /// Written losslessly (as PNG), for the command-line reference.
    pub fn save_png(&self, path: &Path) {
        let img =
            image::RgbImage::from_raw(self.width as u32, self.height as u32, self.data.clone())
                .unwrap();
        img.save(path).unwrap();
    }
}

/// The pixel fields of an observation: `observation/image` (then
/// `observation/wrist_image`) of `images`, and `prompt`.
pub fn pixel_fields(images: &[Image], prompt: &str) -> Fields {
    let mut out: Fields = vec![];
    for (key, img) in ["observation/image", "observation/wrist_image"]
        .iter()
        .zip(images)
    {
        out.push((key.to_string(), img.value()));
    }
    out.push(("prompt".into(), Value::from(prompt)));
    out
}

/// `fields` with `key` set to `value` (replaced where present, else added),
/// encoded.
pub fn encode_with(mut fields: Fields, key: &str, value: Value) -> Vec<u8> {
    match fields.iter_mut().find(|(k, _)| k == key) {
        Some(e) => e.1 = value,
        None => fields.push((key.into(), value)),
    }
    encode(&fields)
}

/// The bad images both pixel servers name alike: `(case, message, what the
/// error frame must contain)`, each message from `set(key, value)` (a good
/// observation with `key` set to `value`).
pub fn bad_image_cases(
    set: impl Fn(&str, Value) -> Vec<u8>,
) -> Vec<(&'static str, Vec<u8>, &'static str)> {
    let huge = 4097 * 4096;
    vec![
        (
            "float32 image",
            set("observation/image", f32_nd(&[8, 8, 3], &[0.5; 192])),
            "`observation/image`: dtype <f4 (float32), expected a uint8 array",
        ),
        (
            "four channels",
            set("observation/image", u8_nd(&[8, 8, 4], vec![0; 256])),
            "`observation/image`: shape [8, 8, 4] has 4 channels, expected 3",
        ),
        (
            "rank 2",
            set("observation/image", u8_nd(&[8, 8], vec![0; 64])),
            "`observation/image`: shape is [8, 8], expected [H, W, 3]",
        ),
        (
            "empty",
            set("observation/image", u8_nd(&[0, 0, 3], vec![])),
            "`observation/image`: shape [0, 0, 3] is empty",
        ),
        (
            "too large",
            set(
                "observation/image",
                u8_nd(&[4097, 4096, 3], vec![0; huge * 3]),
            ),
            "`observation/image`: size 4096 x 4097 pixels is over the limit MAX_IMAGE_PIXELS",
        ),
        (
            "bad wrist image",
            set("observation/wrist_image", u8_nd(&[8, 8, 1], vec![0; 64])),
            "`observation/wrist_image`: shape [8, 8, 1] has 1 channels",
        ),
    ]
}

/// Each `(case, message, want)` on a connection of its own: an error frame
/// containing `want`, then close 1011.
pub async fn expect_named_errors(
    addr: SocketAddr,
    cases: impl IntoIterator<Item = (&'static str, Vec<u8>, &'static str)>,
) {
    for (name, msg, want) in cases {
        let mut c = Client::connect(addr).await;
        match c.send(Message::Binary(msg.into())).await {
            Ok(r) => panic!("{name}: got a reply {r:?}"),
            Err(Rejected { text, close_code }) => {
                eprintln!("{name}: {text}");
                assert!(
                    text.contains(want),
                    "{name}: `{text}` does not contain `{want}`"
                );
                assert_eq!(close_code, Some(1011), "{name}: close code ({text})");
            }
        }
    }
}

/// Observation fields as `tools/openpi_client_check.py`'s JSON: a string
/// (the prompt) as `{"str"}`, everything else as [`json_spec`].
pub fn fields_json(fields: Fields) -> serde_json::Value {
    let m = fields.into_iter().map(|(k, v)| {
        let spec = match &v {
            Value::String(t) => serde_json::json!({"str": t.as_str().unwrap()}),
            other => json_spec(other),
        };
        (k, spec)
    });
    serde_json::Value::Object(m.collect())
}

/// One reply as `tools/openpi_client_check.py` reports it: the actions, the
/// phase and the batch size (no shape, zero times).
pub fn script_reply(r: &serde_json::Value) -> Reply {
    Reply {
        actions: hex_f32s(r["actions_hex"].as_str().unwrap()),
        shape: vec![],
        phase: r["phase"].as_f64().unwrap() as f32,
        infer_ms: 0.0,
        gpu_ms: 0.0,
        queue_ms: 0.0,
        batch_size: r["server_timing"]["batch_size"].as_f64().unwrap() as usize,
        allocation: None,
        allocation_queries: None,
        subtask_tokens: None,
        subtask: None,
    }
}
