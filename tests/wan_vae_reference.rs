//! The Wan2.2 VAE encoder's CPU reference against diffusers
//! (tests/fixtures/wan_vae, README there): the PNG-to-input conversion
//! exactly, every encoder intermediate, `mu` and the normalised
//! `cond_latent` within rel-L2 1e-4; the loader's strict schema (missing,
//! misshapen, wrongly typed and extra tensors are errors naming the tensor);
//! the config parser's diffusers conventions and field-naming errors. No GPU.

mod common;

use std::path::PathBuf;

use ewam::files::arrays::{read_arrays, Arrays};
use ewam::images::Rgb8;
use ewam::kernels::tolerance::rel_l2;
use ewam::models::wan_vae::config::WanVaeConfig;
use ewam::models::wan_vae::reference::{self, Feature};
use ewam::models::wan_vae::weights::{
    load_host, load_host_encoder, param_counts, schema, VaeDir, INDEX_FILE, WEIGHTS_FILE,
};
use serde_json::{json, Value};

use common::expect_err;
use common::files::{join, scratch, split};

use common::wan_vae::{case_dir, CASES, TOL};

/// `name` of `expected.safetensors` as f32 with its shape.
fn f32s<'a>(a: &'a Arrays, name: &str) -> (&'a [usize], &'a [f32]) {
    let x = a
        .get(name)
        .unwrap_or_else(|| panic!("expected.safetensors has no `{name}`"));
    (&x.shape, x.as_f32().expect("F32"))
}

/// Compare a feature against a `[1, C, 1, h, w]` expected tensor; print and
/// return the error.
fn check(case: &str, what: &str, got: &Feature, want: &Arrays) -> f64 {
    let (shape, data) = f32s(want, what);
    assert_eq!(
        shape,
        &[1, got.c, 1, got.h, got.w],
        "{case}: shape of {what}"
    );
    let e = rel_l2(&got.data, data);
    println!(
        "{case}  {what:16} [{:3}, {:3}, {:3}]  rel L2 {e:.2e}",
        got.c, got.h, got.w
    );
    assert!(e < TOL, "{case}: {what} rel L2 {e:.3e} over {TOL:e}");
    e
}

fn run_case(case: &str) -> f64 {
    let dir = case_dir(case);
    let vae = VaeDir::open(&dir).unwrap_or_else(|e| panic!("{case}: {e}"));
    let cfg = vae.config().clone();
    let w = load_host_encoder(&vae).unwrap();
    let want = read_arrays(&dir.join("expected.safetensors")).unwrap();

    // The PNG becomes exactly diffusers' input.
    let png = Rgb8::from_file(dir.join("image.png")).unwrap();
    let image = reference::image_from_rgb8(&cfg, &png).unwrap();
    let (shape, x) = f32s(&want, "image");
    assert_eq!(shape, &[1, 3, 1, png.height, png.width], "{case}: image");
    assert_eq!(
        image.data, x,
        "{case}: png / 127.5 - 1 differs from `image`"
    );

    let t = reference::encode_trace(&cfg, &w, &image).unwrap();
    check(case, "enc.patchify", &t.patchify, &want);
    check(case, "enc.conv_in", &t.conv_in, &want);
    for (i, d) in t.down.iter().enumerate() {
        check(case, &format!("enc.down.{i}"), d, &want);
    }
    check(case, "enc.mid", &t.mid, &want);
    check(case, "enc.out", &t.out, &want);
    check(case, "enc.quant", &t.quant, &want);
    let e_mu = check(case, "mu", &t.mu, &want);
    let e = check(case, "cond_latent", &t.cond_latent, &want);
    let direct = reference::encode(&cfg, &w, &image).unwrap();
    assert_eq!(direct, t.cond_latent, "{case}: encode == encode_trace");
    e.max(e_mu)
}

#[test]
fn encoder_matches_diffusers_on_every_fixture() {
    let mut worst: f64 = 0.0;
    for case in CASES {
        worst = worst.max(run_case(case));
    }
    println!("worst rel L2 of mu / cond_latent over {CASES:?}: {worst:.2e} (tolerance {TOL:e})");
}

