//! `ewam probe`: its files against the model's telemetry (through the real
//! binary), the enrichment formula on hand-made numbers, the pictures, an
//! intervention that leaves only action keys, and bad input.

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use ewam::analysis::plot;
use ewam::analysis::routing::{crossover, enrichment, key_counts, pearson, visible_keys, Routing};
use ewam::kernels::Dtype;
use ewam::models::ewam::call::{CallOptions, Intervention};
use ewam::models::ewam::io::Inputs;
use ewam::models::ewam::{Config, WeightFile};
use ewam::Context;
use ewam::Engine;
use serde_json::Value;

use common::files;

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_ewam")
}

/// `ewam --precision f32 probe ARGS` (the precision of `Context::new`, which
/// the in-process calls compared with use, on any adapter).
fn probe(args: &[&str]) -> Output {
    common::command(exe())
        .args(["--precision", "f32", "probe"])
        .args(args)
        .output()
        .unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Tiny random weights and a batch of 2 synthetic samples (VL lengths 7 and 6).
fn tiny_files(dir: &Path) -> (Config, PathBuf, PathBuf) {
    let cfg = Config::tiny();
    let w = dir.join("weights.safetensors");
    ewam::models::ewam::init_weights(&cfg, 11, Dtype::F32, &w, false).unwrap();
    let i = dir.join("inputs.safetensors");
    Inputs::synthetic(&cfg, 2, 7, 11).write(&i, &cfg).unwrap();
    (cfg, w, i)
}

/// Parse `allocation.csv` into rows of (sample, step, block, source, keys,
/// total, hidden, R, E).
type CsvRow = (
    usize,
    usize,
    usize,
    String,
    usize,
    usize,
    bool,
    f32,
    Option<f64>,
);

fn read_csv(p: &Path) -> Vec<CsvRow> {
    let text = std::fs::read_to_string(p).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "sample,step,block,source,keys,total_keys,hidden,R,E"
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 9, "{l}");
            (
                f[0].parse().unwrap(),
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
                f[3].to_string(),
                f[4].parse().unwrap(),
                f[5].parse().unwrap(),
                f[6] == "1",
                f[7].parse().unwrap(),
                (!f[8].is_empty()).then(|| f[8].parse().unwrap()),
            )
        })
        .collect()
}

fn read_json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

/// `[B][steps][layers][5]` of a JSON array as flat f32.
fn flat_f32(v: &Value) -> Vec<f32> {
    let mut out = Vec::new();
    fn walk(v: &Value, out: &mut Vec<f32>) {
        match v {
            Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            Value::Number(n) => out.push(n.as_f64().unwrap() as f32),
            other => panic!("unexpected {other}"),
        }
    }
    walk(v, &mut out);
    out
}

/// Width and height from a PNG, decoded with the `png` crate.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut r = dec.read_info().expect("a valid PNG header");
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).expect("a decodable PNG frame");
    (info.width, info.height)
}

/// Decoded RGB pixels of a PNG.
fn png_pixels(bytes: &[u8]) -> Vec<u8> {
    let mut r = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    buf
}

