//! `ewam serve`'s limits, as a separate process on a loopback port: a
//! message stalled mid-frame closes after `--read-timeout-s`, a silent
//! connection after `--idle-timeout-s`, `--max-connections` refuses the next
//! upgrade with HTTP 503, oversized heads get 431 and bad upgrades 400 / 426
//! (each with a body), a port in use or a bad `--host` fails at once (before
//! the model loads), and `/healthz` answers 503 during the warm-up, 200
//! after.
//!
//! Model: the `tiny-isolated` fixture; plans padded to 16 VL tokens.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::AsyncWriteExt;
use tokio_tungstenite::tungstenite::Message;

use common::files::tiny_weights;
use common::serve::{Client, Obs, Rejected, ServerProcess};

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_ewam")
}

fn start(extra: &[&str]) -> ServerProcess {
    let mut args = vec!["--steps", "1", "--max-batch", "1", "--vl-tokens", "16"];
    args.extend_from_slice(extra);
    ServerProcess::start(exe(), &tiny_weights(), &args)
}

/// A masked binary frame of 1000 bytes, of which 100 are sent.
fn half_frame() -> Vec<u8> {
    let mut half = vec![0x82, 0x80 | 126, 0x03, 0xE8, 1, 2, 3, 4];
    half.extend_from_slice(&[0u8; 100]);
    half
}

fn tiny_config() -> ewam::models::ewam::Config {
    ewam::models::ewam::WeightFile::open(tiny_weights())
        .unwrap()
        .config()
        .clone()
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// Send `request` on a fresh connection; everything the server sent until
/// it closed (at most 10 s).
fn http(addr: SocketAddr, request: &[u8]) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request).unwrap();
    let mut out = Vec::new();
    if let Err(e) = s.read_to_end(&mut out) {
        panic!(
            "reading the response: {e} after {:?}",
            String::from_utf8_lossy(&out)
        );
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// Send `request` on a fresh connection; the response head (at most 10 s),
/// the connection left open.
fn http_head(addr: SocketAddr, request: &[u8]) -> (String, TcpStream) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request).unwrap();
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    while !out.windows(4).any(|w| w == b"\r\n\r\n") {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => out.extend_from_slice(&buf[..n]),
        }
    }
    (String::from_utf8_lossy(&out).into_owned(), s)
}

/// A WebSocket upgrade request with `headers` (each `Name: value`).
fn upgrade(headers: &[&str]) -> Vec<u8> {
    let mut r = String::from("GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n");
    for h in headers {
        r.push_str(h);
        r.push_str("\r\n");
    }
    r.push_str("\r\n");
    r.into_bytes()
}

const UPGRADE: [&str; 2] = ["Upgrade: websocket", "Connection: Upgrade"];
const KEY: &str = "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==";
const V13: &str = "Sec-WebSocket-Version: 13";

/// The status line, and the body (which must match Content-Length).
fn status_and_body(resp: &str) -> (String, String) {
    let (head, body) = resp
        .split_once("\r\n\r\n")
        .unwrap_or_else(|| panic!("no HTTP response head in {resp:?}"));
    let len: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("Content-Length: "))
        .unwrap_or_else(|| panic!("no Content-Length in {head:?}"))
        .parse()
        .unwrap();
    assert_eq!(body.len(), len, "body length: {resp:?}");
    (head.lines().next().unwrap().to_string(), body.to_string())
}

