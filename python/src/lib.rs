//! `ewam._ewam`: the engine inside a Python process. Thin by design: every
//! check, every call and every reply is the engine's own (`ewam infer`'s
//! call path for [`infer`], `ewam serve`'s backend for [`PolicyCore`], the
//! probe's analysis for [`probe`]); this file only converts between Python
//! objects and the engine's arrays and messages, and releases the GIL
//! while the engine works. The package around it (`python/ewam/`) adds the
//! `Policy` class (an openpi `BasePolicy` when openpi-client is installed).

mod convert;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{IntoPyDict, PyDict};

use ewam::commands::common::RtcArgs;
use ewam::commands::infer::{call_options, infer_cpu, infer_gpu};
use ewam::context::AdapterChoice;
use ewam::kernels::{Gpu, Precision};
use ewam::models::ewam::io::Inputs;
use ewam::models::ewam::{Engine, WeightFile};
use ewam::serve::{InProcess, ServeOptions};
use ewam::Context;

use convert::{arrays_of, dict_of_arrays, message_of, value_to_py};

create_exception!(
    _ewam,
    EwamError,
    PyValueError,
    "An error of the engine: bad input, a bad file, a device failure. The message names the field, tensor, shape or adapter limit at fault."
);

/// An engine error as [`EwamError`].
fn err(e: impl std::fmt::Display) -> PyErr {
    EwamError::new_err(e.to_string())
}

/// The adapter (by name substring) and precision the caller asked for.
fn choice(adapter: Option<String>, precision: Option<&str>) -> PyResult<AdapterChoice> {
    Ok(AdapterChoice {
        name: adapter,
        precision: precision.map(Precision::parse).transpose().map_err(err)?,
        tune: None,
    })
}

/// The adapter the engine opens (as `ewam info` prints it): name, backend,
/// device type, driver, whether it is a software adapter, the precision of
/// GEMM and attention, and its cooperative-matrix configurations.
#[pyfunction]
#[pyo3(signature = (adapter=None, precision=None))]
fn adapter_info(
    py: Python<'_>,
    adapter: Option<String>,
    precision: Option<String>,
) -> PyResult<Py<PyAny>> {
    let choice = choice(adapter, precision.as_deref())?;
    let ctx = py.detach(|| Context::with_choice(&choice)).map_err(err)?;
    let i = ctx.adapter_info();
    let d = PyDict::new(py);
    d.set_item("name", &i.name)?;
    d.set_item("backend", i.backend.to_str())?;
    d.set_item("device_type", format!("{:?}", i.device_type))?;
    d.set_item("driver", format!("{} {}", i.driver, i.driver_info).trim())?;
    d.set_item("software", ctx.is_software())?;
    d.set_item("precision", ctx.precision().to_string())?;
    let coop: Vec<String> = ctx
        .cooperative_matrices()
        .iter()
        .map(ewam::context::describe_cooperative)
        .collect();
    d.set_item("cooperative_matrices", coop)?;
    d.set_item("description", ctx.describe())?;
    Ok(d.into_any().unbind())
}

/// One policy call, `ewam infer` without files: `inputs` are SPEC section
/// 6's arrays by name (numpy arrays of any layout; float64/float16 become
/// float32 and integers int32, as `docs/DECISIONS.md` "Python" says), the
/// outputs come back as numpy arrays by name, equal bit for bit to what
/// `ewam infer` writes for the same arrays and flags.
#[pyfunction]
#[pyo3(signature = (weights, inputs, *, steps=5, seed=0, attention_allocation=false, intervene=Vec::new(), rtc=None, rtc_horizon=None, rtc_beta=None, precision=None, adapter=None, cpu=false))]
#[allow(clippy::too_many_arguments)]
fn infer(
    py: Python<'_>,
    weights: PathBuf,
    inputs: &Bound<'_, PyDict>,
    steps: usize,
    seed: u64,
    attention_allocation: bool,
    intervene: Vec<String>,
    rtc: Option<String>,
    rtc_horizon: Option<usize>,
    rtc_beta: Option<f64>,
    precision: Option<String>,
    adapter: Option<String>,
    cpu: bool,
) -> PyResult<Py<PyAny>> {
    let choice = choice(adapter, precision.as_deref())?;
    let arrays = arrays_of(inputs)?;
    let rtc = RtcArgs {
        rtc,
        rtc_horizon,
        rtc_beta,
    };
    let (out, cfg) = py
        .detach(|| -> ewam::Result<_> {
            let file = WeightFile::open(&weights)?;
            let cfg = file.config().clone();
            let call = call_options(&cfg, steps, attention_allocation, &intervene, &rtc)?;
            let inputs = Inputs::from_arrays(&cfg, &arrays, seed, "inputs")?;
            if call.rtc.is_some() && inputs.rtc.is_none() {
                return Err(ewam::Error::arg(
                    "infer",
                    "rtc",
                    "the inputs have no `rtc.prefix`/`rtc.delay`",
                ));
            }
            let out = if cpu {
                infer_cpu(&file, &inputs, &call)?
            } else {
                infer_gpu(&choice, &file, &inputs, &call, Default::default())?
            };
            Ok((out, cfg))
        })
        .map_err(err)?;
    dict_of_arrays(py, &out.to_arrays(&cfg))
}