#[test]
fn whole_vae_loads_and_schema_matches_the_files() {
    for case in CASES {
        let vae = VaeDir::open(case_dir(case)).unwrap();
        let s = schema(vae.config());
        assert_eq!(vae.tensors().len(), s.len(), "{case}");
        let all = load_host(&vae).unwrap();
        let (enc, dec) = param_counts(vae.config());
        let n: usize = vae.tensors().iter().map(|t| t.numel()).sum();
        assert_eq!(enc + dec, n, "{case}: parameter count");
        assert_eq!(
            all.decoder.up_blocks.len(),
            vae.config().dim_mult.len(),
            "{case}"
        );
        println!(
            "{case}: {} tensors, encoder {enc} + decoder {dec} parameters",
            s.len()
        );
    }
    let (enc, dec) = param_counts(&WanVaeConfig::paper());
    println!("paper: encoder {enc} + decoder {dec} parameters");
    // The "about 150M / 555M".
    assert!((140_000_000..160_000_000).contains(&enc), "{enc}");
    assert!((540_000_000..570_000_000).contains(&dec), "{dec}");
}

/// Fixture `a` copied to a scratch directory with its weights' header and
/// data edited.
fn edited_a(
    test: &str,
    edit: impl FnOnce(&mut serde_json::Map<String, Value>, &mut Vec<u8>),
) -> PathBuf {
    let src = case_dir("a");
    let dir = scratch(test);
    std::fs::copy(src.join("config.json"), dir.join("config.json")).unwrap();
    let bytes = std::fs::read(src.join(WEIGHTS_FILE)).unwrap();
    let (mut header, mut data) = split(&bytes);
    edit(&mut header, &mut data);
    std::fs::write(dir.join(WEIGHTS_FILE), join(&header, &data)).unwrap();
    dir
}

#[test]
fn strict_schema_names_missing_misshapen_mistyped_and_extra_tensors() {
    let name = "encoder.down_blocks.1.resnets.0.conv_shortcut.weight";
    let dir = edited_a("wan-vae-missing", |h, _| {
        h.remove(name);
    });
    expect_err(VaeDir::open(&dir), &[name, "missing", "[16, 8, 1, 1, 1]"]);

    let dir = edited_a("wan-vae-shape", |h, _| {
        h[name]["shape"] = json!([16, 8, 1, 1]);
    });
    expect_err(
        VaeDir::open(&dir),
        &[name, "shape [16, 8, 1, 1], expected [16, 8, 1, 1, 1]"],
    );

    let gamma = "decoder.mid_block.attentions.0.norm.gamma";
    let dir = edited_a("wan-vae-dtype", |h, _| {
        h[gamma]["dtype"] = json!("I32");
    });
    expect_err(VaeDir::open(&dir), &[gamma, "I32", "not a weight dtype"]);

    let extra = "encoder.down_blocks.3.downsampler.time_conv.weight";
    let dir = edited_a("wan-vae-extra", |h, data| {
        let at = data.len();
        data.extend_from_slice(&[0u8; 16]);
        h.insert(
            extra.into(),
            json!({"dtype": "F32", "shape": [4], "data_offsets": [at, at + 16]}),
        );
    });
    expect_err(VaeDir::open(&dir), &[extra, "extra"]);

    let dir = edited_a("wan-vae-two", |h, _| {
        h.remove(name);
        h.remove("quant_conv.bias");
    });
    expect_err(VaeDir::open(&dir), &["2 tensors", name, "quant_conv.bias"]);

    // Another config than the file's: the first differing tensor is named.
    let vae = VaeDir::open(case_dir("a")).unwrap();
    let mut other = vae.config().clone();
    other.z_dim = 4;
    other.latents_mean.truncate(4);
    other.latents_std.truncate(4);
    expect_err(
        VaeDir::open_with(case_dir("a"), other),
        &["encoder.conv_out.weight", "expected [8, 32, 3, 3, 3]"],
    );

    // No weights file and no index: both named; an index without a
    // `weight_map` is named too.
    let dir = scratch("wan-vae-nofile");
    std::fs::copy(case_dir("a").join("config.json"), dir.join("config.json")).unwrap();
    expect_err(
        VaeDir::open(&dir),
        &[WEIGHTS_FILE, INDEX_FILE, "not a diffusers"],
    );
    std::fs::write(dir.join(INDEX_FILE), "{}").unwrap();
    expect_err(VaeDir::open(&dir), &[INDEX_FILE, "weight_map"]);
}

