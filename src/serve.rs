//! `ewam serve`: an openpi-compatible WebSocket policy server that batches
//! concurrent clients into one forward pass (SPEC section 10).
//!
//! Protocol (byte-compatible with openpi's `WebsocketPolicyServer` and its
//! `openpi_client.WebsocketClientPolicy`):
//! - on connect the server sends one binary msgpack map of metadata;
//! - each binary msgpack observation (see [`observation`]) gets one binary
//!   msgpack reply `{actions: [chunk, action_dim] float32, phase: float32,
//!   server_timing: {infer_ms, gpu_ms, queue_ms, batch_size}}`, arrays in
//!   msgpack-numpy's encoding (see [`wire`]);
//! - a bad message gets a text frame naming the problem, then close code
//!   1011 for that connection only (the openpi client raises it as an
//!   exception);
//! - `GET /healthz` on the same port answers 200 `OK`.
//!
//! Threads: a tokio runtime (one task per connection, one accept loop) and
//! one GPU worker thread that owns the [`Engine`] and batches (see [`batch`]).
//! Connections hand parsed requests to the worker over a channel and await a
//! one-shot reply. Shutdown (Ctrl-C / SIGTERM, or [`Server::shutdown`]):
//! stop accepting, let every connection finish the request it has in flight
//! and send its reply, close each with 1001 "going away", then stop the
//! worker.

pub mod batch;
pub mod observation;
pub mod wire;

use std::net::{SocketAddr, TcpListener as StdListener};
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::sync::Arc;
use std::task::{Context as TaskContext, Poll};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::{oneshot, watch};
use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

use self::batch::{BatchConfig, Job, Reply, Stats};
use self::observation::Limits;
use self::wire::{f32_ndarray, map, s};
use crate::flow::Rtc;
use crate::io::Inputs;
use crate::model::Config;
use crate::models::ewam::{Engine, PlanOptions, PlanShape, DEFAULT_MAX_STEPS};
use crate::{Error, Result};

/// Default VL rows every observation is padded to: the paper's longest
/// sequence (85 text + 120 image tokens) rounded up.
pub const DEFAULT_VL_TOKENS: usize = 256;
/// Default most text-context rows (cross-attention models only).
pub const DEFAULT_MAX_TEXT_LEN: usize = 512;
/// msgpack framing and key overhead allowed on top of the largest observation.
pub const MESSAGE_SLACK: usize = 64 * 1024;

/// How long shutdown waits for connections to finish their requests.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(60);
/// How long a closing connection waits for the client's close frame.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(3);
/// Time allowed for a client to send its HTTP request head.
const HEAD_TIMEOUT: Duration = Duration::from_secs(10);
const MAX_HEAD: usize = 16 * 1024;

/// Options of [`Server::start`] (the `ewam serve` flags).
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub host: String,
    /// 0 picks a free port (see [`Server::local_addr`]).
    pub port: u16,
    pub steps: usize,
    pub max_batch: usize,
    pub batch_window: Duration,
    /// Plan VL rows: every observation's VL sequence is padded to this.
    pub vl_tokens: usize,
    pub max_text_len: usize,
    /// `None`: sized for the largest valid observation.
    pub max_message_bytes: Option<usize>,
    pub rtc: Option<Rtc>,
    /// Print one line per connection opened and closed.
    pub verbose: bool,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            host: "127.0.0.1".into(),
            port: 8000,
            steps: 5,
            max_batch: 8,
            batch_window: Duration::from_millis(2),
            vl_tokens: DEFAULT_VL_TOKENS,
            max_text_len: DEFAULT_MAX_TEXT_LEN,
            max_message_bytes: None,
            rtc: None,
            verbose: false,
        }
    }
}

impl ServeOptions {
    fn limits(&self) -> Limits {
        Limits {
            vl_tokens: self.vl_tokens,
            max_text_len: self.max_text_len,
            rtc: self.rtc.is_some(),
        }
    }

