//! The running server ([`Server`]) and what it reports when it stops
//! ([`Summary`]).
//!
//! A server has two halves that meet only in the backend's [`Handle`]:
//! - the transport binds the port and runs the accept loop and one task per
//!   connection on a tokio runtime ([`Server::bind`], defined with the
//!   transport);
//! - the backend opens the front ends, warms up the plans and runs the GPU
//!   worker thread that owns the [`Engine`] ([`Server::serve`] hands it the
//!   engine and publishes its handle to the connections through a watch
//!   channel: until then `/healthz` answers 503 and upgrades wait).
//!
//! Shutdown (Ctrl-C / SIGTERM, or [`Server::shutdown`]): stop accepting, let
//! every connection finish the request it has in flight and send its reply,
//! close each with 1001 "going away", then stop the worker.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use tokio::sync::watch;

use super::backend::batch::Stats;
use super::backend::{self, Engine, Handle};
use super::options::ServeOptions;
use crate::{Error, Result};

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

/// The transport's counters, for the summary (the worker's are [`Stats`]).
#[derive(Debug, Default)]
pub(super) struct Counters {
    pub connections: AtomicU64,
    pub rejected: AtomicU64,
    pub refused: AtomicU64,
    pub timed_out: AtomicU64,
}

/// A running server.
pub struct Server {
    addr: SocketAddr,
    opts: ServeOptions,
    shutdown: watch::Sender<bool>,
    ready: watch::Sender<Option<Arc<Handle>>>,
    counters: Arc<Counters>,
    stats: Arc<Stats>,
    thread: Option<JoinHandle<()>>,
    worker: Option<JoinHandle<()>>,
}

impl Server {
    /// A server bound to `addr` whose transport runs on `thread`, counting
    /// into `counters`, stopping when `shutdown` turns true, and answering
    /// requests once `ready` holds the backend's handle (what
    /// [`Server::bind`] returns).
    pub(super) fn new(
        addr: SocketAddr,
        opts: ServeOptions,
        shutdown: watch::Sender<bool>,
        ready: watch::Sender<Option<Arc<Handle>>>,
        counters: Arc<Counters>,
        thread: JoinHandle<()>,
    ) -> Server {
        Server {
            addr,
            opts,
            shutdown,
            ready,
            counters,
            stats: Arc::new(Stats::default()),
            thread: Some(thread),
            worker: None,
        }
    }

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
        let g = &self.counters;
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