/// The probe's files equal the telemetry of the same calls made in this
/// process (GPU calls are bit-identical run to run), the enrichment column
/// follows from R and the key columns, the pictures have the sizes the plot
/// module states, and hiding every source but action in every block puts
/// allocation 1.0 on action. A later probe without `--intervene` removes
/// the intervened files.
#[test]
fn probe_files_equal_the_telemetry() {
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("probe_files");
    let (cfg, w, i) = tiny_files(&dir);
    let out = dir.join("out");
    let last = cfg.layers - 1;
    let everything = format!("vl,video@0-{last}");
    let st = probe(&[
        "--weights",
        s(&w),
        "--inputs",
        s(&i),
        "--steps",
        "3",
        "--out",
        s(&out),
        "--stages",
        "0-1,2",
        "--intervene",
        &everything,
    ]);
    let stdout = String::from_utf8_lossy(&st.stdout);
    assert!(
        st.status.success(),
        "{}\n{stdout}",
        String::from_utf8_lossy(&st.stderr)
    );
    eprintln!("{stdout}");
    assert!(stdout.contains("blocks 0-1") && stdout.contains("stability"));

    // The same calls in-process.
    let file = WeightFile::open(&w).unwrap();
    let engine = Engine::new(Context::new().unwrap(), &file, false).unwrap();
    let inputs = Inputs::read(&i, &cfg, 0).unwrap();
    let base_call = CallOptions {
        steps: 3,
        telemetry: true,
        ..Default::default()
    };
    let iv = vec![Intervention::parse(&everything, cfg.layers).unwrap()];
    let iv_call = CallOptions {
        interventions: iv.clone(),
        ..base_call.clone()
    };
    let base = engine.run(&inputs, &base_call).unwrap();
    let other = engine.run(&inputs, &iv_call).unwrap();
    let keys = key_counts(&cfg, &inputs);
    // tiny: 6 tokens a frame, 1 condition and 2 future frames, 1 + 16 + 2
    // action-stream tokens; VL lengths 7 and 6, the first 3 image tokens.
    assert_eq!(keys[0], [4, 3, 6, 12, 19]);
    assert_eq!(keys[1], [3, 3, 6, 12, 19]);

    for (name, outputs, ivs) in [
        ("allocation", &base, &[][..]),
        ("allocation-intervened", &other, &iv[..]),
    ] {
        let telemetry = outputs.allocation.as_ref().unwrap();
        let routing = Routing::new(telemetry.clone(), 3, cfg.layers, keys.clone(), ivs).unwrap();
        // CSV: every value, in (sample, step, block, source) order.
        let rows = read_csv(&out.join(format!("{name}.csv")));
        assert_eq!(rows.len(), telemetry.len(), "{name}.csv rows");
        for (k, (row, &t)) in rows.iter().zip(telemetry).enumerate() {
            let (b, j, l, m) = (
                k / (3 * cfg.layers * 5),
                k / (cfg.layers * 5) % 3,
                k / 5 % cfg.layers,
                k % 5,
            );
            assert_eq!((row.0, row.1, row.2), (b, j, l), "{name}.csv row {k}");
            assert_eq!(row.3, ewam::models::ewam::call::Source::ALL[m].name());
            assert_eq!(row.7, t, "{name}.csv R at row {k}");
            let vis = visible_keys(&keys[b], &routing.hidden[l]);
            assert_eq!(row.4, vis[m]);
            assert_eq!(row.5, vis.iter().sum::<usize>());
            assert_eq!(row.6, routing.hidden[l][m]);
            match row.8 {
                Some(e) => {
                    let want = t as f64 / (vis[m] as f64 / row.5 as f64);
                    assert!(
                        (e - want).abs() <= 1e-12 * want.abs().max(1.0),
                        "{name} E row {k}"
                    );
                }
                None => assert_eq!(vis[m], 0, "{name}: E missing at row {k}"),
            }
        }
        // JSON: the same values, and the summaries the library derives.
        let j = read_json(&out.join(format!("{name}.json")));
        assert_eq!(
            &flat_f32(&j["allocation"]),
            telemetry,
            "{name}.json allocation"
        );
        assert_eq!(j["steps"], 3);
        assert_eq!(j["batch"], 2);
        // Derived f64 values: serde_json's default float parsing may be one
        // ulp off the shortest text it wrote.
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1e-3);
        let blocks = routing.blocks();
        for (l, row) in blocks.iter().enumerate() {
            for m in 0..5 {
                let v = j["blocks"][l][m].as_f64().unwrap();
                assert!(
                    close(v, row[m]),
                    "{name}.json blocks[{l}][{m}] {v} vs {}",
                    row[m]
                );
            }
        }
        let stages = j["stages"].as_array().unwrap();
        assert_eq!(
            stages
                .iter()
                .map(|s| s["name"].as_str().unwrap())
                .collect::<Vec<_>>(),
            [
                "shallow (0-0)",
                "intermediate (1-1)",
                "deep (2-2)",
                "blocks 0-1",
                "blocks 2-2"
            ]
        );
        let stab = routing.stability();
        assert!(close(
            j["stability"]["mean_pearson"].as_f64().unwrap(),
            stab.mean.unwrap()
        ));
    }

    // Only action keys visible: all of every row's mass on action, E = 1.
    let j = read_json(&out.join("allocation-intervened.json"));
    let a = flat_f32(&j["allocation"]);
    for row in a.chunks_exact(5) {
        assert!((row[4] - 1.0).abs() < 1e-6, "action allocation {row:?}");
        assert!(row[..4].iter().all(|&x| x == 0.0), "hidden mass {row:?}");
    }
    for e in j["enrichment"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|s| s.as_array().unwrap())
    {
        for block in e.as_array().unwrap() {
            let b = block.as_array().unwrap();
            assert!(b[..4].iter().all(Value::is_null), "{b:?}");
            assert!((b[4].as_f64().unwrap() - 1.0).abs() < 1e-6, "{b:?}");
        }
    }
    let ch = j["action_change"].as_array().unwrap();
    assert_eq!(ch.len(), 2);
    for c in ch {
        assert!(
            c["l2"].as_f64().unwrap() > 0.0,
            "hiding VL and video changed nothing: {c}"
        );
    }
    assert!(stdout.contains("L2 change"), "no before/after action table");

    // The pictures: valid PNGs of the stated sizes.
    assert_eq!(
        png_size(&std::fs::read(out.join("routing.png")).unwrap()),
        plot::routing_size(cfg.layers)
    );
    assert_eq!(
        png_size(&std::fs::read(out.join("routing-intervened.png")).unwrap()),
        plot::routing_size(cfg.layers)
    );
    assert_eq!(
        png_size(&std::fs::read(out.join("handoff.png")).unwrap()),
        plot::HANDOFF_SIZE
    );

    // A probe without --intervene into the same folder leaves no stale
    // intervened files (replacing the earlier probe's needs --force).
    let st = probe(&[
        "--weights",
        s(&w),
        "--inputs",
        s(&i),
        "--steps",
        "1",
        "--out",
        s(&out),
        "--force",
    ]);
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    for f in ewam::analysis::probe::INTERVENED_FILES {
        assert!(!out.join(f).exists(), "stale {f}");
    }
    let j = read_json(&out.join("allocation.json"));
    assert_eq!(j["steps"], 1);
    assert!(
        j["stability"]["mean_pearson"].is_null(),
        "one step has no pair"
    );
}