/// `a`'s weights cut into `n` shards (tensors dealt round-robin, each
/// shard's data rebuilt) with diffusers' index, in a scratch directory.
fn sharded_a(test: &str, n: usize) -> PathBuf {
    let dir = scratch(test);
    let src = case_dir("a");
    std::fs::copy(src.join("config.json"), dir.join("config.json")).unwrap();
    let (header, data) = split(&std::fs::read(src.join(WEIGHTS_FILE)).unwrap());
    let mut shards = vec![(serde_json::Map::new(), Vec::new()); n];
    let mut weight_map = serde_json::Map::new();
    let names = header.keys().filter(|k| *k != "__metadata__");
    for (i, name) in names.enumerate() {
        let mut e = header[name].clone();
        let o = e["data_offsets"].as_array().unwrap().clone();
        let (a, b) = (
            o[0].as_u64().unwrap() as usize,
            o[1].as_u64().unwrap() as usize,
        );
        let (h, d) = &mut shards[i % n];
        let at = d.len();
        d.extend_from_slice(&data[a..b]);
        e["data_offsets"] = json!([at, at + (b - a)]);
        h.insert(name.clone(), e);
        let file = format!(
            "diffusion_pytorch_model-{:05}-of-{n:05}.safetensors",
            i % n + 1
        );
        weight_map.insert(name.clone(), json!(file));
    }
    for (k, (h, d)) in shards.iter().enumerate() {
        let file = format!("diffusion_pytorch_model-{:05}-of-{n:05}.safetensors", k + 1);
        std::fs::write(dir.join(file), join(h, d)).unwrap();
    }
    let index = json!({"metadata": {}, "weight_map": weight_map});
    std::fs::write(dir.join(INDEX_FILE), serde_json::to_vec(&index).unwrap()).unwrap();
    dir
}

/// The shared checkpoint reader: a sharded VAE directory reads the same
/// tensors as the single file, and a wrong index entry is named.
#[test]
fn sharded_vae_reads_the_same_tensors() {
    let single = VaeDir::open(case_dir("a")).unwrap();
    let dir = sharded_a("wan-vae-sharded", 3);
    let sharded = VaeDir::open(&dir).unwrap();
    assert_eq!(sharded.tensors().len(), single.tensors().len());
    let shards: std::collections::BTreeSet<usize> =
        sharded.tensors().iter().map(|t| t.shard).collect();
    assert_eq!(shards.len(), 3, "tensors from every shard");
    for t in single.tensors() {
        let (a, b) = (single.read_f32(&t.name), sharded.read_f32(&t.name));
        assert_eq!(a.unwrap(), b.unwrap(), "{}", t.name);
    }
    assert_eq!(
        load_host_encoder(&sharded).unwrap(),
        load_host_encoder(&single).unwrap()
    );

    let index_path = dir.join(INDEX_FILE);
    let mut index: Value = serde_json::from_slice(&std::fs::read(&index_path).unwrap()).unwrap();
    let name = "quant_conv.bias";
    let holder = index["weight_map"][name].as_str().unwrap().to_string();
    let wrong = if holder.contains("00001-") {
        "diffusion_pytorch_model-00002-of-00003.safetensors"
    } else {
        "diffusion_pytorch_model-00001-of-00003.safetensors"
    };
    index["weight_map"][name] = json!(wrong);
    std::fs::write(&index_path, serde_json::to_vec(&index).unwrap()).unwrap();
    expect_err(VaeDir::open(&dir), &[name, "shard index maps it to", wrong]);
}

/// `a`'s config.json with the JSON edited.
fn config_with(edit: impl FnOnce(&mut Value)) -> ewam::Result<WanVaeConfig> {
    let text = std::fs::read_to_string(case_dir("a").join("config.json")).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    edit(&mut v);
    WanVaeConfig::from_json_validated(&v.to_string())
}

