//! The byte stream under a WebSocket: the request head already read,
//! replayed, then the connection, with every read recorded for the read and
//! idle timeouts.

use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context as TaskContext, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;

/// Bytes read from a connection and when the last ones came (for the read
/// and idle timeouts).
pub(super) struct Activity {
    start: Instant,
    bytes: AtomicU64,
    /// Microseconds from `start` to the last read that returned bytes.
    last_us: AtomicU64,
}

impl Activity {
    pub(super) fn new() -> Activity {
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
    pub(super) fn get(&self) -> (u64, Instant) {
        let last = self.start + Duration::from_micros(self.last_us.load(Ordering::Relaxed));
        (self.bytes.load(Ordering::Relaxed), last)
    }
}

/// A TCP stream whose first bytes (the HTTP head already read) are replayed,
/// and whose reads are recorded in an [`Activity`].
pub(super) struct Prefixed {
    head: Vec<u8>,
    pos: usize,
    /// The connection itself (for a shutdown past the WebSocket layer).
    pub(super) inner: TcpStream,
    activity: Arc<Activity>,
}

impl Prefixed {
    /// `inner`, whose reads replay `head` first.
    pub(super) fn new(head: Vec<u8>, inner: TcpStream, activity: Arc<Activity>) -> Prefixed {
        Prefixed {
            head,
            pos: 0,
            inner,
            activity,
        }
    }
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
