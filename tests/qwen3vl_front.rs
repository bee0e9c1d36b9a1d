//! The Qwen3-VL front end on the CPU against transformers
//! (`tests/fixtures/qwen3vl/*`, written by `tools/qwen3vl_fixtures.py`):
//! prompt token ids and image mask exactly, `pixel_values` and
//! `image_grid_thw` of the unresized images to 1e-6, and the named errors
//! of bad images and bad preprocessor configs. No GPU needed.

mod common;

use common::data::max_abs_worst;
use common::expect_err;
use common::qwen3vl::{f32s, fixtures, i32s, images};
use ewam::images::{Rgb8, MAX_IMAGE_PIXELS};
use ewam::kernels::rng::SplitMix64;
use ewam::models::qwen3vl::image::{
    merged_tokens, preprocess, preprocess_all, smart_resize, ImageProcessorConfig,
};
use ewam::models::qwen3vl::prompt::{template, Tokenizer, EMBEDDED_TOKENIZER};
use safetensors::{Dtype, SafeTensors};
use serde_json::json;
use std::path::PathBuf;

/// Largest |ours - expected| allowed on `pixel_values`.
const PIXEL_TOL: f32 = 1e-6;

#[test]
fn prompt_ids_and_mask_match_transformers() {
    for dir in fixtures() {
        let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let tok = Tokenizer::from_file(dir.join("tokenizer.json")).unwrap();
        let cfg = ImageProcessorConfig::from_file(dir.join("preprocessor_config.json")).unwrap();
        let instruction = std::fs::read_to_string(dir.join("prompt.txt")).unwrap();
        let (_, grids) = i32s(&st, "image_grid_thw");
        let counts: Vec<usize> = grids
            .chunks_exact(3)
            .map(|g| merged_tokens([g[0], g[1], g[2]].map(|x| x as usize), cfg.merge_size))
            .collect();
        let p = tok.prompt(&instruction, &counts).unwrap();

        let (shape, want) = i32s(&st, "vl.tokens");
        assert_eq!(shape, [1, p.ids.len()], "{dir:?}: vl.tokens shape");
        let ours: Vec<i32> = p.ids.iter().map(|&t| t as i32).collect();
        assert_eq!(ours, want, "{dir:?}: token ids");
        let whole = tok.encode(&template(&instruction, &counts)).unwrap();
        assert_eq!(
            whole, p.ids,
            "{dir:?}: piecewise ids != whole-string encoding"
        );

        let mask = st.tensor("vl.image_mask").unwrap();
        assert_eq!(mask.dtype(), Dtype::U8);
        let want_mask: Vec<bool> = mask.data().iter().map(|&b| b != 0).collect();
        assert_eq!(p.image_mask, want_mask, "{dir:?}: image mask");
        for (&(start, len), &n) in p.image_spans.iter().zip(&counts) {
            assert_eq!(len, n);
            assert!(p.image_mask[start..start + len].iter().all(|&m| m));
            assert_eq!(p.ids[start - 1], tok.specials().vision_start);
            assert_eq!(p.ids[start + len], tok.specials().vision_end);
        }
        eprintln!(
            "{}: {} tokens, image tokens {counts:?}: exact",
            dir.display(),
            p.ids.len()
        );
    }
}