    /// The message size limit in force for model `cfg`.
    pub fn message_limit(&self, cfg: &Config) -> usize {
        self.max_message_bytes.unwrap_or_else(|| {
            observation::largest_observation_bytes(cfg, &self.limits()) + MESSAGE_SLACK
        })
    }

    fn validate(&self, cfg: &Config) -> Result<()> {
        let bad = |arg: &str, m: String| Err(Error::arg("serve", arg, m));
        if self.steps == 0 {
            return bad("--steps", "must be >= 1".into());
        }
        if self.max_batch == 0 {
            return bad("--max-batch", "must be >= 1".into());
        }
        if self.vl_tokens == 0 {
            return bad("--vl-tokens", "must be >= 1".into());
        }
        if cfg.video.cross_attn && self.max_text_len == 0 {
            return bad("--max-text-len", "must be >= 1".into());
        }
        if let Some(r) = &self.rtc {
            r.validate(cfg.action.chunk)?;
        }
        Ok(())
    }
}

/// What a server did, reported when it stops.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Summary {
    pub connections: u64,
    pub requests: u64,
    pub calls: u64,
    pub cancelled: u64,
    pub rejected: u64,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} connections, {} requests in {} calls (mean batch {:.2}), {} rejected, {} dropped (client gone)",
            self.connections,
            self.requests,
            self.calls,
            if self.calls > 0 {
                self.requests as f64 / self.calls as f64
            } else {
                0.0
            },
            self.rejected,
            self.cancelled
        )
    }
}

/// State shared by the connection tasks.
struct Shared {
    cfg: Config,
    limits: Limits,
    metadata: Vec<u8>,
    message_limit: usize,
    jobs: mpsc::Sender<Job>,
    verbose: bool,
    connections: std::sync::atomic::AtomicU64,
    rejected: std::sync::atomic::AtomicU64,
}

/// A running server.
pub struct Server {
    addr: SocketAddr,
    shutdown: watch::Sender<bool>,
    thread: Option<std::thread::JoinHandle<Summary>>,
}

