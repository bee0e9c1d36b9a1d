//! A fleet of `ewam serve` replicas behind a real load balancer: two
//! replicas and Debian's nginx (`tools/nginx-fleet.conf`, the configuration
//! docs/DEPLOY.md explains) on loopback, driven through nginx by several
//! openpi clients at once (`tools/fleet_client.py` with `.venv-openpi`).
//! Every reply is checked bit for bit against the same observation run alone
//! (`Engine::run`, batch 1); one replica is SIGKILLed mid-run, while clients
//! hold connections to it, and the clients that reconnect are served by the
//! other, still exactly.
//!
//! Needs `nginx` and `.venv-openpi` (both from tools/setup.sh): without them
//! it skips with a message, except under `CI=true`, where it fails.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use ewam::models::ewam::call::CallOptions;
use ewam::models::ewam::{Config, WeightFile};
use ewam::Engine;

use common::files::{self, tiny_weights};
use common::serve::{Obs, ServerProcess};

const STEPS: usize = 3;
const CLIENTS: usize = 4;
/// Observations per client before the kill, and after it.
const BEFORE: usize = 3;
const AFTER: usize = 3;
/// The longest wait for one line of the driver.
const DRIVER_WAIT: Duration = Duration::from_secs(120);

const TEMPLATE: &str = include_str!("../tools/nginx-fleet.conf");

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `nginx` on PATH or Debian's /usr/sbin/nginx (root's PATH only has it).
fn nginx_binary() -> Option<PathBuf> {
    let on_path = std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
        .unwrap_or_default();
    on_path
        .into_iter()
        .chain([PathBuf::from("/usr/sbin")])
        .map(|d| d.join("nginx"))
        .find(|p| p.is_file())
}

/// .venv-openpi's python, when it can import openpi's client.
fn openpi_python() -> Option<PathBuf> {
    let python = root().join(".venv-openpi/bin/python");
    let ok = Command::new(&python)
        .args(["-c", "import openpi_client.websocket_client_policy"])
        .status()
        .is_ok_and(|s| s.success());
    ok.then_some(python)
}

/// `GET /healthz` with a plain HTTP/1.0 request: the status code.
fn healthz(addr: SocketAddr) -> Option<u16> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(2)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    s.write_all(b"GET /healthz HTTP/1.0\r\nHost: fleet\r\n\r\n")
        .ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    text.split_whitespace().nth(1)?.parse().ok()
}