/// The probe's analysis of one call (`ewam probe` without files): the
/// allocation and enrichment of the action queries and of every query
/// stream, the keys each sees, the per-block means and the stage tables,
/// as numpy arrays. `capture="SOURCE@FIRST-LAST"` adds `captured`, the
/// baseline's post-rope K/V of that stream as a dict (`kv` array and its
/// layout); `inject=` such a dict (of this model) adds `injected`, the call
/// whose action queries read it.
#[pyfunction]
#[pyo3(signature = (weights, inputs, *, steps=5, seed=0, stages=None, intervene=Vec::new(), capture=None, inject=None, precision=None, adapter=None))]
#[allow(clippy::too_many_arguments)]
fn probe(
    py: Python<'_>,
    weights: PathBuf,
    inputs: &Bound<'_, PyDict>,
    steps: usize,
    seed: u64,
    stages: Option<String>,
    intervene: Vec<String>,
    capture: Option<String>,
    inject: Option<Bound<'_, PyDict>>,
    precision: Option<String>,
    adapter: Option<String>,
) -> PyResult<Py<PyAny>> {
    let choice = choice(adapter, precision.as_deref())?;
    let arrays = arrays_of(inputs)?;
    let inject = inject.as_ref().map(convert::kv_of).transpose()?;
    let p = py
        .detach(|| -> ewam::Result<_> {
            let file = WeightFile::open(&weights)?;
            let cfg = file.config().clone();
            let capture = capture
                .as_deref()
                .map(|c| ewam::models::ewam::call::KvCapture::parse(c, cfg.layers, "capture"))
                .transpose()?;
            let inject = inject.map(|kv| ("(inject)".to_string(), Arc::new(kv)));
            let spec =
                ewam::analysis::probe::ProbeSpec::new(&cfg, steps, stages.as_deref(), &intervene)?
                    .with_kv(&cfg, capture, inject)?;
            let inputs = Inputs::from_arrays(&cfg, &arrays, seed, "inputs")?;
            let engine = Engine::new(Context::with_choice(&choice)?, &file, false)?;
            let provenance = ewam::analysis::probe::Provenance {
                weights: weights.display().to_string(),
                inputs: "(arrays)".into(),
                seed,
            };
            ewam::analysis::probe::run(&engine, &inputs, spec, provenance)
        })
        .map_err(err)?;
    convert::probe_dict(py, &p)
}

/// A camera image `uint8 [H, W, 3]` (any layout) as the engine's image.
fn rgb_of(image: &Bound<'_, PyAny>, what: &str) -> PyResult<ewam::images::Rgb8> {
    let r = convert::raw_image(image, what)?;
    ewam::images::Rgb8::new(r.1, r.0, r.2).map_err(err)
}