/// `E = R / (|K_m| / |K|)` on numbers worked out by hand.
#[test]
fn enrichment_formula_on_hand_made_numbers() {
    // 10 text, 20 image, 30 condition, 30 future, 10 action keys: |K| = 100.
    let keys = [10, 20, 30, 30, 10];
    let r = [0.2, 0.1, 0.3, 0.3, 0.1];
    let e = enrichment(&r, &keys);
    // Columns: VL, video, action, vl_text, vl_image, condition, future, action.
    let want = [
        0.3 / 0.3,
        0.6 / 0.6,
        0.1 / 0.1,
        0.2 / 0.1,
        0.1 / 0.2,
        0.3 / 0.3,
        0.3 / 0.3,
        0.1 / 0.1,
    ];
    for (c, (got, want)) in e.iter().zip(want).enumerate() {
        assert!(
            (got.unwrap() - want).abs() < 1e-12,
            "column {c}: {got:?} vs {want}"
        );
    }
    // Future hidden: |K| drops to 70, future has no visible key (E undefined).
    let vis = visible_keys(&keys, &[false, false, false, true, false]);
    assert_eq!(vis, [10, 20, 30, 0, 10]);
    let r = [0.4, 0.1, 0.3, 0.0, 0.2];
    let e = enrichment(&r, &vis);
    assert!((e[3].unwrap() - 0.4 / (10.0 / 70.0)).abs() < 1e-12);
    assert!(
        (e[1].unwrap() - 0.3 / (30.0 / 70.0)).abs() < 1e-12,
        "video = condition only"
    );
    assert_eq!(e[6], None);
    // Nothing visible: nothing defined.
    assert_eq!(enrichment(&[0.0; 5], &[0; 5]), [None; 8]);

    // Key counts from the inputs: valid VL tokens split by the image mask.
    let cfg = Config::tiny();
    let mut inp = Inputs::synthetic(&cfg, 3, 8, 1);
    // Sample 0: 8 valid tokens, 0..4 image (synthetic), token 7 made image too.
    inp.vl_image_mask[7] = 1;
    let k = key_counts(&cfg, &inp);
    assert_eq!(k[0], [3, 5, 6, 12, 19]);
    // Sample 1 has 7 valid tokens, 3 image; sample 2 has 6, 3 image.
    assert_eq!(k[1], [4, 3, 6, 12, 19]);
    assert_eq!(k[2], [3, 3, 6, 12, 19]);
    // A padded token marked as image is not a key.
    inp.vl_image_mask[8 + 7] = 1;
    assert_eq!(key_counts(&cfg, &inp)[1], [4, 3, 6, 12, 19]);

    // Stage enrichment: per sample over steps and blocks, then over samples.
    // B = 2, steps = 1, layers = 2, no intervention.
    let alloc = vec![
        0.1, 0.2, 0.3, 0.3, 0.1, // sample 0 block 0
        0.2, 0.2, 0.2, 0.2, 0.2, // sample 0 block 1
        0.0, 0.5, 0.0, 0.0, 0.5, // sample 1 block 0
        0.0, 0.0, 0.0, 0.0, 1.0, // sample 1 block 1
    ];
    let keys = vec![[10, 20, 30, 30, 10], [0, 50, 0, 0, 50]];
    let r = Routing::new(alloc, 1, 2, keys, &[]).unwrap();
    let all = r.enrichment_over(0, 1);
    // vl_text: sample 0 only (sample 1 has no text keys): mean(1.0, 2.0).
    assert!((all[3].unwrap() - 1.5).abs() < 1e-6, "{all:?}");
    // action: sample 0 mean(1, 2) = 1.5, sample 1 mean(1, 2) = 1.5.
    assert!((all[7].unwrap() - 1.5).abs() < 1e-6, "{all:?}");
    // The stage allocation is the plain mean over samples then blocks.
    let st = ewam::analysis::routing::Stage {
        name: "all".into(),
        first: 0,
        last: 1,
    };
    let a = r.stage_allocation(&st);
    assert!((a[2] - (0.1 + 0.2 + 0.5 + 1.0) / 4.0).abs() < 1e-6);
}

