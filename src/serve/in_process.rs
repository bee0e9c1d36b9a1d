//! The server's model side without the network: what `import ewam`'s
//! `Policy` runs in the caller's process. The same backend as `ewam serve`
//! (the observation checks of [`super::observation`], the GPU worker that
//! batches requests arriving together, the reply encoding), so a call here
//! takes and returns exactly what a WebSocket client sends and receives.
//! Any number of threads may call [`InProcess::infer`] at once: requests
//! queue for the one worker, which batches or serialises them.

use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use super::backend::{self, batch::Stats, Handle, Pending};
use super::options::ServeOptions;
use crate::models::ewam::Engine;
use crate::{Error, Result};

/// A started backend: its handle and the worker thread (stopped on drop).
pub struct InProcess {
    handle: Option<Handle>,
    worker: Mutex<Option<JoinHandle<()>>>,
    stats: Arc<Stats>,
}

impl InProcess {
    /// Open the front ends of `opts` on `engine`'s device, build and warm
    /// up the plans of batch sizes `1..=max_batch` and start the worker
    /// (`opts`' network fields are not used).
    pub fn start(engine: Engine, opts: &ServeOptions) -> Result<InProcess> {
        opts.validate(engine.config())?;
        let stats = Arc::new(Stats::default());
        let (handle, worker) =
            backend::start(engine, opts, || false, stats.clone())?.ok_or_else(|| {
                Error::Internal("the in-process backend stopped while starting".into())
            })?;
        Ok(InProcess {
            handle: Some(handle),
            worker: Mutex::new(Some(worker)),
            stats,
        })
    }

    fn handle(&self) -> std::result::Result<&Handle, String> {
        self.handle
            .as_ref()
            .ok_or_else(|| "the policy is closed".to_string())
    }

    /// The metadata map a client receives on connect (msgpack).
    pub fn metadata(&self) -> std::result::Result<Vec<u8>, String> {
        Ok(self.handle()?.metadata().to_vec())
    }

    /// Check one observation message (msgpack, as a client sends it) and
    /// queue it: the pending reply, or the error text a client would get.
    pub fn submit(&self, message: &[u8]) -> std::result::Result<Pending, String> {
        let h = self.handle()?;
        if message.len() > h.message_limit() {
            return Err(format!(
                "observation of {} bytes is over this policy's limit of {} bytes",
                message.len(),
                h.message_limit()
            ));
        }
        let request = h.parse(message).map_err(|e| e.to_string())?;
        h.submit(request)
            .ok_or_else(|| "the policy's GPU worker has stopped".to_string())
    }

    /// Wait for a queued request: the reply message (msgpack), or the error
    /// text a client would get.
    pub fn wait(&self, pending: Pending) -> std::result::Result<Vec<u8>, String> {
        let h = self.handle()?;
        match pending.blocking_recv() {
            Ok(Ok(reply)) => Ok(h.encode_reply(&reply)),
            Ok(Err(e)) => Err(e),
            Err(_) => Err("the policy's GPU worker stopped before answering".to_string()),
        }
    }

    /// [`InProcess::submit`] then [`InProcess::wait`].
    pub fn infer(&self, message: &[u8]) -> std::result::Result<Vec<u8>, String> {
        let p = self.submit(message)?;
        self.wait(p)
    }

    /// Requests answered and forward passes run so far.
    pub fn counts(&self) -> (u64, u64) {
        use std::sync::atomic::Ordering::Relaxed;
        (
            self.stats.requests.load(Relaxed),
            self.stats.calls.load(Relaxed),
        )
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        // The last sender gone, the worker finishes its queue and stops.
        self.handle = None;
        if let Some(w) = self.worker.lock().ok().and_then(|mut w| w.take()) {
            let _ = w.join();
        }
    }
}