/// A request head over 16 KiB gets 431 with a body (not a TCP reset); an
/// upgrade without `Sec-WebSocket-Key` gets 400, one with version 8 gets
/// 426 with `Sec-WebSocket-Version: 13`; a request that is not HTTP gets
/// 400; each body names the problem. The server serves on afterwards.
#[test]
fn bad_http_requests_get_a_status_and_a_body() {
    if common::ctx().is_none() {
        return;
    }
    let mut server = start(&[]);
    let addr = server.addr;

    let big = format!(
        "GET / HTTP/1.1\r\nHost: x\r\nX-Big: {}\r\n\r\n",
        "a".repeat(100 * 1024)
    );
    let resp = http(addr, big.as_bytes());
    let (status, body) = status_and_body(&resp);
    assert_eq!(status, "HTTP/1.1 431 Request Header Fields Too Large");
    assert!(body.contains("over 16384 bytes"), "{body}");

    let resp = http(addr, &upgrade(&[UPGRADE[0], UPGRADE[1], V13]));
    let (status, body) = status_and_body(&resp);
    assert_eq!(status, "HTTP/1.1 400 Bad Request");
    assert!(body.contains("missing `Sec-WebSocket-Key`"), "{body}");

    let v8 = "Sec-WebSocket-Version: 8";
    let resp = http(addr, &upgrade(&[UPGRADE[0], UPGRADE[1], KEY, v8]));
    let (status, body) = status_and_body(&resp);
    assert_eq!(status, "HTTP/1.1 426 Upgrade Required");
    assert!(resp.contains("\r\nSec-WebSocket-Version: 13\r\n"), "{resp}");
    assert!(body.contains("Sec-WebSocket-Version: 8"), "{body}");

    let resp = http(addr, b"\x16\x03\x01\x02\x00 not http\r\n\r\n");
    let (status, body) = status_and_body(&resp);
    assert_eq!(status, "HTTP/1.1 400 Bad Request");
    assert!(body.contains("malformed HTTP request"), "{body}");

    let resp = http(addr, b"GET /healthz HTTP/1.1\r\n\r\n");
    assert!(resp.starts_with("HTTP/1.1 200 OK\r\n"), "{resp}");
    runtime().block_on(async {
        Client::connect(addr).await;
    });
    let (st, log) = server.terminate();
    assert!(st.success(), "{log}");
}

/// A client that sends half a frame and stalls is closed with 1008 after
/// `--read-timeout-s` (1 s here), not left open.
#[test]
fn a_stalled_half_frame_is_closed_after_the_read_timeout() {
    if common::ctx().is_none() {
        return;
    }
    let mut server = start(&["--read-timeout-s", "1", "--idle-timeout-s", "60"]);
    let addr = server.addr;
    runtime().block_on(async {
        let mut c = Client::connect(addr).await;
        c.ws.get_mut().write_all(&half_frame()).await.unwrap();
        let t = Instant::now();
        let got = tokio::time::timeout(Duration::from_secs(10), c.receive())
            .await
            .expect("a stalled connection is still open after 10 s");
        let waited = t.elapsed().as_secs_f64();
        match got {
            Err(Rejected { close_code, .. }) => assert_eq!(close_code, Some(1008)),
            Ok(r) => panic!("a reply to half a frame: {r:?}"),
        }
        assert!((0.9..5.0).contains(&waited), "closed after {waited} s");
    });
    let (st, log) = server.terminate();
    assert!(st.success(), "{log}");
    assert!(log.contains("1 timed out"), "{log}");
}

/// A connection with no frame closes with 1000 after `--idle-timeout-s`
/// (1.5 s); a ping counts as activity and starts the wait again.
#[test]
fn an_idle_connection_is_closed_after_the_idle_timeout() {
    if common::ctx().is_none() {
        return;
    }
    let mut server = start(&["--idle-timeout-s", "1.5"]);
    let addr = server.addr;
    runtime().block_on(async {
        let mut c = Client::connect(addr).await;
        let t = Instant::now();
        tokio::time::sleep(Duration::from_millis(1000)).await;
        c.ws.send(Message::Ping(vec![1].into())).await.unwrap();
        let got = tokio::time::timeout(Duration::from_secs(10), c.receive())
            .await
            .expect("an idle connection is still open after 10 s");
        let waited = t.elapsed().as_secs_f64();
        match got {
            Err(Rejected { close_code, .. }) => assert_eq!(close_code, Some(1000)),
            Ok(r) => panic!("a reply without a request: {r:?}"),
        }
        // 1 s to the ping, then 1.5 s idle.
        assert!((2.4..6.0).contains(&waited), "closed after {waited} s");
    });
    let (st, log) = server.terminate();
    assert!(st.success(), "{log}");
}