#[test]
fn pixel_values_match_transformers() {
    for dir in fixtures() {
        let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let cfg = ImageProcessorConfig::from_file(dir.join("preprocessor_config.json")).unwrap();
        let (pv, grids) = preprocess_all(&images(&dir), &cfg).unwrap();

        let (gshape, want_grids) = i32s(&st, "image_grid_thw");
        assert_eq!(gshape, [grids.len(), 3], "{dir:?}: image_grid_thw shape");
        let ours: Vec<i32> = grids.iter().flatten().map(|&x| x as i32).collect();
        assert_eq!(ours, want_grids, "{dir:?}: image_grid_thw");

        let (shape, want) = f32s(&st, "pixel_values");
        assert_eq!(shape[1], cfg.patch_dim(), "{dir:?}: patch dim");
        assert_eq!(pv.len(), want.len(), "{dir:?}: pixel_values length");
        let (worst, err) = max_abs_worst(&pv, &want);
        let (row, col) = (worst / shape[1], worst % shape[1]);
        eprintln!(
            "{}: pixel_values {shape:?}: max abs err {err:e} at [{row}, {col}] (ours {}, transformers {})",
            dir.display(),
            pv[worst],
            want[worst]
        );
        assert!(
            err <= PIXEL_TOL,
            "{dir:?}: pixel_values max abs err {err} at [{row}, {col}]"
        );
    }
}

#[test]
fn tokenizer_errors_and_embedded() {
    let tok = Tokenizer::embedded().unwrap();
    let fixture = Tokenizer::from_file(fixtures()[0].join("tokenizer.json")).unwrap();
    assert_eq!(tok.specials(), fixture.specials());
    assert_eq!(tok.specials().image_pad, 420);

    expect_err(
        Tokenizer::from_bytes(b"{", "bad.json"),
        &["bad.json", "tokenizer.json"],
    );
    expect_err(
        Tokenizer::from_file("/nonexistent/tokenizer.json"),
        &["/nonexistent/tokenizer.json"],
    );
    // Drop <|image_pad|> from the added tokens (and the ids then shift).
    let mut doc: serde_json::Value = serde_json::from_slice(EMBEDDED_TOKENIZER).unwrap();
    let added = doc["added_tokens"].as_array_mut().unwrap();
    added.retain(|t| t["content"] != "<|image_pad|>");
    let text = serde_json::to_vec(&doc).unwrap();
    expect_err(
        Tokenizer::from_bytes(&text, "no-pad.json"),
        &["no-pad.json", "<|image_pad|>"],
    );

    expect_err(
        tok.prompt("look at <|image_pad|> here", &[4]),
        &["instruction", "<|image_pad|>"],
    );
    expect_err(tok.prompt("hi", &[4, 0]), &["image_tokens", "image 1"]);
    let p = tok.prompt("", &[]).unwrap();
    assert!(p.image_spans.is_empty() && p.image_mask.iter().all(|m| !m));
}

#[test]
fn bad_images_give_named_errors() {
    expect_err(
        Rgb8::from_hwc(&[0, 4, 3], vec![]),
        &["image", "shape", "empty"],
    );
    expect_err(
        Rgb8::from_hwc(&[4, 4, 2], vec![0; 32]),
        &["2 channels", "expected 3"],
    );
    expect_err(
        Rgb8::from_hwc(&[4, 4], vec![0; 16]),
        &["shape", "[H, W, 3]"],
    );
    expect_err(
        Rgb8::from_hwc(&[4, 5, 3], vec![0; 48]),
        &["data", "48 bytes", "needs 60"],
    );
    expect_err(
        Rgb8::from_hwc(&[4097, 4096, 3], vec![]),
        &["MAX_IMAGE_PIXELS", &MAX_IMAGE_PIXELS.to_string()],
    );
    expect_err(
        Rgb8::from_hwc(&[usize::MAX, 2, 3], vec![]),
        &["MAX_IMAGE_PIXELS"],
    );
    expect_err(Rgb8::from_bytes(&[], "empty.png"), &["empty.png", "empty"]);
    expect_err(Rgb8::from_bytes(b"not an image", "junk.png"), &["junk.png"]);

    // A PNG whose header claims 8192 x 4096 pixels (and a token IDAT chunk):
    // refused from the header, before anything is decoded.
    let mut png = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut png, 8192, 4096);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_chunk(png::chunk::IDAT, &[0; 16]).unwrap();
    }
    expect_err(
        Rgb8::from_bytes(&png, "huge.png"),
        &["huge.png", "MAX_IMAGE_PIXELS"],
    );

    // An aspect ratio transformers refuses.
    let cfg = test_config(16, 2);
    let thin = Rgb8::from_hwc(&[1, 201, 3], vec![0; 603]).unwrap();
    expect_err(preprocess(&thin, &cfg), &["aspect ratio"]);
}

