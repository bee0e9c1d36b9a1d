//! The HTTP side of a connection, before any WebSocket: reading the request
//! head (bounded in size and time), parsing it, `/healthz`, and the checks of
//! an upgrade request. Every refusal is an HTTP response with a status and a
//! plain-text body that names the problem (and the flag, for limits), written
//! before the socket is closed gracefully.

use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Largest request head (request line and headers) accepted; larger heads
/// get 431.
pub const MAX_HEAD: usize = 16 * 1024;

/// How the read of a request head ended.
pub enum Head {
    Complete(Vec<u8>),
    /// Over [`MAX_HEAD`] without the blank line.
    TooLarge,
    /// Not complete within the timeout.
    TimedOut,
    /// The client closed (or the socket failed) before the head was complete.
    Closed,
}

/// Read the HTTP request head (through the blank line), at most
/// [`MAX_HEAD`] bytes within `timeout`.
pub async fn read_head(stream: &mut TcpStream, timeout: Duration) -> Head {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 2048];
    let read = async {
        loop {
            let n = match stream.read(&mut buf).await {
                Ok(0) | Err(_) => return Head::Closed,
                Ok(n) => n,
            };
            // Search only the new bytes (and the 3 before them) for the end.
            let from = head.len().saturating_sub(3);
            head.extend_from_slice(&buf[..n]);
            if head[from..].windows(4).any(|w| w == b"\r\n\r\n") {
                // Bytes after the head (a client that pipelines its first
                // WebSocket frame) stay in `head` and are replayed.
                return Head::Complete(std::mem::take(&mut head));
            }
            if head.len() > MAX_HEAD {
                return Head::TooLarge;
            }
        }
    };
    tokio::time::timeout(timeout, read)
        .await
        .unwrap_or(Head::TimedOut)
}

/// A parsed request head.
pub struct Request<'a> {
    pub method: &'a str,
    pub path: &'a str,
    pub version: &'a str,
    headers: Vec<(&'a str, &'a str)>,
}

impl<'a> Request<'a> {
    /// The request line and headers of `head`; `None` if it is not HTTP/1.x
    /// text.
    pub fn parse(head: &'a [u8]) -> Option<Request<'a>> {
        let end = head.windows(4).position(|w| w == b"\r\n\r\n")?;
        let text = std::str::from_utf8(&head[..end]).ok()?;
        let mut lines = text.split("\r\n");
        let mut parts = lines.next()?.split(' ');
        let (method, path, version) = (parts.next()?, parts.next()?, parts.next()?);
        if parts.next().is_some() || method.is_empty() || !version.starts_with("HTTP/1.") {
            return None;
        }
        let headers = lines
            .map(|l| {
                let (k, v) = l.split_once(':')?;
                Some((k.trim(), v.trim()))
            })
            .collect::<Option<Vec<_>>>()?;
        Some(Request {
            method,
            path,
            version,
            headers,
        })
    }

    /// The first header `name` (case-insensitive).
    pub fn header(&self, name: &str) -> Option<&'a str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| *v)
    }

    /// Whether header `name` lists `token` (comma-separated, case-insensitive).
    fn has_token(&self, name: &str, token: &str) -> bool {
        self.headers
            .iter()
            .filter(|(k, _)| k.eq_ignore_ascii_case(name))
            .any(|(_, v)| v.split(',').any(|t| t.trim().eq_ignore_ascii_case(token)))
    }

    /// `/healthz` (any query string): `Some(head_only)`.
    pub fn healthz(&self) -> Option<bool> {
        let path = self.path.split('?').next()?;
        (path == "/healthz").then_some(self.method == "HEAD")
    }

    /// Whether the request asks for a WebSocket (`Upgrade: websocket`).
    pub fn is_upgrade(&self) -> bool {
        self.has_token("upgrade", "websocket")
    }

    /// The checks of RFC 6455 section 4.2.1 on an upgrade request, each
    /// failure answered as section 4.2.2 asks: 426 with
    /// `Sec-WebSocket-Version: 13` for another version, 400 for the rest.
    pub fn check_upgrade(&self) -> Result<(), Response> {
        let bad = |body: String| Err(Response::new(400, "Bad Request", body));
        if self.method != "GET" {
            return bad(format!(
                "a WebSocket upgrade must be a GET request, not {}",
                self.method
            ));
        }
        if self.version != "HTTP/1.1" {
            return bad(format!(
                "a WebSocket upgrade needs HTTP/1.1, not {}",
                self.version
            ));
        }
        if !self.has_token("connection", "upgrade") {
            return bad("a WebSocket upgrade needs `Connection: Upgrade`".into());
        }
        match self.header("sec-websocket-version") {
            None => return bad("missing `Sec-WebSocket-Version` header (13)".into()),
            Some("13") => {}
            Some(v) => {
                let mut r = Response::new(
                    426,
                    "Upgrade Required",
                    format!(
                        "unsupported `Sec-WebSocket-Version: {v}`: this server speaks WebSocket version 13 (RFC 6455)"
                    ),
                );
                r.headers.push(("Sec-WebSocket-Version", "13".into()));
                return Err(r);
            }
        }
        match self.header("sec-websocket-key") {
            None => bad("missing `Sec-WebSocket-Key` header".into()),
            Some(k) if !is_websocket_key(k) => bad(format!(
                "invalid `Sec-WebSocket-Key: {k}`: must be 16 bytes in base64 (24 characters)"
            )),
            Some(_) => Ok(()),
        }
    }
}

