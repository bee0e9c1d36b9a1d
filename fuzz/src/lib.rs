//! What each fuzz target does with one input, shared by the targets
//! (fuzz_targets/*.rs) and by the main test suite, which replays the
//! committed seeds and the crash inputs through the same calls on stable
//! (tests/fuzz_regressions.rs includes this file by path). Nothing here
//! touches the file system, the network or a GPU.

use std::path::Path;

use ewam::files::arrays::arrays_from_bytes;
use ewam::files::stfile::header_from_bytes;
use ewam::images::Rgb8;
use ewam::models::ewam::io::Inputs;
use ewam::models::ewam::{Config, WeightFile};
use ewam::models::qwen3vl::config::Qwen3VlConfig;
use ewam::models::qwen3vl::dir::check_agree;
use ewam::models::qwen3vl::image::ImageProcessorConfig;
use ewam::models::qwen3vl::prompt::Tokenizer;
use ewam::models::qwen3vl::weights::Checkpoint;
use ewam::models::wan_vae::config::WanVaeConfig;
use ewam::serve::observation::{parse, Limits, KEYS};
use ewam::serve::wire::{decode_observation, f32_array, int_scalar, mask_array, Field};

/// The most a header-only input is padded to (see [`weights_header`]).
pub const PAD_LIMIT: u64 = 16 << 20;

/// The end of the header's data as an absolute file offset: the largest
/// `data_offsets` end after the `8 + n` header bytes.
pub fn declared_end(data: &[u8]) -> Option<u64> {
    let n = u64::from_le_bytes(data.get(..8)?.try_into().ok()?);
    let text = data.get(8..8usize.checked_add(usize::try_from(n).ok()?)?)?;
    let root: serde_json::Value = serde_json::from_slice(text).ok()?;
    let end = root
        .as_object()?
        .values()
        .filter_map(|v| v.get("data_offsets")?.get(1)?.as_u64())
        .max()?;
    (8 + n).checked_add(end)
}

fn check_weights(path: &Path, data: &[u8]) -> Option<ewam::Result<Config>> {
    let header = header_from_bytes(path, data).ok()?;
    Some(WeightFile::check_header(path, &header).map(|(c, _)| c))
}

/// Target `weights_header`: the safetensors header parser and the
/// weight-schema check. An input is a whole file or a header-only prefix of
/// one: when the header does not parse as given but declares data beyond
/// the input, the input is padded with zeros to the declared end (at most
/// [`PAD_LIMIT`]) and checked again, so small seeds (a fixture's header
/// without its 1 MB of weights) reach the config and schema checks.
/// Returns the schema check's outcome, `None` where no header parsed.
pub fn weights_header(data: &[u8]) -> Option<ewam::Result<Config>> {
    let path = Path::new("fuzz.safetensors");
    if let Some(r) = check_weights(path, data) {
        return Some(r);
    }
    let end = declared_end(data)?;
    if end <= data.len() as u64 || end > PAD_LIMIT {
        return None;
    }
    let mut padded = data.to_vec();
    padded.resize(end as usize, 0);
    check_weights(path, &padded)
}

/// The `tiny` config and its cross-attention variant.
pub fn configs() -> [Config; 2] {
    let tiny = Config::tiny();
    let mut cross = Config::tiny();
    cross.video.cross_attn = true;
    [tiny, cross]
}

/// Target `inputs_file`: an inputs file read from bytes, resolved and
/// checked against both [`configs`], then per-sample views and a stack of
/// two. Returns each config's resolution outcome (`None`: not a
/// safetensors file of F32/I32/U8 arrays).
pub fn inputs_file(data: &[u8]) -> Option<Vec<ewam::Result<()>>> {
    let arrays = arrays_from_bytes(Path::new("fuzz-inputs.safetensors"), data).ok()?;
    let mut out = Vec::new();
    for cfg in &configs() {
        let r = Inputs::from_arrays(cfg, &arrays, 7, "fuzz").and_then(|inputs| {
            inputs.check(cfg)?;
            for b in 0..inputs.batch {
                let _ = inputs.vl_hidden_of(cfg, b);
                let _ = inputs.image_mask_of(b);
                let _ = inputs.cond_latent_of(cfg, b);
                let _ = inputs.text_context_of(cfg, b);
            }
            Inputs::stack(&[&inputs, &inputs]).map(|_| ())
        });
        out.push(r);
    }
    Some(out)
}

