//! `ewam demo`: the main job on an embedded default. A random `small`
//! bundle (policy, Qwen3-VL, Wan2.2 VAE; written once into the cache), a
//! synthetic camera image and an instruction go through the whole engine:
//!
//! ```text
//! camera image ─> VAE encoder ─> condition latent ─┐
//! image + instruction ─> Qwen3-VL ─> hidden states ─┴─> policy (flow steps) ─> action chunk
//!                                              predicted future latent ─> VAE decoder ─> PNGs
//! ```
//!
//! It prints the action chunk, the latency split (VAE encode, Qwen3-VL, the
//! policy's once-per-call part and each flow step), the end-to-end latency
//! of the one-submission call, the attention allocation of the action
//! queries by stage, and writes the camera image and the decoded predicted
//! future frames as PNG files it names.
//!
//! The weights are random, so the actions and pictures carry no meaning:
//! the demo shows the data path, its cost on this adapter and what a
//! trained bundle would give back.

use crate::context::Context;
use crate::images::CAMERA_INSTRUCTION as INSTRUCTION;
use std::path::PathBuf;
use std::time::Instant;

use crate::bundle::Bundle;
use crate::files::arrays::Arrays;
use crate::models::ewam::call::{CallOptions, Outputs};
use crate::pipeline::{BundleEngine, BundleOptions, BundleProfile, Observation};
use crate::Result;

/// The file that marks a directory's pictures as the demo's own.
pub const MARKER: &str = ".ewam-demo";

/// Arguments of `ewam demo`.
#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    /// Flow steps.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Where the random bundle is cached (default: $EWAM_CACHE,
    /// $XDG_CACHE_HOME/ewam or ~/.cache/ewam).
    #[arg(long, value_name = "DIR")]
    pub cache: Option<PathBuf>,
    /// Where the PNGs go (default: the cache's `demo/`); the demo's own
    /// earlier pictures there are replaced.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Replace existing files of the PNGs' names that an earlier demo did
    /// not write (in --out, or in the cache's `demo/`).
    #[arg(long)]
    pub force: bool,
    /// Seed of the weights and of the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// `ewam demo`.