/// Crossover and stability definitions on hand-made curves.
#[test]
fn crossover_and_stability_definitions() {
    let c = |v: &[f64]| crossover(&v.iter().map(|&x| Some(x)).collect::<Vec<_>>());
    // An isolated positive block is no crossover; three in a row are.
    let x = c(&[0.1, -0.2, -0.1, 0.05, 0.2, 0.1, -0.01, 0.3]).unwrap();
    assert_eq!(x.block, 3);
    assert!((x.persistence - 4.0 / 5.0).abs() < 1e-12);
    assert_eq!(c(&[-0.1, 0.2, 0.2, -0.1, 0.3]), None);
    assert_eq!(
        c(&[0.1, 0.1]).unwrap().block,
        0,
        "short models need every block"
    );
    assert!(pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]).unwrap() > 1.0 - 1e-12);
    assert!(pearson(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]).unwrap() < -1.0 + 1e-12);
    assert_eq!(pearson(&[1.0, 1.0], &[0.0, 1.0]), None);
    // Two steps with identical profiles and one reversed step.
    let p0 = [0.5, 0.1, 0.1, 0.1, 0.2];
    let p1 = [0.2, 0.1, 0.1, 0.1, 0.5];
    let alloc: Vec<f32> = [p0, p0, p1].iter().flatten().map(|&x| x as f32).collect();
    let r = Routing::new(alloc, 3, 1, vec![[1; 5]], &[]).unwrap();
    let st = r.stability();
    assert_eq!(st.pairs, 3);
    let r01 = 1.0;
    let r02 = pearson(&p0, &p1).unwrap();
    assert!(
        (st.mean.unwrap() - (r01 + 2.0 * r02) / 3.0).abs() < 1e-6,
        "{st:?}"
    );
    assert!((st.min.unwrap() - r02).abs() < 1e-6);
}