/// Target `observation`: the msgpack-numpy decoder, every decoded field
/// through each typed accessor at its own shape, and the observation parser
/// for both [`configs`] with and without RTC (12 VL rows, 8 text rows).
/// Returns the four parse outcomes as error messages (`None`: accepted).
pub fn observation(data: &[u8]) -> Vec<Option<String>> {
    if let Ok(fields) = decode_observation(data, KEYS.len()) {
        for (name, field) in &fields {
            let _ = int_scalar(name, field, i128::MIN..=i128::MAX, "any");
            if let Field::Array(a) = field {
                let _ = f32_array(name, field, &a.shape, "own shape");
                let _ = mask_array(name, field, &a.shape, "own shape");
            }
        }
    }
    let mut out = Vec::new();
    for cfg in &configs() {
        for rtc in [false, true] {
            let limits = Limits {
                vl_tokens: 12,
                max_text_len: 8,
                rtc,
            };
            out.push(parse(cfg, &limits, data).err().map(|e| e.to_string()));
        }
    }
    out
}

/// Target `image_file`: PNG or JPEG bytes through the structural JPEG check
/// and the decoder ([`Rgb8::from_bytes`]), then the size rules of Qwen3-VL's
/// default preprocessing. Returns the decoded `(width, height)` or the error.
pub fn image_file(data: &[u8]) -> Result<(usize, usize), String> {
    let img = Rgb8::from_bytes(data, "fuzz.img").map_err(|e| e.to_string())?;
    if let Ok(cfg) = ImageProcessorConfig::from_json_str("{}", "fuzz.json") {
        let _ = cfg.image_tokens(img.height, img.width);
    }
    Ok((img.width, img.height))
}

/// Target `front_configs`: JSON bytes as each of the front end's configs
/// (Qwen3-VL's `config.json` and `preprocessor_config.json`, the VAE's
/// `config.json`), the preprocessor and `config.json` cross-checked (with
/// the embedded tokenizer), and a parsed Qwen3-VL config's checkpoint schema
/// checked against an empty checkpoint. Returns each step's error (`None`:
/// accepted).
pub fn front_configs(data: &[u8]) -> Vec<Option<String>> {
    let Ok(text) = std::str::from_utf8(data) else {
        return Vec::new();
    };
    let err = |r: Result<(), ewam::Error>| r.err().map(|e| e.to_string());
    let vl = Qwen3VlConfig::from_json_validated(text);
    let pre = ImageProcessorConfig::from_json_str(text, "fuzz.json");
    let vae = WanVaeConfig::from_json_validated(text);
    let mut out = vec![
        vl.as_ref().err().map(ToString::to_string),
        pre.as_ref().err().map(ToString::to_string),
        err(vae.map(|_| ())),
    ];
    if let Ok(vl) = &vl {
        let dir = Path::new("fuzz");
        out.push(err(
            Checkpoint::check_headers(dir, vl, &[], None).map(|_| ())
        ));
        if let (Ok(pre), Ok(tok)) = (&pre, Tokenizer::embedded()) {
            out.push(err(check_agree(dir, vl, pre, &tok)));
        }
    }
    out
}

/// Target `tune_cache`: the tuner cache parsed from bytes
/// ([`ewam::tune::cache_adapters`]). Returns the error, `None` when it
/// parsed.
pub fn tune_cache(data: &[u8]) -> Option<String> {
    ewam::tune::cache_adapters(Path::new("tune.json"), data)
        .err()
        .map(|e| e.to_string())
}
