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
//! - `GET /healthz` on the same port answers 503 `warming up` until the plans
//!   are built and warmed up, then 200 `OK`.
//!
//! Pixels (SPEC section 11, "Serving with pixels"): started with `--vl DIR`
//! (a Qwen3-VL checkpoint whose width and layers fit the policy), the
//! server also accepts `observation/image`, `observation/wrist_image` and
//! `prompt` in place of `vl/hidden` (see [`pixels`]); Qwen3-VL runs on the
//! same device in the policy call's command buffer (see [`front`]), with a
//! cache of the hidden states of repeated observations (`--vl-cache N`).
//! The metadata then carries `front_end`: `{model: "qwen3-vl", models:
//! ["qwen3-vl"], image_keys, vl_image_keys, prompt: true, prompt_required:
//! true, image_dtype: "uint8", max_image_pixels, max_prompt_bytes, vl_cache,
//! state_keys, state_dim, cond_latent: nil}`; without `--vl` it is nil.
//!
//! Bundle (`--bundle DIR`, SPEC section 11; the CLI opens it with
//! [`crate::bundle::Bundle::open`] and sets [`ServeOptions::vl`] and
//! [`ServeOptions::vae`]): as `--vl`, plus the Wan2.2 VAE encoder, which
//! turns `observation/image` (resized to the canvas) into
//! `video.cond_latent` on the device, its dispatches first in the same
//! front-end pass (see [`front`]). `front_end.models` is then `["qwen3-vl",
//! "wan2.2-vae"]` and `front_end.cond_latent` is `{model: "wan2.2-vae",
//! image_key: "observation/image", canvas: [H, W], resize: "catmull-rom",
//! range: [-1, 1], latent_shape: [C, 1, h, w], precomputed_accepted: true}`;
//! `observation.video/cond_latent.required` is false.
//!
//! Start-up ([`Server::bind`], then [`Server::serve`]): the port is bound
//! first, so that a bad address fails at once; while the model loads and the
//! plans warm up, `/healthz` answers 503 and WebSocket upgrades wait.
//!
//! Limits (see [`http`] for the HTTP side): a request head of at most
//! [`http::MAX_HEAD`] bytes (431 beyond), checked upgrades (400 / 426), at
//! most `max_connections` WebSockets (503 beyond, before the upgrade), a
//! message stalled for `read_timeout` closes with 1008, a connection without
//! any frame for `idle_timeout` closes with 1000.
//!
//! Threads: a tokio runtime (one task per connection, one accept loop) and
//! one GPU worker thread that owns the [`Engine`] and batches (see [`batch`]).
//! Connections hand parsed requests to the worker over a channel and await a
//! one-shot reply. Shutdown (Ctrl-C / SIGTERM, or [`Server::shutdown`]):
//! stop accepting, let every connection finish the request it has in flight
//! and send its reply, close each with 1001 "going away", then stop the
//! worker.

mod backend;
pub mod http;
mod metadata;
mod options;
pub mod wire;

pub use self::options::{
    timeout_seconds, ServeOptions, DEFAULT_IDLE_TIMEOUT, DEFAULT_MAX_CONNECTIONS,
    DEFAULT_MAX_TEXT_LEN, DEFAULT_READ_TIMEOUT, DEFAULT_VL_TOKENS, MAX_CONNECTIONS, MAX_TIMEOUT_S,
    MESSAGE_SLACK,
};

pub use self::backend::{batch, encode_reply, front, observation, pixels};

use std::net::{SocketAddr, TcpListener as StdListener};
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context as TaskContext, Poll};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

use self::backend::{Engine, Handle};
use self::batch::Stats;
use self::http::{Head, Request, Response};
use crate::{Error, Result};

/// How long shutdown waits for connections to finish their requests.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(60);
/// How long a closing connection waits for the client's close frame.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(3);
/// Most time allowed for a client to send its HTTP request head (less if
/// the read timeout is shorter).
const HEAD_TIMEOUT: Duration = Duration::from_secs(10);