/// A config like Qwen3-VL-2B's (mean/std 0.5) with patch `p`, merge `m`.
fn test_config(p: usize, m: usize) -> ImageProcessorConfig {
    let json = format!(
        r#"{{"image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5], "patch_size": {p},
           "temporal_patch_size": 2, "merge_size": {m},
           "size": {{"shortest_edge": 1024, "longest_edge": 65536}}}}"#
    );
    ImageProcessorConfig::from_json_str(&json, "test.json").unwrap()
}

#[test]
fn preprocessor_config_fields_are_checked() {
    let cfg = test_config(16, 2);
    assert_eq!((cfg.min_pixels, cfg.max_pixels), (1024, 65536));
    assert_eq!(cfg.patch_dim(), 3 * 2 * 16 * 16);
    // Top-level min/max_pixels win over size.
    let c = ImageProcessorConfig::from_json_str(
        r#"{"min_pixels": 10, "max_pixels": 20, "size": {"shortest_edge": 1, "longest_edge": 2}}"#,
        "x.json",
    )
    .unwrap();
    assert_eq!((c.min_pixels, c.max_pixels), (10, 20));
    // null is Python's None: absent.
    let c = ImageProcessorConfig::from_json_str(
        r#"{"min_pixels": null, "patch_size": null, "size": {"shortest_edge": 7, "longest_edge": 9}}"#,
        "x.json",
    )
    .unwrap();
    assert_eq!((c.min_pixels, c.max_pixels, c.patch_size), (7, 9, 14));
    for (json, needles) in [
        (
            r#"{"image_mean": [0.5, 0.5]}"#,
            &["image_mean", "x.json"][..],
        ),
        (
            r#"{"image_std": [0.5, 0.0, 0.5]}"#,
            &["image_std", "non-zero"][..],
        ),
        (r#"{"patch_size": 0}"#, &["patch_size", "positive"][..]),
        (r#"{"merge_size": -2}"#, &["merge_size", "integer"][..]),
        (
            r#"{"temporal_patch_size": "2"}"#,
            &["temporal_patch_size"][..],
        ),
        (
            r#"{"size": {"shortest_edge": 100, "longest_edge": 10}}"#,
            &["min_pixels", "max_pixels"][..],
        ),
        (r#"{"do_resize": 1}"#, &["do_resize", "true or false"][..]),
        ("[1", &["x.json", "JSON"][..]),
        // Sizes past the bounds: once an abort allocating 52 TB.
        (
            r#"{"temporal_patch_size": 1073741824}"#,
            &["temporal_patch_size", "1073741824", "over the bound"][..],
        ),
        (
            r#"{"patch_size": 100000}"#,
            &["patch_size", "over the bound"][..],
        ),
        (
            r#"{"merge_size": 4096}"#,
            &["merge_size", "over the bound"][..],
        ),
        (
            r#"{"max_pixels": 1000000000000}"#,
            &["max_pixels", "over the bound"][..],
        ),
    ] {
        expect_err(ImageProcessorConfig::from_json_str(json, "x.json"), needles);
    }
}

/// A copy of fixture `a`'s configuration files with `file`'s JSON edited.
fn edited_vl_dir(test: &str, file: &str, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let src = &fixtures()[0];
    let dir = common::files::scratch(test);
    for f in ["config.json", "preprocessor_config.json", "tokenizer.json"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let path = dir.join(file);
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
    dir
}

/// The preprocessor and the tokenizer must agree with `config.json`, at
/// load and naming both files: once a `merge_size` of 1 beside a
/// `spatial_merge_size` of 2 ran with other hidden states, and other
/// mismatches surfaced only on the GPU, naming no file.
#[test]
fn checkpoint_files_must_agree_with_each_other() {
    use ewam::models::qwen3vl::dir::VlDir;
    VlDir::open(&fixtures()[0]).unwrap();
    let pre = "preprocessor_config.json";
    for (name, key, value, needles) in [
        (
            "merge",
            "merge_size",
            json!(1),
            &["merge_size", "spatial_merge_size", pre][..],
        ),
        (
            "patch",
            "patch_size",
            json!(14),
            &["patch_size", "config.json", pre][..],
        ),
        (
            "temporal",
            "temporal_patch_size",
            json!(1),
            &["temporal_patch_size", pre][..],
        ),
    ] {
        let dir = edited_vl_dir(&format!("vl-dir-{name}"), pre, |v| v[key] = value);
        expect_err(VlDir::open(&dir), needles);
    }
    // `{}`: every default (patch 14) against the checkpoint's 16.
    let dir = edited_vl_dir("vl-dir-defaults", pre, |v| *v = json!({}));
    expect_err(VlDir::open(&dir), &["patch_size", "14", pre]);
    let dir = edited_vl_dir("vl-dir-image-token", "config.json", |v| {
        v["image_token_id"] = json!(3);
    });
    expect_err(
        VlDir::open(&dir),
        &["image_token_id", "3", "tokenizer.json"],
    );
    // A template token that is not special could be spelled in an instruction.
    let dir = edited_vl_dir("vl-dir-special", "tokenizer.json", |v| {
        for t in v["added_tokens"].as_array_mut().unwrap() {
            if t["content"] == "<|im_end|>" {
                t["special"] = json!(false);
            }
        }
    });
    expect_err(
        VlDir::open(&dir),
        &["<|im_end|>", "not a special added token"],
    );
}

#[test]
fn resized_images_have_merge_multiple_grids() {
    let mut rng = SplitMix64::new(7);
    for (p, m) in [(16, 2), (14, 2), (8, 3)] {
        let cfg = test_config(p, m);
        for (h, w) in [(50, 70), (31, 33), (17, 300), (10, 10), (400, 260)] {
            let data: Vec<u8> = (0..h * w * 3)
                .map(|_| (rng.next_u64() >> 56) as u8)
                .collect();
            let img = Rgb8::new(w, h, data).unwrap();
            let out = preprocess(&img, &cfg).unwrap();
            let [t, gh, gw] = out.grid_thw;
            let (rh, rw) = smart_resize(h, w, p * m, cfg.min_pixels, cfg.max_pixels).unwrap();
            assert_eq!((t, gh * p, gw * p), (1, rh, rw), "{h} x {w}, P={p}, M={m}");
            assert!(
                gh % m == 0 && gw % m == 0,
                "grid {gh} x {gw} not a multiple of {m}"
            );
            assert!(rh * rw <= cfg.max_pixels, "{rh} x {rw} over max_pixels");
            assert_eq!(out.pixel_values.len(), gh * gw * cfg.patch_dim());
            assert!(out.pixel_values.iter().all(|v| (-1.0..=1.0).contains(v)));
            assert_eq!(merged_tokens(out.grid_thw, m), gh * gw / (m * m));
        }
    }
    // transformers' rounding: 80 / 32 = 2.5 rounds to 2 (half to even), 48 / 32 = 1.5 to 2.
    assert_eq!(smart_resize(80, 48, 32, 1, 1 << 20).unwrap(), (64, 64));
    // do_resize off: an unaligned image is an error naming the field.
    let mut cfg = test_config(16, 2);
    cfg.do_resize = false;
    let img = Rgb8::new(40, 32, vec![0; 40 * 32 * 3]).unwrap();
    expect_err(preprocess(&img, &cfg), &["do_resize", "multiple"]);
}
