//! Accepting connections: the port, the accept loop, one task per
//! connection, and the limits a connection meets before it is a WebSocket.
//!
//! [`Server::bind`] binds the port first, so that a bad address fails at
//! once; while the backend loads the model and warms up the plans, `GET
//! /healthz` answers 503 `warming up` (200 `OK` once ready) and WebSocket
//! upgrades wait.
//!
//! Limits (see [`http`] for the HTTP side): a request head of at most
//! [`http::MAX_HEAD`] bytes (431 beyond), checked upgrades (400 / 426), at
//! most `max_connections` WebSockets (503 beyond, before the upgrade). The
//! session's own limits (the read and idle timeouts) are in [`session`](super::session).
//!
//! Threads: a tokio runtime of two threads runs the accept loop and the
//! connections; shutdown stops accepting and waits (at most 60 s) for every
//! connection to end.

use std::net::{SocketAddr, TcpListener as StdListener};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;

use super::http::{self, Head, Request, Response};
use super::session::serve_connection;
use super::stream::{Activity, Prefixed};
use crate::serve::backend::Handle;
use crate::serve::options::ServeOptions;
use crate::serve::server::{Counters, Server};
use crate::{Error, Result};

/// How long shutdown waits for connections to finish their requests.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(60);
/// How long shutdown then waits for the connections it aborted (work that
/// cannot be cancelled, such as a message being parsed on a blocking
/// thread, is left behind: the process exits without it).
const ABORT_GRACE: Duration = Duration::from_secs(5);
/// Most time allowed for a client to send its HTTP request head (less if
/// the read timeout is shorter).
const HEAD_TIMEOUT: Duration = Duration::from_secs(10);

/// What the connections need from the moment the port is bound: the network
/// limits, the counters, and the model state once it is ready.
pub(super) struct Gate {
    pub(super) read_timeout: Duration,
    pub(super) idle_timeout: Duration,
    max_connections: usize,
    verbose: bool,
    /// WebSocket connections open (or waiting for the warm-up) now.
    active: AtomicUsize,
    pub(super) counters: Arc<Counters>,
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
        let counters = Arc::new(Counters::default());
        let gate = Arc::new(Gate {
            read_timeout: opts.read_timeout,
            idle_timeout: opts.idle_timeout,
            max_connections: opts.max_connections,
            verbose: opts.verbose,
            active: Default::default(),
            counters: counters.clone(),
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
                    accept_loop(listener, gate, shutdown_rx).await;
                });
                // Blocking work of aborted connections is not waited for.
                rt.shutdown_timeout(ABORT_GRACE);
            })
            .map_err(|e| Error::Internal(format!("server thread: {e}")))?;
        Ok(Server::new(
            addr,
            opts.clone(),
            shutdown_tx,
            ready_tx,
            counters,
            thread,
        ))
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
        let aborted = tokio::time::timeout(ABORT_GRACE, async {
            while tasks.join_next().await.is_some() {}
        })
        .await;
        if aborted.is_err() {
            eprintln!(
                "ewam serve: {} connections did not stop within {} s; leaving them",
                tasks.len(),
                ABORT_GRACE.as_secs()
            );
            tasks.detach_all();
        }
    }
}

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
        gate.counters.refused.fetch_add(1, Ordering::Relaxed);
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
    let prefixed = Prefixed::new(head, stream, activity.clone());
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
    gate.counters.connections.fetch_add(1, Ordering::Relaxed);
    if gate.verbose {
        eprintln!("ewam serve: {peer}: connected");
    }
    let why = serve_connection(&mut ws, &gate, &backend, &activity, &mut shutdown).await;
    if gate.verbose {
        eprintln!("ewam serve: {peer}: {why}");
    }
}