/// With `--max-connections 2`, a third upgrade gets HTTP 503 naming the
/// limit while the two are served; once one closes, a new client is served.
#[test]
fn connections_over_the_cap_get_503_with_the_reason() {
    if common::ctx().is_none() {
        return;
    }
    let mut server = start(&["--max-connections", "2"]);
    let addr = server.addr;
    let cfg = tiny_config();
    let rt = runtime();
    rt.block_on(async {
        let mut a = Client::connect(addr).await;
        let mut b = Client::connect(addr).await;
        let resp = http(addr, &upgrade(&[UPGRADE[0], UPGRADE[1], KEY, V13]));
        let (status, body) = status_and_body(&resp);
        assert_eq!(status, "HTTP/1.1 503 Service Unavailable");
        assert!(
            body.contains("2 WebSocket connections open (--max-connections)"),
            "{body}"
        );
        let obs = Obs::random(&cfg, 5, 1, 0);
        b.infer(obs.to_msg(&cfg)).await.expect("b is served");
        a.ws.close(None).await.unwrap();
        while a.ws.next().await.is_some() {}
        // The slot is released when the server's task ends: retry briefly.
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let (resp, _open) = http_head(addr, &upgrade(&[UPGRADE[0], UPGRADE[1], KEY, V13]));
            if resp.starts_with("HTTP/1.1 101") {
                break;
            }
            assert!(Instant::now() < deadline, "still refused: {resp}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    let (st, log) = server.terminate();
    assert!(st.success(), "{log}");
    assert!(log.contains("1 refused (--max-connections)"), "{log}");
}

/// Run `ewam serve ARGS` to its exit (at most 60 s): (success, stderr, time).
fn serve_exit(args: &[&str]) -> (bool, String, f64) {
    let t = Instant::now();
    let mut child = Command::new(exe())
        .arg("serve")
        .arg("--weights")
        .arg(tiny_weights())
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("ewam serve {args:?} did not exit within 60 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    (out.status.success(), err, t.elapsed().as_secs_f64())
}

/// A port in use or an address that cannot be bound fails at once, naming
/// the address, before the model is loaded and the plans warmed up.
#[test]
fn bind_errors_are_reported_before_the_warm_up() {
    if common::ctx().is_none() {
        return;
    }
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port().to_string();
    for (host, names) in [
        ("127.0.0.1", "Address already in use"),
        ("192.0.2.1", "Cannot assign requested address"),
    ] {
        let (ok, err, secs) = serve_exit(&["--host", host, "--port", &port, "--vl-tokens", "16"]);
        assert!(!ok, "{host}: exit status 0: {err}");
        assert!(
            err.contains(&format!("cannot listen on {host}:{port}: {names}")),
            "{host}: {err}"
        );
        assert!(
            !err.contains("warmed up"),
            "{host}: reported after the warm-up: {err}"
        );
        assert!(secs < 10.0, "{host}: took {secs} s");
    }
    drop(taken);
}

/// `/healthz` answers 503 while the plans warm up (the port is bound
/// first), then 200; a WebSocket client that connects during the warm-up
/// waits and is then served the metadata.
#[test]
fn healthz_is_503_during_the_warm_up_then_200() {
    if common::ctx().is_none() {
        return;
    }
    let mut child = Command::new(exe())
        .arg("serve")
        .arg("--weights")
        .arg(tiny_weights())
        .args(["--port", "0", "--vl-tokens", "16", "--max-batch", "8"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let addr: SocketAddr = loop {
        let line = lines.next().expect("stderr ended").unwrap();
        if let Some(rest) = line.split("bound to ").nth(1) {
            break rest.split(';').next().unwrap().parse().unwrap();
        }
        assert!(
            !line.contains("listening on"),
            "no bound line first: {line}"
        );
    };
    let probe = || http(addr, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
    let first = probe();
    let (status, body) = status_and_body(&first);
    assert_eq!(status, "HTTP/1.1 503 Service Unavailable", "{first}");
    assert_eq!(body, "warming up\n");
    let early = std::thread::spawn(move || {
        runtime().block_on(async {
            let c = Client::connect(addr).await;
            c.metadata.as_map().is_some()
        })
    });
    let deadline = Instant::now() + Duration::from_secs(120);
    let ready = loop {
        let r = probe();
        if !r.starts_with("HTTP/1.1 503") {
            break r;
        }
        assert!(Instant::now() < deadline, "still warming up after 120 s");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(ready.starts_with("HTTP/1.1 200 OK\r\n"), "{ready}");
    assert!(ready.ends_with("\r\n\r\nOK\n"), "{ready}");
    assert!(early.join().unwrap(), "metadata for the early client");
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let rest: Vec<String> = lines.map_while(|l| l.ok()).collect();
    let status = child.wait().unwrap();
    assert!(status.success(), "{}", rest.join("\n"));
    assert!(
        rest.iter().any(|l| l.contains("listening on ws://")),
        "{rest:?}"
    );
}

/// A message whose top-level map has 200,000 keys (inside a raised message
/// limit) is refused by its size at once, not after a quadratic duplicate
/// scan that once took minutes with both cores pinned, and `/healthz`
/// answers while it is being refused.
#[test]
fn a_map_of_200000_keys_is_refused_at_once() {
    if common::ctx().is_none() {
        return;
    }
    let mut server = start(&["--max-message-bytes", "8000000"]);
    let addr = server.addr;
    let entries: Vec<(rmpv::Value, rmpv::Value)> = (0..200_000)
        .map(|i| (rmpv::Value::from(format!("k{i}")), rmpv::Value::from(i)))
        .collect();
    let mut msg = Vec::new();
    rmpv::encode::write_value(&mut msg, &rmpv::Value::Map(entries)).unwrap();
    let health = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(20));
        http(addr, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    });
    let t = Instant::now();
    let rejected = runtime().block_on(async {
        let mut c = Client::connect(addr).await;
        c.infer(msg).await.expect_err("refused")
    });
    let took = t.elapsed();
    eprintln!("a 200,000-key map refused after {took:?}");
    assert!(
        rejected.text.contains("200000 keys") && rejected.text.contains("at most"),
        "{rejected:?}"
    );
    // Today's bound is a size check: seconds would mean per-key work again.
    assert!(took < Duration::from_secs(5), "refused after {took:?}");
    let (status, _) = status_and_body(&health.join().unwrap());
    assert_eq!(status, "HTTP/1.1 200 OK");
    let (st, log) = server.terminate();
    assert!(st.success(), "{log}");
}

/// SIGTERM with stuck clients (one silent, one stalled in the middle of a
/// frame, one that sent a request and never reads): the server still exits
/// 0 well within its grace period, counting them.
#[test]
fn sigterm_with_stuck_clients_exits_promptly() {
    if common::ctx().is_none() {
        return;
    }
    let mut server = start(&["--read-timeout-s", "600", "--idle-timeout-s", "600"]);
    let addr = server.addr;
    let cfg = tiny_config();
    let rt = runtime();
    let (st, log, took) = rt.block_on(async {
        let _silent = Client::connect(addr).await;
        let mut stalled = Client::connect(addr).await;
        stalled.ws.get_mut().write_all(&half_frame()).await.unwrap();
        let mut deaf = Client::connect(addr).await;
        deaf.ws
            .send(Message::binary(Obs::random(&cfg, 5, 1, 0).to_msg(&cfg)))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
        let t = Instant::now();
        let (st, log) = server.terminate();
        (st, log, t.elapsed())
    });
    assert!(st.success(), "{log}");
    assert!(
        took < Duration::from_secs(20),
        "exited after {took:?}\n{log}"
    );
    assert!(log.contains("3 connections"), "{log}");
}