/// What a server did, reported when it stops.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Summary {
    pub connections: u64,
    pub requests: u64,
    pub calls: u64,
    pub cancelled: u64,
    pub rejected: u64,
    /// Upgrades refused at `--max-connections`.
    pub refused: u64,
    /// Connections closed by the read or idle timeout.
    pub timed_out: u64,
    /// Pixel observations whose VL hidden states were computed.
    pub vl_computed: u64,
    /// Pixel observations whose VL hidden states were reused (cache, or an
    /// identical observation of the same batch).
    pub vl_cached: u64,
    /// Condition latents the bundle's VAE encoded.
    pub vae_encoded: u64,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} connections, {} requests in {} calls (mean batch {:.2}), {} rejected, {} dropped (client gone), {} refused (--max-connections), {} timed out",
            self.connections,
            self.requests,
            self.calls,
            if self.calls > 0 {
                self.requests as f64 / self.calls as f64
            } else {
                0.0
            },
            self.rejected,
            self.cancelled,
            self.refused,
            self.timed_out
        )?;
        if self.vl_computed + self.vl_cached > 0 {
            write!(
                f,
                "; VL hidden states: {} computed, {} reused",
                self.vl_computed, self.vl_cached
            )?;
        }
        if self.vae_encoded > 0 {
            write!(
                f,
                "; condition latents: {} encoded by the VAE",
                self.vae_encoded
            )?;
        }
        Ok(())
    }
}

/// What the connections need from the moment the port is bound: the network
/// limits, the counters, and the model state once it is ready.
struct Gate {
    read_timeout: Duration,
    idle_timeout: Duration,
    max_connections: usize,
    verbose: bool,
    /// WebSocket connections open (or waiting for the warm-up) now.
    active: AtomicUsize,
    connections: AtomicU64,
    rejected: AtomicU64,
    refused: AtomicU64,
    timed_out: AtomicU64,
    ready: watch::Receiver<Option<Arc<Handle>>>,
}

/// One of `--max-connections` slots, released on drop.
struct Slot<'a>(&'a Gate);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.active.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Gate {
    /// A connection slot, or `None` when all are taken.
    fn admit(&self) -> Option<Slot<'_>> {
        self.active
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < self.max_connections).then_some(n + 1)
            })
            .ok()
            .map(|_| Slot(self))
    }

    fn is_ready(&self) -> bool {
        self.ready.borrow().is_some()
    }
}

/// A running server.
pub struct Server {
    addr: SocketAddr,
    opts: ServeOptions,
    shutdown: watch::Sender<bool>,
    ready: watch::Sender<Option<Arc<Handle>>>,
    gate: Arc<Gate>,
    stats: Arc<Stats>,
    thread: Option<std::thread::JoinHandle<()>>,
    worker: Option<std::thread::JoinHandle<()>>,
}

/// Bind `host:port` (resolving the host), with a message naming the address.
fn bind_listener(opts: &ServeOptions) -> Result<StdListener> {
    let addr_text = format!("{}:{}", opts.host, opts.port);
    let cannot = |e: std::io::Error| {
        Error::arg(
            "serve",
            "--host/--port",
            format!("cannot listen on {addr_text}: {e}"),
        )
    };
    let listener = StdListener::bind(&addr_text).map_err(cannot)?;
    listener.set_nonblocking(true).map_err(cannot)?;
    Ok(listener)
}

impl Server {
    /// Build the plans of `engine` for batch sizes `1..=max_batch` (one
    /// warm-up call each), bind, and serve on background threads: [`bind`]
    /// then [`serve`]. With `signals`, Ctrl-C and SIGTERM start a clean
    /// shutdown.
    ///
    /// [`bind`]: Server::bind
    /// [`serve`]: Server::serve
    pub fn start(engine: Engine, opts: &ServeOptions, signals: bool) -> Result<Server> {
        opts.validate(engine.config())?;
        let mut server = Server::bind(opts, signals)?;
        server.serve(engine)?;
        Ok(server)
    }