/// Qwen3-VL on the images and the instruction (`ewam vl` without files):
/// `vl.hidden [1, L, N, D]`, `vl.image_mask [1, N]`, `vl.tokens [1, N]`;
/// with `generate=N`, also `vl.generated [1, n]` (greedy, up to N new ids,
/// as `ewam vl --generate N`). Images are `uint8 [H, W, 3]` arrays.
#[pyfunction]
#[pyo3(signature = (checkpoint, images, prompt, *, generate=None, precision=None, adapter=None))]
#[allow(clippy::too_many_arguments)]
fn vl(
    py: Python<'_>,
    checkpoint: PathBuf,
    images: Vec<Bound<'_, PyAny>>,
    prompt: String,
    generate: Option<usize>,
    precision: Option<String>,
    adapter: Option<String>,
) -> PyResult<Py<PyAny>> {
    let choice = choice(adapter, precision.as_deref())?;
    let images = images
        .iter()
        .enumerate()
        .map(|(i, im)| rgb_of(im, &format!("images[{i}]")))
        .collect::<PyResult<Vec<_>>>()?;
    let arrays = py
        .detach(|| -> ewam::Result<_> {
            let ctx = Context::with_choice(&choice)?;
            let engine = ewam::models::qwen3vl::engine::VlEngine::open(&ctx, &checkpoint, false)?;
            let req = engine.prepare(&images, &prompt)?;
            let (out, generated) = ewam::commands::vl::run_gpu(&ctx, &engine, &req, generate)?;
            ewam::math::check_finite("ewam.vl", "vl.hidden", &out.hidden)?;
            Ok(ewam::commands::vl::vl_arrays_generated(
                &engine.cfg,
                &out,
                generated.as_deref(),
            ))
        })
        .map_err(err)?;
    dict_of_arrays(py, &arrays)
}

/// The Wan2.2 VAE encoder on one camera image (`ewam vae encode` without
/// files): `video.cond_latent [1, z, 1, H/16, W/16]` of the image resized
/// to `height x width` (default: its own size; Catmull-Rom), in [-1, 1].
#[pyfunction]
#[pyo3(signature = (vae, image, *, height=None, width=None, precision=None, adapter=None))]
fn vae_encode(
    py: Python<'_>,
    vae: PathBuf,
    image: &Bound<'_, PyAny>,
    height: Option<usize>,
    width: Option<usize>,
    precision: Option<String>,
    adapter: Option<String>,
) -> PyResult<Py<PyAny>> {
    use ewam::models::wan_vae::engine::VaeEncoder;
    let choice = choice(adapter, precision.as_deref())?;
    let img = rgb_of(image, "image")?;
    let (h, w) = (height.unwrap_or(img.height), width.unwrap_or(img.width));
    let arrays = py
        .detach(|| -> ewam::Result<_> {
            let ctx = Context::with_choice(&choice)?;
            let enc = VaeEncoder::open(&ctx, &vae)?;
            ewam::commands::vae::encode_image(&ctx, &enc, &img, (h, w))
        })
        .map_err(err)?;
    dict_of_arrays(py, &arrays)
}

/// The Wan2.2 VAE decoder on one normalised latent `[z, T, h, w]` (or
/// `[1, z, T, h, w]`; `ewam vae decode` without files): the frames
/// `float32 [3, F, H, W]` in [-1, 1] (`1 + 4 (T - 1)` frames for Wan2.2).
#[pyfunction]
#[pyo3(signature = (vae, latent, *, precision=None, adapter=None))]
fn vae_decode(
    py: Python<'_>,
    vae: PathBuf,
    latent: &Bound<'_, PyAny>,
    precision: Option<String>,
    adapter: Option<String>,
) -> PyResult<Py<PyAny>> {
    let choice = choice(adapter, precision.as_deref())?;
    let mut a = arrays_of(&[("latent", latent.clone())].into_py_dict(py)?)?;
    let arr = a.remove("latent").expect("the one key");
    let data = arr
        .as_f32()
        .ok_or_else(|| err("vae_decode: latent is not a float array"))?
        .to_vec();
    let dims: [usize; 4] = match arr.shape.as_slice() {
        &[z, t, h, w] | &[1, z, t, h, w] => [z, t, h, w],
        other => {
            return Err(err(format!(
                "vae_decode: latent of shape {other:?}, expected [z, T, h, w]"
            )))
        }
    };
    let (shape, frames) = py
        .detach(|| -> ewam::Result<_> {
            let ctx = Context::with_choice(&choice)?;
            let dec = ewam::models::wan_vae::engine::VaeDecoder::open(&ctx, &vae)?;
            if dims[0] != dec.cfg.z_dim || dims[1..].contains(&0) {
                return Err(ewam::Error::shape(
                    "vae_decode",
                    "latent",
                    format!(
                        "[{} (the VAE's z_dim), T >= 1, h >= 1, w >= 1]",
                        dec.cfg.z_dim
                    ),
                    &arr.shape,
                ));
            }
            dec.plan(&ctx, dims[2], dims[3])?;
            let f = dec.decode(&ctx, &data, dims)?;
            let frames = f.to_cthw();
            ewam::math::check_finite("ewam.vae_decode", "video.frames", &frames)?;
            Ok(([f.c, f.t(), f.h, f.w], frames))
        })
        .map_err(err)?;
    let mut out = ewam::files::arrays::Arrays::new();
    out.insert(
        "video.frames".into(),
        ewam::files::arrays::Array::f32(&shape, frames),
    );
    let d = dict_of_arrays(py, &out)?;
    Ok(d.bind(py).get_item("video.frames")?.unbind())
}