pub fn run(choice: &crate::context::AdapterChoice, a: &DemoArgs) -> Result<()> {
    let cache = crate::cache::cache_dir(a.cache.clone());
    let dir = crate::cache::cached_bundle(&cache, "small", a.seed)?;
    let bundle = Bundle::open(&dir)?;
    let cfg = bundle.config().clone();
    let out_dir = a.out.clone().unwrap_or_else(|| cache.join("demo"));
    // The demo replaces its own earlier pictures (the directory holds its
    // marker), anything else only with --force.
    let replace = a.force || out_dir.join(MARKER).is_file();
    let n_future = crate::models::wan_vae::engine::out_frames(&bundle.vae, cfg.video.future_frames);
    let mut names = vec!["camera.png".to_string()];
    names.extend(super::vae::frame_names(n_future));
    crate::files::outfile::check(&crate::files::outfile::Output {
        command: "demo",
        flag: "--out",
        target: crate::files::outfile::Target::Dir(&out_dir, &names),
        force: replace,
        inputs: &[],
    })?;
    let ctx = Context::with_choice(choice)?;
    let adapter = ctx.describe();
    let be = BundleEngine::new(ctx, bundle, true)?;

    let (h, w) = be.canvas();
    let image = crate::images::camera_image(h, w)?;
    let arrays = Arrays::new();
    let images = [image];
    let obs = Observation {
        images: &images,
        prompt: INSTRUCTION,
        arrays: &arrays,
        label: "demo observation",
        seed: a.seed,
    };
    let call = CallOptions {
        steps: a.steps,
        telemetry: true,
        ..Default::default()
    };
    call.validate(&cfg)?;
    // Warm-up: builds the plans and compiles every pipeline once.
    be.pipeline.call(&obs, &call, BundleOptions::default())?;
    let (out, timing) = be.pipeline.call(&obs, &call, BundleOptions::default())?;
    let (_, prof) = be.pipeline.profile(&obs, &call)?;

    println!(
        "ewam demo: a random `small` bundle ({} policy blocks, Qwen3-VL {} layers x {}, Wan2.2 VAE z {}), seed {}",
        cfg.layers, be.vl().cfg.text.num_hidden_layers, be.vl().cfg.text.hidden_size, be.vae().cfg.z_dim, a.seed
    );
    println!("bundle: {}", dir.display());
    println!("adapter: {adapter}");
    println!("camera image {w} x {h}, instruction: \"{INSTRUCTION}\"");
    print_actions(&cfg, &out);
    print_latency(&prof, timing.total_ms(), a.steps);

    let t0 = Instant::now();
    let frames = be.decode_future(&out)?;
    let decode_ms = t0.elapsed().as_secs_f64() * 1e3;
    let written = super::vae::write_frame_pngs(&out_dir, &frames)?;
    let camera = out_dir.join("camera.png");
    super::vae::write_rgb_png(&camera, &images[0])?;
    crate::files::stfile::write_atomic(
        &out_dir.join(MARKER),
        b"pictures written by `ewam demo`, which replaces them on its next run\n",
    )?;
    println!(
        "\npredicted future: {} latent frames -> {} frames {} x {} (VAE decoder, {:.1} ms incl. loading)",
        cfg.video.future_frames,
        frames.t(),
        frames.w,
        frames.h,
        decode_ms
    );
    println!("  camera image:     {}", camera.display());
    for p in &written {
        println!("  predicted frame:  {}", p.display());
    }
    if let Some(alloc) = &out.allocation {
        let blocks = crate::analysis::routing::per_block(alloc, 0, a.steps, cfg.layers);
        println!(
            "\nattention allocation of the action queries by stage (% of their attention, mean over steps and blocks):"
        );
        print!(
            "{}",
            crate::analysis::routing::stage_table(
                &blocks,
                &crate::analysis::routing::thirds(cfg.layers)
            )
        );
    }
    Ok(())
}

fn print_actions(cfg: &crate::models::ewam::config::Config, out: &Outputs) {
    let ad = cfg.action.action_dim;
    println!("\naction chunk [{}, {ad}], first 4 rows:", cfg.action.chunk);
    for r in 0..4.min(cfg.action.chunk) {
        let row: Vec<String> = out.action[r * ad..(r + 1) * ad]
            .iter()
            .take(8)
            .map(|v| format!("{v:+.3}"))
            .collect();
        println!("  {r:>2}: {} ...", row.join(" "));
    }
    println!("phase: {:+.4}", out.phase[0]);
}

fn print_latency(p: &BundleProfile, one_submission_ms: f64, steps: usize) {
    let pol = &p.policy;
    let per_step = pol.step_ms.iter().sum::<f64>() / pol.step_ms.len().max(1) as f64;
    println!(
        "\nlatency (front end: {}; policy: {}):",
        p.front_source.map_or("-", |s| s.describe()),
        pol.source.map_or("-", |s| s.describe())
    );
    let line = |what: &str, ms: f64| println!("  {what:<62} {ms:>9.1} ms");
    line("VAE encode (camera image -> condition latent)", p.vae_ms);
    line("Qwen3-VL (image + instruction -> hidden states)", p.vl_ms);
    line(
        "policy, once per call (VL stream, condition, time embeddings)",
        pol.once_ms,
    );
    println!(
        "  {:<62} {per_step:>9.1} ms  x {steps}",
        "policy, per flow step (future video + action rows, update)"
    );
    line("policy, phase head", pol.tail_ms);
    line("sum of the parts", p.total_ms());
    line(
        "end to end, one submission (host: prepare to actions)",
        one_submission_ms,
    );
}