    /// Bind the port and start accepting: until [`serve`](Server::serve)
    /// has warmed up the plans, `/healthz` answers 503 and WebSocket
    /// upgrades wait. Fails at once (a named error) on a bad address or one
    /// in use.
    pub fn bind(opts: &ServeOptions, signals: bool) -> Result<Server> {
        opts.validate_server()?;
        let listener = bind_listener(opts)?;
        let addr = listener
            .local_addr()
            .map_err(|e| Error::Internal(format!("listener address: {e}")))?;
        let (ready_tx, ready_rx) = watch::channel(None);
        let gate = Arc::new(Gate {
            read_timeout: opts.read_timeout,
            idle_timeout: opts.idle_timeout,
            max_connections: opts.max_connections,
            verbose: opts.verbose,
            active: Default::default(),
            connections: Default::default(),
            rejected: Default::default(),
            refused: Default::default(),
            timed_out: Default::default(),
            ready: ready_rx,
        });
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let signal_tx = shutdown_tx.clone();
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("ewam-serve")
            .enable_all()
            .build()
            .map_err(|e| Error::Internal(format!("tokio runtime: {e}")))?;
        let accept_gate = gate.clone();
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
                    accept_loop(listener, accept_gate, shutdown_rx).await;
                })
            })
            .map_err(|e| Error::Internal(format!("server thread: {e}")))?;
        Ok(Server {
            addr,
            opts: opts.clone(),
            shutdown: shutdown_tx,
            ready: ready_tx,
            gate,
            stats: Arc::new(Stats::default()),
            thread: Some(thread),
            worker: None,
        })
    }

    /// Build the plans for batch sizes `1..=max_batch` at `vl_tokens` VL
    /// rows, one warm-up call each, start the GPU worker and answer
    /// requests (`/healthz` 200 from then on). A shutdown requested during
    /// the warm-up stops it (and this returns `Ok`).
    pub fn serve(&mut self, engine: Engine) -> Result<()> {
        if self.worker.is_some() {
            return Err(Error::Internal("Server::serve called twice".into()));
        }
        let stopped = || *self.shutdown.borrow();
        let Some((handle, worker)) =
            backend::start(engine, &self.opts, stopped, self.stats.clone())?
        else {
            return Ok(());
        };
        self.worker = Some(worker);
        self.ready.send_replace(Some(Arc::new(handle)));
        Ok(())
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

    /// Wait for the accept loop (which waits for every connection), then
    /// drop the last job sender so the worker finishes its queue and stops.
    fn join(&mut self) -> Summary {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.ready.send_replace(None);
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
        let g = &self.gate;
        Summary {
            connections: g.connections.load(Ordering::Relaxed),
            requests: self.stats.requests.load(Ordering::Relaxed),
            calls: self.stats.calls.load(Ordering::Relaxed),
            cancelled: self.stats.cancelled.load(Ordering::Relaxed),
            rejected: g.rejected.load(Ordering::Relaxed),
            refused: g.refused.load(Ordering::Relaxed),
            timed_out: g.timed_out.load(Ordering::Relaxed),
            vl_computed: self.stats.vl_computed.load(Ordering::Relaxed),
            vl_cached: self.stats.vl_cached.load(Ordering::Relaxed),
            vae_encoded: self.stats.vae_encoded.load(Ordering::Relaxed),
        }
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

async fn accept_loop(listener: StdListener, gate: Arc<Gate>, mut shutdown: watch::Receiver<bool>) {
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
                    tasks.spawn(connection(stream, peer, gate.clone(), shutdown.clone()));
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

/// Bytes read from a connection and when the last ones came (for the read
/// and idle timeouts).
struct Activity {
    start: Instant,
    bytes: AtomicU64,
    /// Microseconds from `start` to the last read that returned bytes.
    last_us: AtomicU64,
}

impl Activity {
    fn new() -> Activity {
        Activity {
            start: Instant::now(),
            bytes: AtomicU64::new(0),
            last_us: AtomicU64::new(0),
        }
    }

    fn record(&self, n: usize) {
        let us = self.start.elapsed().as_micros() as u64;
        self.last_us.store(us, Ordering::Relaxed);
        self.bytes.fetch_add(n as u64, Ordering::Relaxed);
    }

    /// (bytes read so far, time of the last read with bytes)
    fn get(&self) -> (u64, Instant) {
        let last = self.start + Duration::from_micros(self.last_us.load(Ordering::Relaxed));
        (self.bytes.load(Ordering::Relaxed), last)
    }
}

/// A TCP stream whose first bytes (the HTTP head already read) are replayed,
/// and whose reads are recorded in an [`Activity`].
struct Prefixed {
    head: Vec<u8>,
    pos: usize,
    inner: TcpStream,
    activity: Arc<Activity>,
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
        let before = buf.filled().len();
        let r = Pin::new(&mut self.inner).poll_read(cx, buf);
        let n = buf.filled().len() - before;
        if n > 0 {
            self.activity.record(n);
        }
        r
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

type Ws = WebSocketStream<Prefixed>;

/// The answer to a request head that does not become a WebSocket: `None`
/// for a valid upgrade.
fn http_answer(head: &[u8], gate: &Gate) -> Option<(Response, bool)> {
    let Some(req) = Request::parse(head) else {
        return Some((
            Response::new(400, "Bad Request", "malformed HTTP request head"),
            false,
        ));
    };
    if let Some(head_only) = req.healthz() {
        let resp = if gate.is_ready() {
            Response::plain(200, "OK", "OK\n")
        } else {
            Response::plain(503, "Service Unavailable", "warming up\n")
                .with_header("Retry-After", "1")
        };
        return Some((resp, head_only));
    }
    if !req.is_upgrade() {
        let body = "a WebSocket endpoint (openpi policy protocol); GET /healthz for health";
        return Some((
            Response::new(426, "Upgrade Required", body).with_header("Upgrade", "websocket"),
            false,
        ));
    }
    req.check_upgrade().err().map(|r| (r, false))
}

async fn connection(
    mut stream: TcpStream,
    peer: SocketAddr,
    gate: Arc<Gate>,
    mut shutdown: watch::Receiver<bool>,
) {
    let head = match http::read_head(&mut stream, HEAD_TIMEOUT.min(gate.read_timeout)).await {
        Head::Complete(h) => h,
        Head::TooLarge => {
            let text = format!(
                "request header fields too large: over {} bytes",
                http::MAX_HEAD
            );
            let resp = Response::new(431, "Request Header Fields Too Large", text);
            http::respond(&mut stream, &resp, false).await;
            return;
        }
        Head::TimedOut => {
            let text = "request head not complete in time (--read-timeout-s)";
            let resp = Response::new(408, "Request Timeout", text);
            http::respond(&mut stream, &resp, false).await;
            return;
        }
        Head::Closed => return,
    };
    if let Some((resp, head_only)) = http_answer(&head, &gate) {
        if gate.verbose && resp.status != 200 {
            eprintln!(
                "ewam serve: {peer}: HTTP {} {}",
                resp.status,
                resp.body.trim_end()
            );
        }
        http::respond(&mut stream, &resp, head_only).await;
        return;
    }
    let Some(_slot) = gate.admit() else {
        gate.refused.fetch_add(1, Ordering::Relaxed);
        let text = format!(
            "connection limit reached: {} WebSocket connections open (--max-connections); retry later or use another replica",
            gate.max_connections
        );
        if gate.verbose {
            eprintln!("ewam serve: {peer}: refused: {text}");
        }
        let resp = Response::new(503, "Service Unavailable", text).with_header("Retry-After", "1");
        http::respond(&mut stream, &resp, false).await;
        return;
    };
    // Upgrades wait for the warm-up (the client's handshake is answered
    // once the plans are ready).
    let mut ready = gate.ready.clone();
    let backend = tokio::select! {
        r = ready.wait_for(|s| s.is_some()) => r.ok().and_then(|s| s.clone()),
        _ = shutdown.wait_for(|s| *s) => None,
    };
    let Some(backend) = backend else {
        let resp = Response::new(503, "Service Unavailable", "server shutting down");
        http::respond(&mut stream, &resp, false).await;
        return;
    };
    let activity = Arc::new(Activity::new());
    let config = WebSocketConfig::default()
        .max_message_size(Some(backend.message_limit()))
        .max_frame_size(Some(backend.message_limit()));
    let prefixed = Prefixed {
        head,
        pos: 0,
        inner: stream,
        activity: activity.clone(),
    };
    let handshake = tokio_tungstenite::accept_async_with_config(prefixed, Some(config));
    let mut ws = match tokio::time::timeout(gate.read_timeout, handshake).await {
        Ok(Ok(ws)) => ws,
        Ok(Err(e)) => {
            if gate.verbose {
                eprintln!("ewam serve: {peer}: handshake failed: {e}");
            }
            return;
        }
        Err(_) => return,
    };
    gate.connections.fetch_add(1, Ordering::Relaxed);
    if gate.verbose {
        eprintln!("ewam serve: {peer}: connected");
    }
    let why = serve_connection(&mut ws, &gate, &backend, &activity, &mut shutdown).await;
    if gate.verbose {
        eprintln!("ewam serve: {peer}: {why}");
    }
}

/// What waiting for the next message gave.
enum Next {
    Message(Option<std::result::Result<Message, WsError>>),
    /// A message was begun (bytes arrived after the last complete one) and
    /// no byte came for the read timeout.
    Stalled,
    /// No byte at all for the idle timeout.
    Idle,
    Shutdown,
}

/// The next message, unless the read or idle timeout passes first. `mark`:
/// the bytes read when the last message was complete; `since`: when that was.
async fn next_message(
    ws: &mut Ws,
    gate: &Gate,
    activity: &Activity,
    (mark, since): (u64, Instant),
    shutdown: &mut watch::Receiver<bool>,
) -> Next {
    // Wake at least this often to notice bytes that began a message.
    let check = (gate.read_timeout / 4).min(Duration::from_secs(1));
    loop {
        let (bytes, last) = activity.get();
        let begun = bytes > mark;
        let deadline = if begun {
            last.max(since) + gate.read_timeout
        } else {
            since + gate.idle_timeout
        };
        let now = Instant::now();
        if now >= deadline {
            return if begun { Next::Stalled } else { Next::Idle };
        }
        tokio::select! {
            m = ws.next() => return Next::Message(m),
            _ = tokio::time::sleep_until(deadline.min(now + check).into()) => {}
            _ = shutdown.changed() => return Next::Shutdown,
        }
    }
}

/// Serve one WebSocket until it closes; returns why it ended.
async fn serve_connection(
    ws: &mut Ws,
    gate: &Gate,
    backend: &Handle,
    activity: &Activity,
    shutdown: &mut watch::Receiver<bool>,
) -> String {
    if ws
        .send(Message::Binary(backend.metadata().to_vec().into()))
        .await
        .is_err()
    {
        return "gone before the metadata was sent".into();
    }
    let mut early: Option<std::result::Result<Message, WsError>> = None;
    // (bytes read when the last message was complete, when the wait began)
    let mut mark = (activity.get().0, Instant::now());
    loop {
        if *shutdown.borrow() {
            close(ws, CloseCode::Away, "server shutting down").await;
            return "closed: server shutting down".into();
        }
        let msg = match early.take() {
            Some(m) => Some(m),
            None => match next_message(ws, gate, activity, mark, shutdown).await {
                Next::Message(m) => m,
                Next::Shutdown => continue,
                Next::Stalled => {
                    gate.timed_out.fetch_add(1, Ordering::Relaxed);
                    let text = format!(
                        "read timeout: a message stalled for {} s (--read-timeout-s)",
                        gate.read_timeout.as_secs_f64()
                    );
                    close_now(ws, CloseCode::Policy, &text).await;
                    return format!("closed: {text}");
                }
                Next::Idle => {
                    gate.timed_out.fetch_add(1, Ordering::Relaxed);
                    let text = format!(
                        "idle timeout: no frame for {} s (--idle-timeout-s)",
                        gate.idle_timeout.as_secs_f64()
                    );
                    close(ws, CloseCode::Normal, &text).await;
                    return format!("closed: {text}");
                }
            },
        };
        mark = (activity.get().0, Instant::now());
        let bytes = match msg {
            None => return "disconnected".into(),
            Some(Err(WsError::Capacity(CapacityError::MessageTooLong { size, max_size }))) => {
                gate.rejected.fetch_add(1, Ordering::Relaxed);
                let text = format!(
                    "oversized message: {size} bytes, over the server's limit of {max_size} bytes (--max-message-bytes)"
                );
                reject_unread(ws, &text).await;
                return format!("rejected: {text}");
            }
            Some(Err(e)) => return format!("connection error: {e}"),
            Some(Ok(Message::Binary(b))) => b,
            Some(Ok(Message::Text(_))) => {
                gate.rejected.fetch_add(1, Ordering::Relaxed);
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
        // Pixel observations are preprocessed here (tokenising, resizing,
        // patches): `block_in_place` hands this runtime thread's other
        // tasks to another thread meanwhile.
        let request = if backend.preprocesses() {
            tokio::task::block_in_place(|| backend.parse(&bytes))
        } else {
            backend.parse(&bytes)
        };
        let request = match request {
            Ok(r) => r,
            Err(e) => {
                gate.rejected.fetch_add(1, Ordering::Relaxed);
                let text = e.to_string();
                reject(ws, &text).await;
                return format!("rejected: {text}");
            }
        };
        drop(bytes);
        let Some(mut rx) = backend.submit(request) else {
            reject(ws, "the inference worker has stopped").await;
            return "worker stopped".into();
        };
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
                    .send(Message::Binary(backend.encode_reply(&r).into()))
                    .await
                    .is_err()
                {
                    return "disconnected before the reply was sent".into();
                }
                mark.1 = Instant::now(); // idle from the reply on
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

/// Send a close frame and end the connection without waiting for the
/// client's (a stalled client would not send one).
async fn close_now(ws: &mut Ws, code: CloseCode, reason: &str) {
    let frame = CloseFrame {
        code,
        reason: reason.into(),
    };
    let _ = ws.send(Message::Close(Some(frame))).await;
    let _ = ws.get_mut().inner.shutdown().await;
}

/// Read until the closing handshake completes (or the timeout).
async fn finish_close(ws: &mut Ws) {
    let _ = tokio::time::timeout(CLOSE_TIMEOUT, async {
        while let Some(Ok(_)) = ws.next().await {}
    })
    .await;
}
