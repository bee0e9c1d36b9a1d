//! One WebSocket session, the openpi policy protocol (byte-compatible with
//! openpi's `WebsocketPolicyServer` and its
//! `openpi_client.WebsocketClientPolicy`):
//! - on connect the server sends one binary msgpack map of metadata;
//! - each binary msgpack observation gets one binary msgpack reply
//!   `{actions: [chunk, action_dim] float32, phase: float32, server_timing:
//!   {infer_ms, gpu_ms, queue_ms, batch_size}}` (plus
//!   `attention/allocation [steps, layers, 5]` and
//!   `attention/allocation_queries [steps, layers, 4, 5]` when the
//!   observation set `attention_allocation`), arrays in msgpack-numpy's
//!   encoding;
//! - a bad message gets a text frame naming the problem, then close code
//!   1011 for that connection only (the openpi client raises it as an
//!   exception);
//! - a message stalled for `read_timeout` closes with 1008, a connection
//!   without any frame for `idle_timeout` closes with 1000, a shutdown
//!   closes with 1001 "going away" once the request in flight is answered.
//!
//! The session parses each message through the backend's [`Handle`] (the
//! validated request), queues it, and sends back the reply or the error
//! text; one request is in flight per connection.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;
use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::CloseFrame;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

use super::accept::Gate;
use super::stream::{Activity, Prefixed};
use crate::serve::backend::Handle;

/// How long a closing connection waits for the client's close frame.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(3);

pub(super) type Ws = WebSocketStream<Prefixed>;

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
pub(super) async fn serve_connection(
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
                    gate.counters.timed_out.fetch_add(1, Ordering::Relaxed);
                    let text = format!(
                        "read timeout: a message stalled for {} s (--read-timeout-s)",
                        gate.read_timeout.as_secs_f64()
                    );
                    close_now(ws, CloseCode::Policy, &text).await;
                    return format!("closed: {text}");
                }
                Next::Idle => {
                    gate.counters.timed_out.fetch_add(1, Ordering::Relaxed);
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
                gate.counters.rejected.fetch_add(1, Ordering::Relaxed);
                let text = format!(
                    "oversized message: {size} bytes, over the server's limit of {max_size} bytes (--max-message-bytes)"
                );
                reject_unread(ws, &text).await;
                return format!("rejected: {text}");
            }
            Some(Err(e)) => return format!("connection error: {e}"),
            Some(Ok(Message::Binary(b))) => b,
            Some(Ok(Message::Text(_))) => {
                gate.counters.rejected.fetch_add(1, Ordering::Relaxed);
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
                gate.counters.rejected.fetch_add(1, Ordering::Relaxed);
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