impl Server {
    /// Build the plans for batch sizes `1..=max_batch` (one warm-up call
    /// each), bind, and serve on background threads. With `signals`, Ctrl-C
    /// and SIGTERM start a clean shutdown.
    pub fn start(engine: Engine, opts: &ServeOptions, signals: bool) -> Result<Server> {
        let cfg = engine.config().clone();
        opts.validate(&cfg)?;
        let limits = opts.limits();
        let max_steps = opts.steps.max(DEFAULT_MAX_STEPS);
        if !cfg.video.cross_attn {
            // Text-context rows are part of a plan's shape: with cross-attention
            // they vary per request and those plans are built on first use.
            let t = Instant::now();
            for b in 1..=opts.max_batch {
                let shape = PlanShape {
                    batch: b,
                    vl_tokens: opts.vl_tokens,
                    text_len: 0,
                    max_steps,
                };
                engine.plan(shape, PlanOptions::default())?;
                let warm = Inputs::synthetic(&cfg, b, opts.vl_tokens, 0);
                let call = crate::call::CallOptions {
                    steps: opts.steps,
                    ..Default::default()
                };
                engine.run(&warm, &call)?;
            }
            eprintln!(
                "ewam serve: {} plans built and warmed up in {:.2} s",
                opts.max_batch,
                t.elapsed().as_secs_f64()
            );
        }
        let addr_text = format!("{}:{}", opts.host, opts.port);
        let listener = StdListener::bind(&addr_text).map_err(|e| {
            Error::arg(
                "serve",
                "--host/--port",
                format!("cannot listen on {addr_text}: {e}"),
            )
        })?;
        listener
            .set_nonblocking(true)
            .map_err(|e| Error::Internal(format!("listener: {e}")))?;
        let addr = listener
            .local_addr()
            .map_err(|e| Error::Internal(format!("listener address: {e}")))?;
        let message_limit = opts.message_limit(&cfg);
        let metadata = wire::encode(&metadata(&engine, opts, message_limit));

        let (tx, rx) = mpsc::channel::<Job>();
        let stats = Arc::new(Stats::default());
        let batch_cfg = BatchConfig {
            max_batch: opts.max_batch,
            window: opts.batch_window,
            steps: opts.steps,
            rtc: opts.rtc,
        };
        let worker_stats = stats.clone();
        let worker = std::thread::Builder::new()
            .name("ewam-gpu".into())
            .spawn(move || batch::worker(engine, batch_cfg, rx, worker_stats))
            .map_err(|e| Error::Internal(format!("GPU worker thread: {e}")))?;
        let shared = Arc::new(Shared {
            cfg,
            limits,
            metadata,
            message_limit,
            jobs: tx,
            verbose: opts.verbose,
            connections: Default::default(),
            rejected: Default::default(),
        });
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let signal_tx = shutdown_tx.clone();
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("ewam-serve")
            .enable_all()
            .build()
            .map_err(|e| Error::Internal(format!("tokio runtime: {e}")))?;
        let thread = std::thread::Builder::new()
            .name("ewam-serve-main".into())
            .spawn(move || {
                rt.block_on(async move {
                    if signals {
                        tokio::spawn(async move {
                            wait_for_signal().await;
                            eprintln!("ewam serve: shutting down (answering requests in flight)");
                            let _ = signal_tx.send(true);
                        });
                    }
                    accept_loop(listener, shared.clone(), shutdown_rx).await;
                    let (connections, rejected) = (
                        shared.connections.load(Ordering::Relaxed),
                        shared.rejected.load(Ordering::Relaxed),
                    );
                    drop(shared); // the last job sender: the worker finishes its queue and stops
                    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
                    Summary {
                        connections,
                        requests: stats.requests.load(Ordering::Relaxed),
                        calls: stats.calls.load(Ordering::Relaxed),
                        cancelled: stats.cancelled.load(Ordering::Relaxed),
                        rejected,
                    }
                })
            })
            .map_err(|e| Error::Internal(format!("server thread: {e}")))?;
        Ok(Server {
            addr,
            shutdown: shutdown_tx,
            thread: Some(thread),
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Start a clean shutdown and wait for it.
    pub fn shutdown(mut self) -> Summary {
        let _ = self.shutdown.send(true);
        self.join()
    }

    /// Wait until the server stops (after a signal, with `signals`).
    pub fn wait(mut self) -> Summary {
        self.join()
    }

    fn join(&mut self) -> Summary {
        self.thread
            .take()
            .map(|t| t.join().unwrap_or_default())
            .unwrap_or_default()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if self.thread.is_some() {
            let _ = self.shutdown.send(true);
            self.join();
        }
    }
}

async fn wait_for_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// The metadata map sent on connect.
fn metadata(engine: &Engine, opts: &ServeOptions, message_limit: usize) -> rmpv::Value {
    let cfg = engine.config();
    let limits = opts.limits();
    let config_json: serde_json::Value =
        serde_json::from_str(&cfg.to_json()).unwrap_or(serde_json::Value::Null);
    let obs = rmpv::Value::Map(
        observation::key_shapes(cfg, &limits)
            .into_iter()
            .map(|(k, shape, required)| {
                (
                    s(k),
                    map(vec![
                        (
                            "shape",
                            rmpv::Value::Array(shape.into_iter().map(rmpv::Value::from).collect()),
                        ),
                        ("required", rmpv::Value::Boolean(required)),
                    ]),
                )
            })
            .collect(),
    );
    let rtc = match &opts.rtc {
        None => rmpv::Value::Nil,
        Some(r) => map(vec![
            (
                "mode",
                s(match r.mode {
                    crate::flow::RtcMode::Inpaint => "inpaint",
                    crate::flow::RtcMode::Guided => "guided",
                }),
            ),
            ("horizon", rmpv::Value::from(r.horizon as u64)),
            ("beta", rmpv::Value::F64(r.beta)),
        ]),
    };
    let u = |x: usize| rmpv::Value::from(x as u64);
    map(vec![
        ("server", s("ewam-wgpu")),
        ("version", s(env!("CARGO_PKG_VERSION"))),
        ("adapter", s(&engine.ctx.describe())),
        ("model", wire::from_json(&config_json)),
        (
            "action_shape",
            rmpv::Value::Array(vec![u(cfg.action.chunk), u(cfg.action.action_dim)]),
        ),
        ("steps", u(opts.steps)),
        ("max_batch", u(opts.max_batch)),
        (
            "batch_window_ms",
            rmpv::Value::F64(opts.batch_window.as_secs_f64() * 1e3),
        ),
        ("vl_tokens", u(opts.vl_tokens)),
        ("max_message_bytes", u(message_limit)),
        ("default_seed", u(0)),
        ("rtc", rtc),
        ("observation", obs),
    ])
}

async fn accept_loop(
    listener: StdListener,
    shared: Arc<Shared>,
    mut shutdown: watch::Receiver<bool>,
) {
    let listener = match tokio::net::TcpListener::from_std(listener) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("ewam serve: listener: {e}");
            return;
        }
    };
    let mut tasks = tokio::task::JoinSet::new();
    loop {
        tokio::select! {
            r = listener.accept() => match r {
                Ok((stream, peer)) => {
                    let _ = stream.set_nodelay(true);
                    tasks.spawn(connection(stream, peer, shared.clone(), shutdown.clone()));
                }
                Err(e) => {
                    // Out of descriptors and the like: back off, keep serving.
                    eprintln!("ewam serve: accept: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
            _ = shutdown.changed() => break,
            Some(_) = tasks.join_next(), if !tasks.is_empty() => {}
        }
    }
    drop(listener);
    let drained = tokio::time::timeout(DRAIN_TIMEOUT, async {
        while tasks.join_next().await.is_some() {}
    })
    .await;
    if drained.is_err() {
        eprintln!(
            "ewam serve: {} connections still open after {} s; closing them",
            tasks.len(),
            DRAIN_TIMEOUT.as_secs()
        );
        tasks.abort_all();
        while tasks.join_next().await.is_some() {}
    }
}

/// A TCP stream whose first bytes (the HTTP head already read) are replayed.
struct Prefixed {
    head: Vec<u8>,
    pos: usize,
    inner: TcpStream,
}

impl AsyncRead for Prefixed {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut TaskContext<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        if self.pos < self.head.len() {
            let n = buf.remaining().min(self.head.len() - self.pos);
            let start = self.pos;
            buf.put_slice(&self.head[start..start + n]);
            self.pos += n;
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for Prefixed {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut TaskContext<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut TaskContext<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(
        mut self: Pin<&mut Self>,
        cx: &mut TaskContext<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// Read the HTTP request head (through the blank line).
async fn read_head(stream: &mut TcpStream) -> Option<Vec<u8>> {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 2048];
    let read = async {
        loop {
            let n = stream.read(&mut buf).await.ok()?;
            if n == 0 {
                return None;
            }
            head.extend_from_slice(&buf[..n]);
            if head.windows(4).any(|w| w == b"\r\n\r\n") {
                return Some(());
            }
            if head.len() > MAX_HEAD {
                return None;
            }
        }
    };
    tokio::time::timeout(HEAD_TIMEOUT, read).await.ok()??;
    Some(head)
}

/// `/healthz` requests (any query string) get 200 without a WebSocket.
fn is_healthz(head: &[u8]) -> Option<bool> {
    let line = head.split(|&b| b == b'\r').next()?;
    let line = std::str::from_utf8(line).ok()?;
    let mut parts = line.split(' ');
    let method = parts.next()?;
    let path = parts.next()?;
    let path = path.split('?').next()?;
    (path == "/healthz").then_some(method == "HEAD")
}

/// Whether the request asks for a WebSocket (`Upgrade: websocket`); the
/// handshake itself is checked by tungstenite.
fn is_upgrade(head: &[u8]) -> bool {
    let text = String::from_utf8_lossy(head).to_ascii_lowercase();
    text.lines().any(|l| {
        l.strip_prefix("upgrade:")
            .is_some_and(|v| v.split(',').any(|p| p.trim() == "websocket"))
    })
}

type Ws = WebSocketStream<Prefixed>;

async fn connection(
    mut stream: TcpStream,
    peer: SocketAddr,
    shared: Arc<Shared>,
    mut shutdown: watch::Receiver<bool>,
) {
    let Some(head) = read_head(&mut stream).await else {
        return;
    };
    if let Some(head_only) = is_healthz(&head) {
        let body = if head_only { "" } else { "OK\n" };
        let resp = format!(
            "HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nContent-Length: 3\r\nConnection: close\r\n\r\n{body}"
        );
        let _ = stream.write_all(resp.as_bytes()).await;
        let _ = stream.shutdown().await;
        return;
    }
    if !is_upgrade(&head) {
        let body =
            "ewam serve: a WebSocket endpoint (openpi policy protocol); GET /healthz for health\n";
        let resp = format!(
            "HTTP/1.1 426 Upgrade Required\r\nUpgrade: websocket\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        );
        let _ = stream.write_all(resp.as_bytes()).await;
        let _ = stream.shutdown().await;
        return;
    }
    let config = WebSocketConfig::default()
        .max_message_size(Some(shared.message_limit))
        .max_frame_size(Some(shared.message_limit));
    let prefixed = Prefixed {
        head,
        pos: 0,
        inner: stream,
    };
    let mut ws = match tokio_tungstenite::accept_async_with_config(prefixed, Some(config)).await {
        Ok(ws) => ws,
        Err(e) => {
            if shared.verbose {
                eprintln!("ewam serve: {peer}: handshake failed: {e}");
            }
            return;
        }
    };
    shared.connections.fetch_add(1, Ordering::Relaxed);
    if shared.verbose {
        eprintln!("ewam serve: {peer}: connected");
    }
    let why = serve_connection(&mut ws, &shared, &mut shutdown).await;
    if shared.verbose {
        eprintln!("ewam serve: {peer}: {why}");
    }
}

/// Serve one WebSocket until it closes; returns why it ended.
async fn serve_connection(
    ws: &mut Ws,
    shared: &Shared,
    shutdown: &mut watch::Receiver<bool>,
) -> String {
    if ws
        .send(Message::Binary(shared.metadata.clone().into()))
        .await
        .is_err()
    {
        return "gone before the metadata was sent".into();
    }
    let mut early: Option<std::result::Result<Message, WsError>> = None;
    loop {
        if *shutdown.borrow() {
            close(ws, CloseCode::Away, "server shutting down").await;
            return "closed: server shutting down".into();
        }
        let msg = match early.take() {
            Some(m) => Some(m),
            None => tokio::select! {
                m = ws.next() => m,
                _ = shutdown.changed() => continue,
            },
        };
        let bytes = match msg {
            None => return "disconnected".into(),
            Some(Err(WsError::Capacity(CapacityError::MessageTooLong { size, max_size }))) => {
                shared.rejected.fetch_add(1, Ordering::Relaxed);
                let text = format!(
                    "oversized message: {size} bytes, over the server's limit of {max_size} bytes (--max-message-bytes)"
                );
                reject_unread(ws, &text).await;
                return format!("rejected: {text}");
            }
            Some(Err(e)) => return format!("connection error: {e}"),
            Some(Ok(Message::Binary(b))) => b,
            Some(Ok(Message::Text(_))) => {
                shared.rejected.fetch_add(1, Ordering::Relaxed);
                let text =
                    "malformed message: expected a binary msgpack observation, got a text frame";
                reject(ws, text).await;
                return format!("rejected: {text}");
            }
            Some(Ok(Message::Close(_))) => {
                finish_close(ws).await;
                return "closed by the client".into();
            }
            Some(Ok(_)) => continue, // ping/pong: tungstenite answers pings itself
        };
        let request = match observation::parse(&shared.cfg, &shared.limits, &bytes) {
            Ok(r) => r,
            Err(e) => {
                shared.rejected.fetch_add(1, Ordering::Relaxed);
                let text = e.to_string();
                reject(ws, &text).await;
                return format!("rejected: {text}");
            }
        };
        drop(bytes);
        let (tx, mut rx) = oneshot::channel();
        let job = Job {
            inputs: request.inputs,
            key: request.key,
            arrived: Instant::now(),
            reply: tx,
        };
        if shared.jobs.send(job).is_err() {
            reject(ws, "the inference worker has stopped").await;
            return "worker stopped".into();
        }
        // Wait for the reply; notice a client that goes away meanwhile (its
        // dropped receiver tells the worker to skip the request).
        let reply = loop {
            tokio::select! {
                r = &mut rx => break r,
                m = ws.next(), if early.is_none() => match m {
                    None | Some(Err(_)) | Some(Ok(Message::Close(_))) => {
                        return "disconnected with a request in flight".into();
                    }
                    Some(m) => early = Some(m),
                },
            }
        };
        match reply {
            Ok(Ok(r)) => {
                if ws
                    .send(Message::Binary(encode_reply(&shared.cfg, &r).into()))
                    .await
                    .is_err()
                {
                    return "disconnected before the reply was sent".into();
                }
            }
            Ok(Err(text)) => {
                reject(ws, &text).await;
                return format!("failed: {text}");
            }
            Err(_) => {
                reject(ws, "the inference worker has stopped").await;
                return "worker stopped".into();
            }
        }
    }
}

/// The reply to one observation.
pub fn encode_reply(cfg: &Config, r: &Reply) -> Vec<u8> {
    let t = &r.timing;
    wire::encode(&map(vec![
        (
            "actions",
            f32_ndarray(&[cfg.action.chunk, cfg.action.action_dim], &r.action),
        ),
        ("phase", rmpv::Value::F32(r.phase)),
        (
            "server_timing",
            map(vec![
                ("infer_ms", rmpv::Value::F64(t.infer_ms)),
                ("gpu_ms", rmpv::Value::F64(t.gpu_ms)),
                ("queue_ms", rmpv::Value::F64(t.queue_ms)),
                ("batch_size", rmpv::Value::from(t.batch_size as u64)),
            ]),
        ),
    ]))
}

/// Send the error text, close with 1011 and wait for the client's close.
async fn reject(ws: &mut Ws, text: &str) {
    if ws.send(Message::Text(text.into())).await.is_err() {
        return;
    }
    close(
        ws,
        CloseCode::Error,
        "observation rejected; reason in the previous frame",
    )
    .await;
}

/// As [`reject`], after an oversized message the WebSocket layer stopped
/// reading: the rest of it is read and discarded (so that closing the socket
/// does not reset it before the client has read the error), until the client
/// pauses.
async fn reject_unread(ws: &mut Ws, text: &str) {
    let _ = ws.send(Message::Text(text.into())).await;
    let _ = ws
        .send(Message::Close(Some(CloseFrame {
            code: CloseCode::Error,
            reason: "observation rejected; reason in the previous frame".into(),
        })))
        .await;
    let raw = &mut ws.get_mut().inner;
    let mut buf = vec![0u8; 64 * 1024];
    let until = Instant::now() + Duration::from_secs(30);
    while Instant::now() < until {
        match tokio::time::timeout(Duration::from_millis(500), raw.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => continue,
            _ => break,
        }
    }
    let _ = raw.shutdown().await;
}

/// Close with `code` and wait (briefly) for the client's close frame.
async fn close(ws: &mut Ws, code: CloseCode, reason: &str) {
    let frame = CloseFrame {
        code,
        reason: reason.into(),
    };
    if ws.close(Some(frame)).await.is_err() {
        return;
    }
    finish_close(ws).await;
}

/// Read until the closing handshake completes (or the timeout).
async fn finish_close(ws: &mut Ws) {
    let _ = tokio::time::timeout(CLOSE_TIMEOUT, async {
        while let Some(Ok(_)) = ws.next().await {}
    })
    .await;
}
