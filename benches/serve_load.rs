//! Load benchmark of `ewam serve` (not a test): N concurrent loopback clients
//! for a bounded time per configuration, each sending its next observation as
//! soon as the previous reply arrives; prints requests/s, p50/p99 latency
//! (client-side, send to reply decoded), the mean batch size per call (whole
//! run) and the mean server-side queue and GPU times per request, for each
//! batch window.
//!
//! ```sh
//! cargo bench --bench serve_load -- [--weights FILE] [--clients 1,8] [--windows 0,2,5]
//!     [--seconds 5] [--steps 5] [--max-batch 8] [--vl-tokens 16]
//! ```
//!
//! Default model: the `tiny-isolated` fixture. The server runs in this
//! process (its own runtime and GPU worker thread, as `ewam serve`); the
//! clients run on a separate 2-thread runtime over loopback TCP.

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use ewam::models::ewam::WeightFile;
use ewam::serve::{ServeOptions, Server};
use ewam::Engine;

use common::serve::{Client, Obs};

struct Args {
    weights: PathBuf,
    clients: Vec<usize>,
    windows: Vec<f64>,
    seconds: f64,
    steps: usize,
    max_batch: usize,
    vl_tokens: usize,
}

fn list<T: std::str::FromStr>(s: &str) -> Vec<T> {
    s.split(',')
        .map(|x| {
            x.trim()
                .parse()
                .unwrap_or_else(|_| panic!("bad list item `{x}`"))
        })
        .collect()
}

fn args() -> Args {
    let mut a = Args {
        weights: common::files::tiny_weights(),
        clients: vec![1, 8],
        windows: vec![0.0, 2.0, 5.0],
        seconds: 5.0,
        steps: 5,
        max_batch: 8,
        vl_tokens: 16,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--bench" {
            continue; // cargo bench passes it
        }
        let mut val = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--weights" => a.weights = PathBuf::from(val()),
            "--clients" => a.clients = list(&val()),
            "--windows" => a.windows = list(&val()),
            "--seconds" => a.seconds = val().parse().unwrap(),
            "--steps" => a.steps = val().parse().unwrap(),
            "--max-batch" => a.max_batch = val().parse().unwrap(),
            "--vl-tokens" => a.vl_tokens = val().parse().unwrap(),
            other => panic!("unknown flag {other}"),
        }
    }
    a
}

struct Run {
    latencies_ms: Vec<f64>,
    queue_ms: Vec<f64>,
    gpu_ms: Vec<f64>,
    elapsed: f64,
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i]
}

fn mean<T: Copy + Into<f64>>(v: &[T]) -> f64 {
    v.iter().map(|&x| x.into()).sum::<f64>() / v.len().max(1) as f64
}

fn main() {
    let a = args();
    let file = WeightFile::open(&a.weights).expect("weights");
    let cfg = file.config().clone();
    let n_max = a.vl_tokens;
    println!(
        "serve_load: {} ({} blocks), {} steps, max batch {}, VL padded to {}, {:.1} s per configuration",
        a.weights.display(),
        cfg.layers,
        a.steps,
        a.max_batch,
        n_max,
        a.seconds
    );
    let mut adapter = String::new();
    let mut rows = Vec::new();
    for &clients in &a.clients {
        for &window in &a.windows {
            let ctx = ewam::Context::new().expect("adapter");
            adapter = ctx.describe();
            let engine = Engine::new(ctx, &file, false).expect("engine");
            let opts = ServeOptions {
                port: 0,
                steps: a.steps,
                max_batch: a.max_batch,
                batch_window: Duration::from_secs_f64(window / 1e3),
                vl_tokens: n_max,
                ..Default::default()
            };
            let server = Server::start(engine, &opts, false).expect("server");
            let addr = server.local_addr();
            // Each client cycles through its own 4 observations.
            let msgs: Vec<Vec<Vec<u8>>> = (0..clients)
                .map(|c| {
                    (0..4)
                        .map(|r| {
                            let n = 1 + (c * 7 + r * 5) % n_max;
                            Obs::random(&cfg, n, (c * 10 + r) as u64, c + r).to_msg(&cfg)
                        })
                        .collect()
                })
                .collect();
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .unwrap();
            let seconds = a.seconds;
            let run = rt.block_on(async move {
                let start = Instant::now();
                let warm_until = start + Duration::from_secs_f64(0.5);
                let end = warm_until + Duration::from_secs_f64(seconds);
                let tasks: Vec<_> = msgs
                    .into_iter()
                    .map(|list| {
                        tokio::spawn(async move {
                            let mut c = Client::connect(addr).await;
                            let mut out = Vec::new();
                            let mut i = 0;
                            loop {
                                let t0 = Instant::now();
                                if t0 >= end {
                                    break;
                                }
                                let r = c.infer(list[i % list.len()].clone()).await.expect("reply");
                                i += 1;
                                if t0 >= warm_until {
                                    out.push((t0.elapsed().as_secs_f64() * 1e3, r));
                                }
                            }
                            out
                        })
                    })
                    .collect();
                let mut run = Run {
                    latencies_ms: vec![],
                    queue_ms: vec![],
                    gpu_ms: vec![],
                    elapsed: 0.0,
                };
                for t in tasks {
                    for (lat, r) in t.await.unwrap() {
                        run.latencies_ms.push(lat);
                        run.queue_ms.push(r.queue_ms);
                        run.gpu_ms.push(r.gpu_ms);
                    }
                }
                run.elapsed = (Instant::now() - warm_until).as_secs_f64();
                run
            });
            let summary = server.shutdown();
            let mut lat = run.latencies_ms.clone();
            lat.sort_by(|x, y| x.partial_cmp(y).unwrap());
            let row = format!(
                "{:>9.1} {:>7} {:>8} {:>9.1} {:>8.1} {:>8.1} {:>10.2} {:>9.1} {:>8.1}",
                window,
                clients,
                lat.len(),
                lat.len() as f64 / run.elapsed,
                pct(&lat, 0.5),
                pct(&lat, 0.99),
                summary.requests as f64 / summary.calls.max(1) as f64,
                mean(&run.queue_ms),
                mean(&run.gpu_ms),
            );
            eprintln!("  server: {summary}");
            println!("{row}");
            rows.push(row);
        }
    }
    println!("\nadapter: {adapter}");
    println!(
        "{:>9} {:>7} {:>8} {:>9} {:>8} {:>8} {:>10} {:>9} {:>8}",
        "window_ms",
        "clients",
        "requests",
        "req/s",
        "p50_ms",
        "p99_ms",
        "mean_batch",
        "queue_ms",
        "gpu_ms"
    );
    for r in rows {
        println!("{r}");
    }
}