/// Whether `k` is the base64 encoding of 16 bytes (22 characters and `==`).
fn is_websocket_key(k: &str) -> bool {
    let b = k.as_bytes();
    b.len() == 24
        && b[22..] == *b"=="
        && b[..22]
            .iter()
            .all(|c| c.is_ascii_alphanumeric() || *c == b'+' || *c == b'/')
}

/// A complete HTTP response with a plain-text body.
#[derive(Debug, Clone)]
pub struct Response {
    pub status: u16,
    pub reason: &'static str,
    pub headers: Vec<(&'static str, String)>,
    pub body: String,
}

impl Response {
    /// `body` gets the `ewam serve: ` prefix and a newline.
    pub fn new(status: u16, reason: &'static str, body: impl Into<String>) -> Response {
        Response {
            status,
            reason,
            headers: Vec::new(),
            body: format!("ewam serve: {}\n", body.into()),
        }
    }

    /// A body without the prefix (`/healthz`'s `OK\n`).
    pub fn plain(status: u16, reason: &'static str, body: &str) -> Response {
        Response {
            status,
            reason,
            headers: Vec::new(),
            body: body.into(),
        }
    }

    pub fn with_header(mut self, name: &'static str, value: impl Into<String>) -> Response {
        self.headers.push((name, value.into()));
        self
    }

    fn bytes(&self, head_only: bool) -> Vec<u8> {
        let mut out = format!(
            "HTTP/1.1 {} {}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n",
            self.status,
            self.reason,
            self.body.len()
        );
        for (k, v) in &self.headers {
            out.push_str(&format!("{k}: {v}\r\n"));
        }
        out.push_str("\r\n");
        if !head_only {
            out.push_str(&self.body);
        }
        out.into_bytes()
    }
}

/// Most bytes read and discarded after a response, and for how long.
const DRAIN_BYTES: usize = 1 << 20;
const DRAIN_TIME: Duration = Duration::from_secs(2);

/// Write `resp`, end the write side, and read and discard what the client
/// still sends (the rest of an oversized head) until it closes, pauses for
/// 500 ms, sends 1 MiB, or 2 s pass, so that closing the socket does not
/// reset it before the client has read the response.
pub async fn respond(stream: &mut TcpStream, resp: &Response, head_only: bool) {
    if stream.write_all(&resp.bytes(head_only)).await.is_err() {
        return;
    }
    let _ = stream.shutdown().await;
    let until = Instant::now() + DRAIN_TIME;
    let mut buf = vec![0u8; 16 * 1024];
    let mut total = 0;
    while Instant::now() < until && total < DRAIN_BYTES {
        match tokio::time::timeout(Duration::from_millis(500), stream.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => total += n,
            _ => break,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(text: &str) -> Vec<u8> {
        text.replace('\n', "\r\n").into_bytes()
    }

    const GOOD: &str = "GET / HTTP/1.1\nHost: x\nUpgrade: websocket\nConnection: keep-alive, Upgrade\nSec-WebSocket-Version: 13\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\n\n";

    #[test]
    fn a_valid_upgrade_passes_and_each_bad_header_is_named() {
        let h = req(GOOD);
        let r = Request::parse(&h).unwrap();
        assert!(r.is_upgrade());
        assert!(r.check_upgrade().is_ok());
        for (from, to, status, names) in [
            (
                "Sec-WebSocket-Version: 13",
                "Sec-WebSocket-Version: 8",
                426,
                "Version: 8",
            ),
            (
                "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\n",
                "",
                400,
                "missing `Sec-WebSocket-Key`",
            ),
            (
                "dGhlIHNhbXBsZSBub25jZQ==",
                "short",
                400,
                "invalid `Sec-WebSocket-Key: short`",
            ),
            ("GET /", "POST /", 400, "not POST"),
            (
                "keep-alive, Upgrade",
                "keep-alive",
                400,
                "Connection: Upgrade",
            ),
            ("HTTP/1.1", "HTTP/1.0", 400, "not HTTP/1.0"),
        ] {
            let h = req(&GOOD.replace(from, to));
            let e = Request::parse(&h).unwrap().check_upgrade().unwrap_err();
            assert_eq!(e.status, status, "{to}");
            assert!(e.body.contains(names), "{to}: {}", e.body);
        }
    }

    #[test]
    fn version_426_carries_the_supported_version_header() {
        let h = req(&GOOD.replace("Version: 13", "Version: 8"));
        let e = Request::parse(&h).unwrap().check_upgrade().unwrap_err();
        let text = String::from_utf8(e.bytes(false)).unwrap();
        assert!(
            text.starts_with("HTTP/1.1 426 Upgrade Required\r\n"),
            "{text}"
        );
        assert!(text.contains("\r\nSec-WebSocket-Version: 13\r\n"), "{text}");
        assert!(text.ends_with(&e.body), "{text}");
    }

    #[test]
    fn garbage_is_not_a_request() {
        assert!(Request::parse(b"\x16\x03\x01 hello\r\n\r\n").is_none());
        assert!(Request::parse(&req("GET /\n\n")).is_none());
        assert!(Request::parse(&req("GET / HTTP/1.1\nno colon\n\n")).is_none());
        let h = req("HEAD /healthz?x=1 HTTP/1.1\n\n");
        assert_eq!(Request::parse(&h).unwrap().healthz(), Some(true));
    }
}