/// The autotuner on a weights file's plans (`ewam tune --weights`): every
/// shape class of the plans of `batch` measured (or read from the cache);
/// returns the tuner's table, as `ewam tune` prints it, and the counts.
#[pyfunction]
#[pyo3(signature = (weights, *, batch=vec![1], vl_tokens=192, full=false, precision=None, adapter=None))]
fn tune(
    py: Python<'_>,
    weights: PathBuf,
    batch: Vec<usize>,
    vl_tokens: usize,
    full: bool,
    precision: Option<String>,
    adapter: Option<String>,
) -> PyResult<Py<PyAny>> {
    let mut choice = choice(adapter, precision.as_deref())?;
    choice.tune = Some(if full {
        ewam::tune::TuneMode::Full
    } else {
        ewam::tune::TuneMode::Quick
    });
    let (report, measured, cached, adapter) = py
        .detach(|| -> ewam::Result<_> {
            ewam::commands::tune::check_tune_counts(&batch, vl_tokens)?;
            let file = WeightFile::open(&weights)?;
            let text_len =
                ewam::commands::tune::check_tune_sizes(file.config(), &batch, vl_tokens)?;
            let engine = Engine::new(Context::with_choice(&choice)?, &file, false)?;
            ewam::commands::tune::build_plans(&engine, &batch, vl_tokens, text_len)?;
            let t = engine
                .ctx
                .tuner()
                .ok_or_else(|| ewam::Error::Internal("the context has no tuner".into()))?;
            Ok((
                t.report(),
                t.measured().len(),
                t.entries().len(),
                engine.ctx.describe(),
            ))
        })
        .map_err(err)?;
    let d = PyDict::new(py);
    d.set_item("adapter", adapter)?;
    d.set_item("report", report)?;
    d.set_item("measured", measured)?;
    d.set_item("cached", cached)?;
    Ok(d.into_any().unbind())
}

/// The policy server's backend in this process (`ewam.Policy`'s engine).
#[pyclass(frozen, module = "ewam._ewam")]
struct PolicyCore {
    inner: Arc<InProcess>,
    /// The noise seed of observations that carry no `seed`.
    seed: u64,
}

/// What [`PolicyCore::new`] opens: the policy file and the front ends.
fn open_parts(
    weights: Option<PathBuf>,
    bundle: Option<PathBuf>,
    vl: Option<PathBuf>,
    check_weights: bool,
) -> ewam::Result<(WeightFile, Option<PathBuf>, Option<PathBuf>)> {
    match (bundle, weights) {
        (Some(_), Some(_)) => Err(ewam::Error::arg(
            "Policy",
            "bundle",
            "give either weights or bundle, not both",
        )),
        (Some(dir), None) => {
            let b = ewam::bundle::Bundle::open(&dir)?;
            if check_weights {
                b.check_weights()?;
            }
            Ok((b.policy, Some(b.vl_dir), Some(b.vae_dir)))
        }
        (None, Some(w)) => {
            let file = WeightFile::open(&w)?;
            if check_weights {
                ewam::files::finite::check(&file)?;
            }
            Ok((file, vl, None))
        }
        (None, None) => Err(ewam::Error::arg(
            "Policy",
            "weights",
            "required (or bundle=DIR)",
        )),
    }
}