/// A bad-config case: name, edit of `a`'s JSON, what the error must say.
type BadConfig = (&'static str, fn(&mut Value), &'static [&'static str]);

#[test]
fn config_reads_diffusers_layout_and_names_bad_fields() {
    let a = config_with(|_| {}).unwrap();
    assert_eq!((a.base_dim, a.decoder_base_dim, a.z_dim), (8, 8, 8));
    assert_eq!(a.encoder_dims(), vec![8, 8, 16, 32, 32]);
    assert_eq!(a.decoder_dims(), vec![32, 32, 32, 16, 8]);
    assert_eq!(a.latent_hw(64, 96).unwrap(), (4, 6));
    expect_err(a.latent_hw(64, 100), &["width", "100", "16"]);

    // null decoder_base_dim = base_dim; unknown keys (clip_output) ignored.
    let n = config_with(|v| {
        v["decoder_base_dim"] = Value::Null;
        v["base_dim"] = json!(12);
        v["clip_output"] = json!(false);
    })
    .unwrap();
    assert_eq!(n.decoder_base_dim, 12);

    // The paper preset round-trips through diffusers' JSON.
    let p = WanVaeConfig::paper();
    assert_eq!(WanVaeConfig::from_json_validated(&p.to_json()).unwrap(), p);
    assert_eq!(
        (p.z_dim, p.latents_mean.len(), p.latents_std.len()),
        (48, 48, 48)
    );

    let bad: &[BadConfig] = &[
        (
            "class",
            |v| v["_class_name"] = json!("AutoencoderKL"),
            &["_class_name", "AutoencoderKL"],
        ),
        (
            "wan21",
            |v| v["is_residual"] = json!(false),
            &["is_residual", "Wan2.1"],
        ),
        ("type", |v| v["z_dim"] = json!("eight"), &["z_dim", "eight"]),
        (
            "zero",
            |v| v["num_res_blocks"] = json!(0),
            &["num_res_blocks", "0"],
        ),
        (
            "mean-len",
            |v| v["latents_mean"] = json!([0.0, 1.0]),
            &["latents_mean", "2 values", "z_dim = 8"],
        ),
        (
            "std-pos",
            |v| v["latents_std"][3] = json!(0.0),
            &["latents_std[3]", "not positive"],
        ),
        (
            "tdown",
            |v| v["temperal_downsample"] = json!([false, true]),
            &["temperal_downsample", "2 entries"],
        ),
        (
            "chan",
            |v| v["in_channels"] = json!(3),
            &["in_channels", "3 * patch_size^2 = 12"],
        ),
        (
            "spatial",
            |v| v["scale_factor_spatial"] = json!(8),
            &["scale_factor_spatial", "give 16"],
        ),
        (
            "temporal",
            |v| v["scale_factor_temporal"] = json!(2),
            &["scale_factor_temporal", "gives 4"],
        ),
        (
            "avgdown",
            |v| v["dim_mult"] = json!([1, 2, 2, 4]),
            &["dim_mult[3]", "AvgDown3D"],
        ),
        (
            "levels",
            |v| {
                v["dim_mult"] = json!([1]);
                v["temperal_downsample"] = json!([]);
            },
            &["dim_mult", "at least 2"],
        ),
    ];
    for (what, edit, needles) in bad {
        let r = config_with(edit);
        assert!(r.is_err(), "{what}: accepted");
        expect_err(r, needles);
    }
}

#[test]
fn patchify_channel_order_and_avg_down_padding() {
    // One 2x2 tile [[a, b], [c, d]] (rows ph, columns pw): channel
    // c*4 + pw*2 + ph gives [a, c, b, d].
    let img = Feature::new(1, 2, 2, vec![1.0, 2.0, 3.0, 4.0]).unwrap();
    let p = reference::patchify(&img, 2).unwrap();
    assert_eq!((p.c, p.h, p.w), (4, 1, 1));
    assert_eq!(p.data, vec![1.0, 3.0, 2.0, 4.0]);
    // AvgDown3D(1, 2, ft 2, fs 2) on one frame: 8 extended channels in groups
    // of 4; the first group is the zero pad frame, the second the 2x2 mean.
    let y = reference::avg_down(&img, 2, 2, 2).unwrap();
    assert_eq!(y.data, vec![0.0, 2.5]);
}

#[test]
fn presets_validate_and_round_trip() {
    for name in ewam::models::wan_vae::config::PRESETS {
        let c = WanVaeConfig::preset(name).unwrap();
        c.validate().unwrap();
        assert_eq!(WanVaeConfig::from_json(&c.to_json()).unwrap(), c, "{name}");
    }
    // z_dim matches the policy presets' video.latent_channels.
    assert_eq!(
        WanVaeConfig::tiny().z_dim,
        ewam::models::ewam::config::Config::tiny()
            .video
            .latent_channels
    );
    assert_eq!(
        WanVaeConfig::small().z_dim,
        ewam::models::ewam::config::Config::small()
            .video
            .latent_channels
    );
    assert_eq!(
        WanVaeConfig::paper().z_dim,
        ewam::models::ewam::config::Config::paper()
            .video
            .latent_channels
    );
    let p = WanVaeConfig::paper();
    assert_eq!(p.encoder_dims(), vec![160, 160, 320, 640, 640]);
    assert_eq!(p.decoder_dims(), vec![1024, 1024, 1024, 512, 256]);
    assert_eq!(p.spatial_factor(), 16);
    expect_err(WanVaeConfig::preset("huge"), &["huge", "tiny"]);
}