/// The pictures are valid PNGs of the stated size, and change when the data
/// (or only a text label) changes: the embedded font draws glyphs.
#[test]
fn pictures_are_pngs_that_follow_the_data() {
    let layers = 6;
    let blocks: Vec<[f64; 5]> = (0..layers)
        .map(|l| {
            let t = l as f64 / (layers - 1) as f64;
            [
                0.4 * (1.0 - t),
                0.3 * (1.0 - t),
                0.1,
                0.1 + 0.3 * t,
                0.1 + 0.4 * t,
            ]
        })
        .collect();
    let a = plot::routing_png(&blocks, &[], "title", "sub").unwrap();
    assert_eq!(&a[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(png_size(&a), plot::routing_size(layers));
    let mut other = blocks.clone();
    other[2] = [0.0, 0.0, 0.0, 0.0, 1.0];
    let b = plot::routing_png(&other, &[], "title", "sub").unwrap();
    assert_ne!(png_pixels(&a), png_pixels(&b), "heatmap ignores its data");
    let t = plot::routing_png(&blocks, &[], "another title", "sub").unwrap();
    assert_ne!(png_pixels(&a), png_pixels(&t), "no text is drawn");
    let mut hidden = vec![[false; 5]; layers];
    hidden[1][3] = true;
    let hd = plot::routing_png(&blocks, &hidden, "title", "sub").unwrap();
    assert_ne!(
        png_pixels(&a),
        png_pixels(&hd),
        "hidden cells are not marked"
    );
    assert!(plot::routing_size(30).1 > plot::routing_size(6).1);

    let curve = |diff: Vec<f64>| plot::Curve {
        label: "baseline".into(),
        crossover: crossover(&diff.iter().map(|&d| Some(d)).collect::<Vec<_>>()),
        diff,
    };
    let stages = ewam::analysis::routing::thirds(layers);
    let h1 =
        plot::handoff_png(&[curve(vec![-0.3, -0.2, 0.1, 0.2, 0.3, 0.1])], &stages, "t").unwrap();
    assert_eq!(png_size(&h1), plot::HANDOFF_SIZE);
    let h2 = plot::handoff_png(
        &[curve(vec![-0.3, -0.2, -0.1, 0.2, 0.3, 0.1])],
        &stages,
        "t",
    )
    .unwrap();
    assert_ne!(png_pixels(&h1), png_pixels(&h2), "handoff ignores its data");
    let both = plot::handoff_png(
        &[
            curve(vec![-0.3, -0.2, 0.1, 0.2, 0.3, 0.1]),
            curve(vec![0.0; 6]),
        ],
        &stages,
        "t",
    )
    .unwrap();
    assert_eq!(png_size(&both), plot::HANDOFF_SIZE);
}

/// Bad arguments: a clear error naming the argument, non-zero exit, and no
/// output folder. All are caught before a device is opened.
#[test]
fn bad_probe_input_names_the_argument_and_writes_nothing() {
    let dir = files::scratch("probe_errors");
    let (_, w, i) = tiny_files(&dir);
    let out = dir.join("never");
    let cases: &[(&[&str], &[&str])] = &[
        (&["--intervene", "pixels@0-1"], &["--intervene", "pixels"]),
        (
            &["--intervene", "future@0-9"],
            &["--intervene", "0-9", "0-2"],
        ),
        (&["--intervene", "future@2-1"], &["--intervene"]),
        (
            &["--intervene", "future"],
            &["--intervene", "SOURCE@FIRST-LAST"],
        ),
        (&["--stages", "0-5"], &["--stages", "0-5", "0-2"]),
        (&["--stages", "1,x"], &["--stages", "`x`"]),
        (&["--steps", "0"], &["--steps"]),
    ];
    for (extra, needles) in cases {
        let mut args = vec!["--weights", s(&w), "--inputs", s(&i), "--out", s(&out)];
        args.extend_from_slice(extra);
        let st = probe(&args);
        let err = String::from_utf8_lossy(&st.stderr);
        assert!(!st.status.success(), "{extra:?}: exit code 0");
        for n in *needles {
            assert!(
                err.contains(n),
                "{extra:?}: stderr {err:?} should mention {n:?}"
            );
        }
        assert!(!out.exists(), "{extra:?}: created {}", out.display());
    }
    // A missing inputs file names the file.
    let st = probe(&[
        "--weights",
        s(&w),
        "--inputs",
        "no-such.safetensors",
        "--out",
        s(&out),
    ]);
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("no-such.safetensors"));
    assert!(!out.exists());
}

/// `--capture` writes the baseline's K/V; `--inject` of that file in another
/// probe of the same call reproduces its actions exactly (action change 0,
/// allocation equal); a capture of another observation changes them; bad
/// capture specs and a file from another config are refused by name.
#[test]
fn capture_then_inject_through_the_cli() {
    if common::ctx().is_none() {
        return;
    }
    let dir = files::scratch("probe_capture");
    let (cfg, w, i) = tiny_files(&dir);
    let a = dir.join("a");
    let out = probe(&[
        "--weights",
        s(&w),
        "--inputs",
        s(&i),
        "--steps",
        "3",
        "--out",
        s(&a),
        "--capture",
        "future@1-2",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let kv = a.join("kv-future-1-2.safetensors");
    assert!(kv.is_file(), "no capture file");
    let b = dir.join("b");
    let out = probe(&[
        "--weights",
        s(&w),
        "--inputs",
        s(&i),
        "--steps",
        "3",
        "--out",
        s(&b),
        "--inject",
        s(&kv),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        report.contains("injected: future K/V of blocks 1-2"),
        "{report}"
    );
    let j = read_json(&b.join("allocation-injected.json"));
    for c in j["action_change"].as_array().unwrap() {
        assert_eq!(
            c["l2"].as_f64().unwrap(),
            0.0,
            "own K/V changed the actions: {c}"
        );
    }
    let base = read_json(&b.join("allocation.json"));
    assert_eq!(
        flat_f32(&base["allocation"]),
        flat_f32(&j["allocation"]),
        "own K/V changed the allocation"
    );
    // Another observation's K/V.
    let i2 = dir.join("inputs2.safetensors");
    Inputs::synthetic(&cfg, 2, 7, 12).write(&i2, &cfg).unwrap();
    let c = dir.join("c");
    assert!(probe(&[
        "--weights",
        s(&w),
        "--inputs",
        s(&i2),
        "--steps",
        "3",
        "--out",
        s(&c),
        "--capture",
        "future@1-2"
    ])
    .status
    .success());
    let d = dir.join("d");
    let out = probe(&[
        "--weights",
        s(&w),
        "--inputs",
        s(&i),
        "--steps",
        "3",
        "--out",
        s(&d),
        "--inject",
        s(&c.join("kv-future-1-2.safetensors")),
    ]);
    assert!(out.status.success());
    let j = read_json(&d.join("allocation-injected.json"));
    let moved: f64 = j["action_change"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["l2"].as_f64().unwrap())
        .sum();
    assert!(moved > 0.0, "foreign K/V left the actions unchanged");
    // Bad input.
    let mut other = cfg.clone();
    other.video.condition_attention = ewam::models::ewam::ConditionAttention::Full;
    let w_full = dir.join("weights-full.safetensors");
    ewam::models::ewam::init_weights(&other, 11, Dtype::F32, &w_full, false).unwrap();
    let e = dir.join("e");
    for (args, needle) in [
        (
            vec!["--weights", s(&w), "--capture", "pixels@0-1"],
            "--capture",
        ),
        (
            vec!["--weights", s(&w), "--capture", "future@0-9"],
            "--capture",
        ),
        (
            vec!["--weights", s(&w_full), "--inject", s(&kv)],
            "--inject",
        ),
    ] {
        let mut full = args.clone();
        full.extend(["--inputs", s(&i), "--steps", "3", "--out", s(&e)]);
        let out = probe(&full);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(needle),
            "{args:?}: {err}"
        );
        assert!(!e.exists(), "{args:?} created the output folder");
    }
}

/// Every query stream's files on the bidirectional and the asymmetric
/// (`full`) fixture, against the outputs file `ewam infer
/// --attention-allocation` writes for the same call: `queries.csv` holds
/// `attention.allocation_queries` value for value with the keys each stream
/// sees by the mask, `queries.json`'s per-block rows and stage tables are
/// the means of those values, and `routing-queries.png` is, pixel for
/// pixel, the VL queries' heatmap of those blocks beside the action
/// queries'.
#[test]
fn probe_reports_every_query_stream_from_the_outputs_file() {
    use ewam::analysis::queries::rows_of;
    use ewam::analysis::routing::{stage_mean, thirds};
    use ewam::files::arrays::read_arrays;
    use ewam::models::ewam::visibility::Query;
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("probe_queries");
    for case in ["tiny-bidirectional", "tiny-queries"] {
        let (w, i) = (
            files::fixture(case, "model"),
            files::fixture(case, "inputs"),
        );
        let (out, outputs) = (dir.join(case), dir.join(format!("{case}.safetensors")));
        let st = probe(&["--weights", s(&w), "--inputs", s(&i), "--out", s(&out)]);
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        let report = String::from_utf8_lossy(&st.stdout).to_string();
        assert!(report.contains("vl queries:"), "{report}");
        common::cli::run_ok(
            common::command(exe())
                .args(["--precision", "f32", "infer", "--steps", "5"])
                .args(["--attention-allocation", "--weights", s(&w)])
                .args(["--inputs", s(&i), "--out", s(&outputs)]),
        );
        let arrays = read_arrays(&outputs).unwrap();
        let q = arrays["attention.allocation_queries"]
            .as_f32()
            .unwrap()
            .to_vec();
        let cfg = WeightFile::open(&w).unwrap().config().clone();
        let (layers, steps, batch) = (cfg.layers, 5, 2);
        let bidirectional = cfg.bidirectional();

        // queries.csv: (sample, step, block, query, source) in that order.
        let text = std::fs::read_to_string(out.join("queries.csv")).unwrap();
        let mut lines = text.lines();
        assert_eq!(
            lines.next().unwrap(),
            "sample,step,block,query,source,keys,total_keys,R,E"
        );
        let rows: Vec<Vec<String>> = lines
            .map(|l| l.split(',').map(String::from).collect())
            .collect();
        assert_eq!(rows.len(), q.len(), "{case}: queries.csv rows");
        for (k, row) in rows.iter().enumerate() {
            let (stream, m) = (Query::TELEMETRY[k / 5 % 4], k % 5);
            let want = q[k];
            assert_eq!(row[3], stream.name(), "{case} row {k}");
            let r: f32 = row[7].parse().unwrap();
            assert_eq!(r.to_bits(), want.to_bits(), "{case} row {k}: R");
            let keys: usize = row[5].parse().unwrap();
            // What each stream sees: everything (bidirectional); asymmetric
            // full mode: VL queries only VL keys, condition queries the video.
            let sees = bidirectional
                || match stream {
                    Query::Vl => m < 2,
                    Query::Condition | Query::Future => m == 2 || m == 3,
                    Query::Action => true,
                };
            assert_eq!(
                keys > 0,
                sees,
                "{case} row {k}: keys of {} on {m}",
                stream.name()
            );
            if !sees {
                assert_eq!(want, 0.0, "{case} row {k}: mass on a hidden source");
            }
        }

        // queries.json: per-block means and the stage tables.
        let json = read_json(&out.join("queries.json"));
        let mask = if bidirectional {
            "bidirectional"
        } else {
            "asymmetric"
        };
        assert_eq!(json["attention_mask"], mask);
        let mut vl_blocks = Vec::new();
        let mut action_blocks = Vec::new();
        for (si, stream) in Query::TELEMETRY.into_iter().enumerate() {
            let js = &json["streams"][si];
            assert_eq!(js["query"], stream.name());
            let rows = rows_of(&q, stream);
            let mut blocks = vec![[0.0f64; 5]; layers];
            for b in 0..batch {
                for j in 0..steps {
                    for (l, blk) in blocks.iter_mut().enumerate() {
                        for m in 0..5 {
                            let v = rows[((b * steps + j) * layers + l) * 5 + m] as f64;
                            blk[m] += v / steps as f64 / batch as f64;
                        }
                    }
                }
            }
            let got = flat_f32(&js["blocks"]);
            for (g, w) in got.iter().zip(blocks.iter().flatten()) {
                assert!(
                    (*g as f64 - w).abs() < 1e-6,
                    "{case} {}: blocks",
                    stream.name()
                );
            }
            for (k, stage) in thirds(layers).iter().enumerate() {
                let mean = stage_mean(&blocks, stage);
                let a = &js["stages"][k]["allocation"];
                let vl = a["VL"].as_f64().unwrap();
                assert!((vl - (mean[0] + mean[1])).abs() < 1e-9, "{case}: stage VL");
                let fut = a["future"].as_f64().unwrap();
                assert!((fut - mean[3]).abs() < 1e-9, "{case}: stage future");
            }
            match stream {
                Query::Vl => vl_blocks = blocks,
                Query::Action => action_blocks = blocks,
                _ => {}
            }
        }

        // routing-queries.png: the two heatmaps of those blocks.
        let png = std::fs::read(out.join("routing-queries.png")).unwrap();
        assert_eq!(png_size(&png), plot::routing_pair_size(layers));
        let want = plot::routing_pair_png(
            ("VL", &vl_blocks, "VL-query attention allocation by block"),
            (
                "action",
                &action_blocks,
                "Action-query attention allocation by block",
            ),
            "mean over 5 steps and 2 samples",
        )
        .unwrap();
        assert_eq!(
            png_pixels(&png),
            png_pixels(&want),
            "{case}: routing-queries.png is not the outputs file's heatmaps"
        );
        eprintln!("{case}: queries.csv ({} rows), queries.json and routing-queries.png follow the outputs file", rows.len());
    }
}