#[pymethods]
impl PolicyCore {
    #[new]
    #[pyo3(signature = (weights=None, *, bundle=None, vl=None, steps=5, precision=None, seed=0, check_weights=false, max_batch=8, batch_window_ms=2.0, vl_tokens=None, adapter=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        weights: Option<PathBuf>,
        bundle: Option<PathBuf>,
        vl: Option<PathBuf>,
        steps: usize,
        precision: Option<String>,
        seed: u64,
        check_weights: bool,
        max_batch: usize,
        batch_window_ms: f64,
        vl_tokens: Option<usize>,
        adapter: Option<String>,
    ) -> PyResult<PolicyCore> {
        let choice = choice(adapter, precision.as_deref())?;
        if !(batch_window_ms.is_finite() && batch_window_ms >= 0.0) {
            return Err(err(format!(
                "Policy: batch_window_ms = {batch_window_ms} must be finite and >= 0"
            )));
        }
        let inner = py
            .detach(|| -> ewam::Result<InProcess> {
                let (file, vl, vae) = open_parts(weights, bundle, vl, check_weights)?;
                let opts = ServeOptions {
                    steps,
                    max_batch,
                    batch_window: Duration::from_secs_f64(batch_window_ms / 1e3),
                    vl_tokens: vl_tokens.unwrap_or(ewam::serve::DEFAULT_VL_TOKENS),
                    vl,
                    vae,
                    ..Default::default()
                };
                let engine = Engine::new(Context::with_choice(&choice)?, &file, false)?;
                InProcess::start(engine, &opts)
            })
            .map_err(err)?;
        Ok(PolicyCore {
            inner: Arc::new(inner),
            seed,
        })
    }

    /// One observation (openpi's keys, numpy arrays, `prompt`) -> the
    /// server's reply as a dict (`actions`, `phase`, `server_timing`, ...).
    fn infer(&self, py: Python<'_>, obs: &Bound<'_, PyDict>) -> PyResult<Py<PyAny>> {
        let msg = message_of(obs, self.seed)?;
        let inner = self.inner.clone();
        let reply = py.detach(move || inner.infer(&msg)).map_err(err)?;
        value_to_py(py, &convert::decode(&reply)?)
    }

    /// Several observations queued together, so that the worker batches
    /// them (one forward pass per group of compatible observations); the
    /// replies in order. One bad observation fails the whole call before
    /// any runs.
    fn infer_batch(&self, py: Python<'_>, obs: Vec<Bound<'_, PyDict>>) -> PyResult<Vec<Py<PyAny>>> {
        let msgs = obs
            .iter()
            .map(|o| message_of(o, self.seed))
            .collect::<PyResult<Vec<_>>>()?;
        let inner = self.inner.clone();
        let replies = py
            .detach(move || -> std::result::Result<Vec<Vec<u8>>, String> {
                let pending = msgs
                    .iter()
                    .map(|m| inner.submit(m))
                    .collect::<std::result::Result<Vec<_>, _>>()?;
                pending.into_iter().map(|p| inner.wait(p)).collect()
            })
            .map_err(err)?;
        replies
            .iter()
            .map(|r| value_to_py(py, &convert::decode(r)?))
            .collect()
    }

    /// The metadata map a WebSocket client receives on connect, with this
    /// policy's `default_seed` (the seed of observations without one).
    fn metadata(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let m = self.inner.metadata().map_err(err)?;
        let m = value_to_py(py, &convert::decode(&m)?)?;
        m.bind(py).set_item("default_seed", self.seed)?;
        Ok(m)
    }

    /// (requests answered, forward passes run) so far.
    fn counts(&self) -> (u64, u64) {
        self.inner.counts()
    }
}

#[pymodule]
fn _ewam(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("EwamError", m.py().get_type::<EwamError>())?;
    m.add_function(wrap_pyfunction!(adapter_info, m)?)?;
    m.add_function(wrap_pyfunction!(infer, m)?)?;
    m.add_function(wrap_pyfunction!(probe, m)?)?;
    m.add_function(wrap_pyfunction!(vl, m)?)?;
    m.add_function(wrap_pyfunction!(vae_encode, m)?)?;
    m.add_function(wrap_pyfunction!(vae_decode, m)?)?;
    m.add_function(wrap_pyfunction!(tune, m)?)?;
    m.add_class::<PolicyCore>()?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