/// Poll `/healthz` until it answers 200 (a replica that listens before its
/// warm-up ends answers 503 until then).
fn wait_ready(addr: SocketAddr, what: &str, log: impl Fn() -> String) {
    let deadline = Instant::now() + Duration::from_secs(120);
    while healthz(addr) != Some(200) {
        assert!(
            Instant::now() < deadline,
            "{what} at {addr} never answered /healthz with 200:\n{}",
            log()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The nginx process (SIGKILL on drop: one process, `master_process off`).
struct Nginx {
    child: Child,
    addr: SocketAddr,
    prefix: PathBuf,
}

impl Nginx {
    /// nginx with the template on a free loopback port in front of
    /// `replicas` (tried again on another port if that one was taken).
    fn start(binary: &Path, prefix: &Path, replicas: &[SocketAddr]) -> Nginx {
        std::fs::create_dir_all(prefix.join("tmp")).unwrap();
        let servers: Vec<String> = replicas
            .iter()
            .map(|a| format!("        server {a} max_fails=1 fail_timeout=10s;"))
            .collect();
        for _ in 0..3 {
            let port = TcpListener::bind("127.0.0.1:0")
                .unwrap()
                .local_addr()
                .unwrap()
                .port();
            let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
            let conf = TEMPLATE
                .replace("@PREFIX@", prefix.to_str().unwrap())
                .replace("@LISTEN@", &addr.to_string())
                .replace("@SERVERS@", &servers.join("\n"));
            let path = prefix.join("nginx.conf");
            std::fs::write(&path, conf).unwrap();
            let child = Command::new(binary)
                .arg("-p")
                .arg(prefix)
                .arg("-c")
                .arg(&path)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .expect("spawn nginx");
            let mut lb = Nginx {
                child,
                addr,
                prefix: prefix.to_path_buf(),
            };
            if lb.wait_listening() {
                return lb;
            }
        }
        panic!("nginx did not start:\n{}", error_log(prefix));
    }

    /// Whether nginx answers `/healthz` (through a replica) with 200; false
    /// if it exited (a taken port).
    fn wait_listening(&mut self) -> bool {
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            if self.child.try_wait().unwrap().is_some() {
                return false;
            }
            if healthz(self.addr) == Some(200) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        false
    }
}

impl Drop for Nginx {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn error_log(prefix: &Path) -> String {
    std::fs::read_to_string(prefix.join("error.log")).unwrap_or_default()
}

/// The test's observations: per client, `BEFORE + AFTER` of them, with every
/// variant of optional inputs and wire dtypes and several VL lengths.
fn observations(cfg: &Config) -> Vec<Vec<Obs>> {
    (0..CLIENTS)
        .map(|c| {
            (0..BEFORE + AFTER)
                .map(|i| {
                    let k = c * (BEFORE + AFTER) + i;
                    Obs::random(cfg, [16, 9, 4, 12, 1][k % 5], 900 + k as u64, k)
                })
                .collect()
        })
        .collect()
}

/// The driver process and its stdout, line by line (with a time limit).
struct Driver {
    child: Child,
    lines: mpsc::Receiver<String>,
}

impl Driver {
    fn start(python: &Path, lb: SocketAddr, cases: &Path) -> Driver {
        let mut child = Command::new(python)
            .arg(root().join("tools/fleet_client.py"))
            .arg(lb.ip().to_string())
            .arg(lb.port().to_string())
            .arg(cases)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn tools/fleet_client.py");
        let (tx, lines) = mpsc::channel();
        let out = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Driver { child, lines }
    }

    /// The next JSON line, or a panic with the driver's stderr and `context`.
    fn next(&mut self, context: &dyn Fn() -> String) -> serde_json::Value {
        match self.lines.recv_timeout(DRIVER_WAIT) {
            Ok(line) => serde_json::from_str(&line)
                .unwrap_or_else(|e| panic!("driver line is not JSON ({e}): {line}")),
            Err(_) => {
                let _ = self.child.kill();
                let mut err = String::new();
                if let Some(mut e) = self.child.stderr.take() {
                    let _ = e.read_to_string(&mut err);
                }
                panic!("the driver stopped early:\n{err}\n{}", context());
            }
        }
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn hex_f32(hex: &str) -> Vec<f32> {
    let bytes: Vec<u8> = (0..hex.len() / 2)
        .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap())
        .collect();
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// The replica that served a connection: the last address nginx tried.
fn served_by(conn: &serde_json::Value) -> String {
    let tried = conn["upstream"].as_str().unwrap();
    tried.rsplit(", ").next().unwrap().trim().to_string()
}

/// Every reply against the same observation run alone (`Engine::run`,
/// batch 1, unpadded): actions and phase bit for bit.
fn check_replies(result: &serde_json::Value, obs: &[Vec<Obs>]) {
    let file = WeightFile::open(tiny_weights()).unwrap();
    let engine = Engine::new(ewam::Context::new().unwrap(), &file, false).unwrap();
    let call = CallOptions {
        steps: STEPS,
        ..Default::default()
    };
    let replies = result["replies"].as_array().unwrap();
    assert_eq!(replies.len(), CLIENTS * (BEFORE + AFTER), "one reply each");
    for r in replies {
        let (c, i) = (
            r["client"].as_u64().unwrap() as usize,
            r["index"].as_u64().unwrap() as usize,
        );
        let want = engine
            .run(&obs[c][i].to_inputs(engine.config()), &call)
            .unwrap();
        assert_eq!(
            r["shape"],
            serde_json::json!([16, 16]),
            "client {c} obs {i}"
        );
        assert_eq!(
            bits(&hex_f32(r["actions_hex"].as_str().unwrap())),
            bits(&want.action),
            "client {c} obs {i}: actions differ from the observation alone"
        );
        assert_eq!(
            (r["phase"].as_f64().unwrap() as f32).to_bits(),
            want.phase[0].to_bits(),
            "client {c} obs {i}: phase"
        );
    }
}

/// The kill's effect: the clients whose connection was on the killed replica
/// each lost it once, reconnected, and from then on every connection and
/// every reply came from the survivor.
fn check_failover(result: &serde_json::Value, killed: SocketAddr, survivor: SocketAddr) {
    let conns = result["connections"].as_array().unwrap();
    let mut on_killed: Vec<u64> = conns
        .iter()
        .filter(|c| c["phase"] == 1 && served_by(c) == killed.to_string())
        .map(|c| c["client"].as_u64().unwrap())
        .collect();
    on_killed.sort_unstable();
    let drops = result["drops"].as_array().unwrap();
    let mut dropped: Vec<u64> = drops
        .iter()
        .map(|d| d["client"].as_u64().unwrap())
        .collect();
    dropped.sort_unstable();
    assert_eq!(
        dropped, on_killed,
        "exactly the clients on the killed replica lose their connection, once: {drops:?}"
    );
    for d in drops {
        assert_eq!(
            d["index"], BEFORE as u64,
            "dropped at the first send after the kill: {d}"
        );
    }
    let after: Vec<&serde_json::Value> = conns.iter().filter(|c| c["phase"] == 2).collect();
    assert_eq!(
        after.len(),
        on_killed.len(),
        "one reconnection per dropped client: {conns:?}"
    );
    for c in &after {
        assert_eq!(served_by(c), survivor.to_string(), "a reconnection: {c}");
    }
    for r in result["replies"].as_array().unwrap() {
        if r["index"].as_u64().unwrap() >= BEFORE as u64 {
            let conn = &conns[r["connection"].as_u64().unwrap() as usize];
            assert_eq!(
                served_by(conn),
                survivor.to_string(),
                "after the kill: {r} on {conn}"
            );
        }
    }
}

/// Two replicas behind nginx, four openpi clients: balanced over both,
/// exact replies, one replica SIGKILLed mid-run, reconnections served by the
/// other (nginx skips the dead one), replies still exact, `/healthz` through
/// nginx still 200.
#[test]
fn fleet_behind_nginx_survives_a_replica_kill() {
    if common::ctx().is_none() {
        return;
    }
    let Some(nginx) = nginx_binary() else {
        common::skip("no nginx binary (tools/setup.sh installs Debian's nginx)");
        return;
    };
    let Some(python) = openpi_python() else {
        common::skip(".venv-openpi cannot import openpi_client (run tools/setup.sh)");
        return;
    };
    let args = [
        "--steps",
        "3",
        "--max-batch",
        "2",
        "--batch-window-ms",
        "2",
        "--vl-tokens",
        "16",
    ];
    let exe = env!("CARGO_BIN_EXE_ewam");
    let (mut a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| ServerProcess::start(exe, &tiny_weights(), &args));
        let b = s.spawn(|| ServerProcess::start(exe, &tiny_weights(), &args));
        (a.join().unwrap(), b.join().unwrap())
    });
    wait_ready(a.addr, "replica a", || a.log());
    wait_ready(b.addr, "replica b", || b.log());
    let dir = files::scratch("fleet");
    let lb = Nginx::start(&nginx, &dir.join("nginx"), &[a.addr, b.addr]);

    let cfg = WeightFile::open(tiny_weights()).unwrap().config().clone();
    let obs = observations(&cfg);
    let cases = serde_json::json!({
        "clients": obs.iter().map(|l| l.iter().map(|o| o.to_json(&cfg)).collect::<Vec<_>>()).collect::<Vec<_>>(),
        "split": BEFORE,
    });
    let cases_path = dir.join("cases.json");
    std::fs::write(&cases_path, serde_json::to_vec(&cases).unwrap()).unwrap();
    let (a_addr, b_addr) = (a.addr, b.addr);
    let context = || {
        format!(
            "nginx error.log:\n{}\nreplica b:\n{}",
            error_log(&lb.prefix),
            b.log()
        )
    };

    let mut driver = Driver::start(&python, lb.addr, &cases_path);
    let phase1 = driver.next(&context);
    assert_eq!(phase1["event"], "phase1", "{phase1}");
    let served: Vec<String> = phase1["connections"]
        .as_array()
        .unwrap()
        .iter()
        .map(served_by)
        .collect();
    assert_eq!(served.len(), CLIENTS, "{phase1}");
    for r in [a_addr, b_addr] {
        assert!(
            served.contains(&r.to_string()),
            "least_conn spreads {CLIENTS} clients over both replicas: {served:?}"
        );
    }

    // Mid-run: every client holds an open connection; replica a goes away.
    a.child.kill().unwrap();
    a.child.wait().unwrap();
    let stdin = driver.child.stdin.as_mut().unwrap();
    stdin.write_all(b"go\n").unwrap();
    stdin.flush().unwrap();
    let result = driver.next(&context);
    let status = driver.child.wait().unwrap();
    assert!(status.success(), "driver: {}", result["errors"]);
    assert_eq!(result["errors"], serde_json::json!([]));
    assert_eq!(result["metadata"]["server"], "ewam-wgpu");

    check_replies(&result, &obs);
    check_failover(&result, a_addr, b_addr);
    assert_eq!(
        healthz(lb.addr),
        Some(200),
        "/healthz through nginx after the kill"
    );
    assert!(
        healthz(a_addr).is_none(),
        "the killed replica no longer answers"
    );
}

/// docs/DEPLOY.md shows the balancer part of the configuration this test
/// runs, verbatim up to indentation, each stretch between the placeholder
/// lines (so the documented setup is the tested one).
#[test]
fn deploy_doc_shows_the_tested_balancer_config() {
    let norm = |t: &str| t.lines().map(str::trim).collect::<Vec<_>>().join("\n");
    let begin = TEMPLATE.find("# --- balancer: begin ---").unwrap();
    let end = TEMPLATE.find("# --- balancer: end ---").unwrap();
    let doc = norm(&std::fs::read_to_string(root().join("docs/DEPLOY.md")).unwrap());
    let part: Vec<&str> = TEMPLATE[begin..end].lines().skip(1).collect();
    for stretch in part.split(|l| l.contains('@')) {
        let text = norm(&stretch.join("\n"));
        assert!(
            doc.contains(&text),
            "docs/DEPLOY.md lacks this part of tools/nginx-fleet.conf:\n{text}"
        );
    }
}
