//! The GPU context: adapter selection, device, pipeline cache, error capture.
//!
//! Adapter choice, in order: `--adapter NAME` (case-insensitive substring of
//! the adapter name), then `WGPU_ADAPTER_NAME`, then the best device type
//! present (discrete > integrated > virtual > other > CPU). `WGPU_BACKEND`
//! restricts the backends (default: Vulkan, Metal, DX12) and
//! `WGPU_POWER_PREF=low` prefers integrated over discrete GPUs. A software
//! adapter (device type CPU, e.g. llvmpipe) is used when no GPU exists, and the
//! engine says so once on stderr.
//!
//! The device is opened with every optional feature the kernels can use that
//! the adapter has (shader-f16, subgroups, timestamp queries) and with limits
//! raised to the adapter's. Every wgpu call that can fail runs under error
//! scopes and returns [`Error::Gpu`]; errors that escape a scope (e.g. in a
//! submit from another thread) are collected by the uncaptured-error hook and
//! reported by [`Context::check`].
//!
//! Cooperative matrices (tensor cores): when the adapter has wgpu's
//! `EXPERIMENTAL_COOPERATIVE_MATRIX` (Vulkan `VK_KHR_cooperative_matrix`, e.g.
//! Mesa 26's lavapipe under `tools/mesa-next-run`; Metal simdgroup matrices)
//! the device is opened with it, and [`Context::cooperative_matrices`] lists
//! the adapter's configurations (M x N x K, A/B and C component types).
//! `EWAM_COOP=off` keeps the feature off. Adapters without it open exactly as
//! before: same features, experimental features disabled.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use ewam_kernels::gpu::{scoped, Dispatch, Gpu, PipelineKey};
use ewam_kernels::shaders::Shader;
use ewam_kernels::{Error, GpuErrorKind, Precision, Result};

use crate::tune::{self, TuneMode, Tuner};

/// Features the kernels use when the adapter offers them.
pub const OPTIONAL_FEATURES: wgpu::Features = wgpu::Features::SHADER_F16
    .union(wgpu::Features::SUBGROUP)
    .union(wgpu::Features::TIMESTAMP_QUERY)
    .union(wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS)
    .union(wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES);

/// The cooperative-matrix feature, requested when the adapter has it (see
/// [`Context::cooperative_matrices`]); its shaders also need `SHADER_F16`
/// for f16 operands, which [`OPTIONAL_FEATURES`] already requests.
pub const COOPERATIVE_FEATURE: wgpu::Features = wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX;

/// The naga validation capabilities of a device opened with `features`
/// (pass [`OPTIONAL_FEATURES`] for everything the engine may request), so
/// the shader test validates exactly what a device would accept.
///
/// `SHADER_F16 -> SHADER_FLOAT16`, `SUBGROUP -> SUBGROUP`,
/// `SUBGROUP_BARRIER -> SUBGROUP_BARRIER` (not requested today: no shader uses
/// subgroup barriers), `EXPERIMENTAL_COOPERATIVE_MATRIX -> COOPERATIVE_MATRIX`
/// (not in [`OPTIONAL_FEATURES`]: see [`COOPERATIVE_FEATURE`]).
/// `SHADER_FLOAT16_IN_FLOAT32` is always on: the kernels
/// decode f16 weights with `unpack2x16float`, which is core WebGPU; naga gates
/// it behind this capability and wgpu grants it on every adapter with
/// `DownlevelFlags::SHADER_F16_IN_F32`.
pub fn naga_capabilities(features: wgpu::Features) -> wgpu::naga::valid::Capabilities {
    use wgpu::naga::valid::Capabilities as Caps;
    let mut caps = Caps::SHADER_FLOAT16_IN_FLOAT32;
    caps.set(
        Caps::SHADER_FLOAT16,
        features.contains(wgpu::Features::SHADER_F16),
    );
    caps.set(Caps::SUBGROUP, features.contains(wgpu::Features::SUBGROUP));
    caps.set(
        Caps::SUBGROUP_BARRIER,
        features.contains(wgpu::Features::SUBGROUP_BARRIER),
    );
    caps.set(
        Caps::COOPERATIVE_MATRIX,
        features.contains(COOPERATIVE_FEATURE),
    );
    caps
}

/// How to pick an adapter.
#[derive(Debug, Clone, Default)]
pub struct AdapterChoice {
    /// Case-insensitive substring of the adapter name.
    pub name: Option<String>,
    /// Arithmetic of GEMM and attention; `None`: the adapter's default
    /// ([`Context::default_precision`]: f16 where the matrix units are).
    pub precision: Option<Precision>,
    /// What the autotuner may do (default: `EWAM_TUNE`, see [`crate::tune`]).
    pub tune: Option<TuneMode>,
}

static SOFTWARE_NOTICE: AtomicBool = AtomicBool::new(false);

/// A device, its queue and the engine's caches.
pub struct Context {
    adapter: wgpu::Adapter,
    info: wgpu::AdapterInfo,
    device: wgpu::Device,
    queue: wgpu::Queue,
    limits: wgpu::Limits,
    features: wgpu::Features,
    cooperative: Vec<wgpu::CooperativeMatrixProperties>,
    precision: Precision,
    tuner: Option<Tuner>,
    modules: Mutex<HashMap<&'static str, Arc<wgpu::ShaderModule>>>,
    pipelines: Mutex<HashMap<String, Arc<wgpu::ComputePipeline>>>,
    uncaptured: Arc<Mutex<Vec<String>>>,
    dummy: wgpu::Buffer,
    dummy_rw: wgpu::Buffer,
    /// The split-K workspace ([`Gpu::scratch`]).
    scratch: Mutex<Option<Arc<wgpu::Buffer>>>,
    /// Command buffers submitted so far ([`Context::submissions`]).
    submitted: std::sync::atomic::AtomicU64,
}

impl std::fmt::Debug for Context {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Context")
            .field("adapter", &self.info.name)
            .finish()
    }
}

fn type_rank(t: wgpu::DeviceType, low_power: bool) -> u32 {
    match (t, low_power) {
        (wgpu::DeviceType::DiscreteGpu, false) | (wgpu::DeviceType::IntegratedGpu, true) => 0,
        (wgpu::DeviceType::IntegratedGpu, false) | (wgpu::DeviceType::DiscreteGpu, true) => 1,
        (wgpu::DeviceType::VirtualGpu, _) => 2,
        (wgpu::DeviceType::Other, _) => 3,
        (wgpu::DeviceType::Cpu, _) => 4,
    }
}

/// Whether the engine may use cooperative matrices: `EWAM_COOP=off` (or
/// `0`, `false`, `no`) says no; anything else, or unset, yes.
pub fn cooperative_allowed() -> bool {
    !matches!(
        std::env::var("EWAM_COOP")
            .map(|v| v.to_ascii_lowercase())
            .as_deref(),
        Ok("off" | "0" | "false" | "no")
    )
}

/// The cooperative-matrix configurations to open `adapter` with: the
/// adapter's own when it has the feature and [`cooperative_allowed`], else
/// none (and the feature stays off).
fn cooperative_configs(adapter: &wgpu::Adapter) -> Vec<wgpu::CooperativeMatrixProperties> {
    if !adapter.features().contains(COOPERATIVE_FEATURE) || !cooperative_allowed() {
        return Vec::new();
    }
    adapter.cooperative_matrix_properties()
}

/// One configuration as `MxNxK A*B->C`, e.g. `8x8x8 f16*f16->f32`
/// (`saturating` appended when the adapter says so).
pub fn describe_cooperative(p: &wgpu::CooperativeMatrixProperties) -> String {
    let name = |t: wgpu::CooperativeScalarType| match t {
        wgpu::CooperativeScalarType::F32 => "f32",
        wgpu::CooperativeScalarType::F16 => "f16",
        wgpu::CooperativeScalarType::I32 => "i32",
        wgpu::CooperativeScalarType::U32 => "u32",
    };
    format!(
        "{}x{}x{} {ab}*{ab}->{}{}",
        p.m_size,
        p.n_size,
        p.k_size,
        name(p.cr_type),
        if p.saturating_accumulation {
            " saturating"
        } else {
            ""
        },
        ab = name(p.ab_type),
    )
}

/// The instance the engine uses: backends from `WGPU_BACKEND`, else primary.
pub fn instance() -> wgpu::Instance {
    quiet_wsi();
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    desc.flags = wgpu::InstanceFlags::from_build_config().with_env();
    wgpu::Instance::new(desc)
}

/// Runtime checks naga adds to the shaders.
fn shader_checks() -> wgpu::ShaderRuntimeChecks {
    let mut c = wgpu::ShaderRuntimeChecks::checked();
    match std::env::var("EWAM_CHECKS").as_deref() {
        Ok("nobounds") => c.bounds_checks = false,
        Ok("noloop") => c.force_loop_bounding = false,
        Ok("none") => c = wgpu::ShaderRuntimeChecks::unchecked(),
        _ => {}
    }
    c
}

/// Mesa's window-system code prints "XDG_RUNTIME_DIR is invalid" on every
/// instance when the variable is unset (headless machines, CI). The engine
/// never presents, so point it at the temp dir once, before any driver loads.
fn quiet_wsi() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if cfg!(target_os = "linux") && std::env::var_os("XDG_RUNTIME_DIR").is_none() {
            std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
        }
    });
}

/// All adapters the instance sees, in the engine's preference order.
pub fn adapters() -> Vec<wgpu::Adapter> {
    let inst = instance();
    let mut list = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
    let low_power = matches!(
        wgpu::PowerPreference::from_env(),
        Some(wgpu::PowerPreference::LowPower)
    );
    list.sort_by_key(|a| type_rank(a.get_info().device_type, low_power));
    list
}

impl Context {
    /// Open the default adapter (see the module docs for the order) at the
    /// f32 precision, the exact path the tests and benches compare against.
    pub fn new() -> Result<Context> {
        Context::with_choice(&AdapterChoice {
            precision: Some(Precision::F32),
            ..AdapterChoice::default()
        })
    }

    /// Open the adapter `choice` names (else the default one) at the
    /// precision it asks for, else the adapter's default
    /// ([`Context::default_precision`]); every command opens its context here.
    pub fn with_choice(choice: &AdapterChoice) -> Result<Context> {
        let list = adapters();
        if list.is_empty() {
            return Err(Error::NoAdapter {
                reason: "no Vulkan, Metal or DX12 adapter found (on Linux without a GPU install \
                         mesa-vulkan-drivers for the llvmpipe software adapter)"
                    .into(),
            });
        }
        let wanted = choice.name.clone().or_else(|| {
            std::env::var("WGPU_ADAPTER_NAME")
                .ok()
                .filter(|s| !s.is_empty())
        });
        let adapter = match wanted {
            Some(w) => {
                let lw = w.to_lowercase();
                let names: Vec<String> = list.iter().map(|a| a.get_info().name).collect();
                match list
                    .into_iter()
                    .find(|a| a.get_info().name.to_lowercase().contains(&lw))
                {
                    Some(a) => a,
                    None => {
                        return Err(Error::AdapterNotFound {
                            wanted: w,
                            available: names.join(", "),
                        })
                    }
                }
            }
            None => list.into_iter().next().expect("non-empty adapter list"),
        };
        let mode = match choice.tune {
            Some(m) => m,
            None => TuneMode::from_env()?,
        };
        let ctx = Context::from_adapter(adapter)?.with_tuner(mode, &tune::default_path())?;
        let precision = choice.precision.unwrap_or_else(|| ctx.default_precision());
        ctx.with_precision(precision)
    }

    /// This context with an autotuner in `mode` whose cache is `path`.
    pub fn with_tuner(mut self, mode: TuneMode, path: &std::path::Path) -> Result<Context> {
        self.tuner = Some(Tuner::new(mode, path, &self.info)?);
        Ok(self)
    }

    /// The autotuner, if the context has one.
    pub fn tuner(&self) -> Option<&Tuner> {
        self.tuner.as_ref()
    }

    /// This context with GEMM and attention built for `precision`; f16 needs
    /// the matrix units ([`ewam_kernels::coop::unusable`] says why not).
    pub fn with_precision(mut self, precision: Precision) -> Result<Context> {
        if precision == Precision::F16 {
            if let Some(why) = ewam_kernels::coop::unusable(&self) {
                return Err(Error::arg(
                    "--precision f16",
                    "adapter",
                    format!(
                        "the matrix units of {:?} cannot be used: {why}; use --precision f32",
                        self.info.name
                    ),
                ));
            }
        }
        self.precision = precision;
        Ok(self)
    }

    /// The precision used when none is asked for (the one rule, for
    /// [`Context::with_choice`] and [`Context::for_profile`]): f16 where the
    /// matrix units are there, else f32.
    pub fn default_precision(&self) -> Precision {
        if ewam_kernels::gpu::coop_tile(self).is_some() {
            Precision::F16
        } else {
            Precision::F32
        }
    }

    /// A context that builds launches as the engine would on the simulated
    /// adapter `p` ([`ewam_kernels::profiles`]) without that adapter: a
    /// device of wgpu's noop backend (which validates every shader, pipeline
    /// and bind group, and runs nothing) that reports `p`'s name, subgroup
    /// range, features, limits and cooperative-matrix configurations to the
    /// kernels' choices. No tuner: the fixed heuristics decide. For the plan
    /// report (`ewam plan`); buffers hold host memory, so plans are built
    /// with placeholder weights ([`crate::models::ewam::DeviceWeights::placeholder`]).
    pub fn for_profile(
        p: &ewam_kernels::profiles::AdapterProfile,
        precision: Option<Precision>,
    ) -> Result<Context> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = wgpu::Backends::NOOP;
        // The noop device reports the profile's own limits and features, so
        // wgpu validates every launch against them too.
        desc.backend_options.noop = wgpu::NoopBackendOptions {
            enable: true,
            limits: Some(p.limits.clone()),
            features: Some(p.features),
            device_type: Some(p.info.device_type),
            subgroup_min_size: Some(p.info.subgroup_min_size),
            subgroup_max_size: Some(p.info.subgroup_max_size),
        };
        let inst = wgpu::Instance::new(desc);
        let adapter =
            pollster::block_on(inst.request_adapter(&wgpu::RequestAdapterOptions::default()))
                .map_err(|e| Error::NoAdapter {
                    reason: format!("wgpu's noop backend for the profile `{}`: {e}", p.name),
                })?;
        let mut ctx = Context::open(adapter, p.features, p.cooperative.clone())?;
        ctx.info = p.info.clone();
        ctx.limits = p.limits.clone();
        ctx.features = p.features;
        if !p.features.contains(COOPERATIVE_FEATURE) {
            ctx.cooperative.clear();
        }
        let precision = precision.unwrap_or_else(|| ctx.default_precision());
        ctx.with_precision(precision)
    }

    /// Open a device on this adapter with the optional features it has and
    /// its full limits.
    pub fn from_adapter(adapter: wgpu::Adapter) -> Result<Context> {
        let features = adapter.features() & OPTIONAL_FEATURES;
        let cooperative = cooperative_configs(&adapter);
        Context::open(adapter, features, cooperative)
    }

    /// Open a device on `adapter` with `features` (and the cooperative
    /// feature when `cooperative` is not empty) and the adapter's limits.
    fn open(
        adapter: wgpu::Adapter,
        features: wgpu::Features,
        cooperative: Vec<wgpu::CooperativeMatrixProperties>,
    ) -> Result<Context> {
        let info = adapter.get_info();
        let mut features = features & OPTIONAL_FEATURES;
        let experimental_features = if cooperative.is_empty() {
            wgpu::ExperimentalFeatures::disabled()
        } else {
            features |= COOPERATIVE_FEATURE;
            // SAFETY: the token only permits requesting EXPERIMENTAL_*
            // features; the one requested is COOPERATIVE_FEATURE, and only
            // on an adapter that reports it with configurations. Its unsafety
            // is possible UB from bugs in wgpu's implementation when the
            // feature is *used*: only shaders that declare
            // `enable wgpu_cooperative_matrix;` use it (none of the engine's
            // default kernels; the tests/coop_adapter.rs check does), naga
            // validates them, and `EWAM_COOP=off` opens the device without it.
            unsafe { wgpu::ExperimentalFeatures::enabled() }
        };
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("ewam"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features,
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Device {
            adapter: info.name.clone(),
            message: e.to_string(),
        })?;
        let uncaptured = Arc::new(Mutex::new(Vec::new()));
        let sink = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string());
            }
        }));
        if info.device_type == wgpu::DeviceType::Cpu
            && info.backend != wgpu::Backend::Noop
            && !SOFTWARE_NOTICE.swap(true, Ordering::Relaxed)
        {
            eprintln!(
                "ewam: no GPU adapter found; using the software adapter {} ({}), which runs kernels on the CPU",
                info.name,
                info.backend.to_str()
            );
        }
        let dummy_buffer = |label| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: 256,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::UNIFORM,
                mapped_at_creation: false,
            })
        };
        let dummy = dummy_buffer("dummy");
        let dummy_rw = dummy_buffer("dummy_rw");
        Ok(Context {
            adapter,
            info,
            device,
            queue,
            limits,
            features,
            cooperative,
            precision: Precision::F32,
            tuner: None,
            modules: Mutex::new(HashMap::new()),
            pipelines: Mutex::new(HashMap::new()),
            uncaptured,
            dummy,
            dummy_rw,
            scratch: Mutex::new(None),
            submitted: std::sync::atomic::AtomicU64::new(0),
        })
    }

    pub fn adapter(&self) -> &wgpu::Adapter {
        &self.adapter
    }

    /// The cooperative-matrix configurations the device was opened for
    /// (`C[M,N] = A[M,K] * B[K,N] + C`: `m_size`, `n_size`, `k_size`,
    /// `ab_type`, `cr_type`), as the adapter reports them; empty when the
    /// adapter has no cooperative matrices or `EWAM_COOP=off`. Non-empty
    /// means [`COOPERATIVE_FEATURE`] is enabled on the device.
    pub fn cooperative_matrices(&self) -> &[wgpu::CooperativeMatrixProperties] {
        &self.cooperative
    }

    /// True on a software adapter (device type CPU).
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// A one-line description: `name (backend, device type)`.
    pub fn describe(&self) -> String {
        format!(
            "{} ({}, {:?})",
            self.info.name,
            self.info.backend.to_str(),
            self.info.device_type
        )
    }

    /// Fail with any error that escaped the error scopes since the last check.
    pub fn check(&self) -> Result<()> {
        let mut v = self
            .uncaptured
            .lock()
            .map_err(|_| Error::Internal("error sink poisoned".into()))?;
        if v.is_empty() {
            return Ok(());
        }
        let msg = v.join("; ");
        v.clear();
        Err(Error::Gpu {
            context: "uncaptured".into(),
            kind: GpuErrorKind::Validation,
            message: msg,
        })
    }

    fn module(&self, shader: &'static Shader) -> Result<Arc<wgpu::ShaderModule>> {
        let mut cache = self
            .modules
            .lock()
            .map_err(|_| Error::Internal("module cache poisoned".into()))?;
        if let Some(m) = cache.get(shader.name) {
            return Ok(m.clone());
        }
        let checks = shader_checks();
        let m = scoped(
            &self.device,
            &format!("shader {}.wgsl", shader.name),
            || {
                let desc = wgpu::ShaderModuleDescriptor {
                    label: Some(shader.name),
                    source: wgpu::ShaderSource::Wgsl(shader.source.into()),
                };
                // SAFETY: see `shader_checks`.
                unsafe { self.device.create_shader_module_trusted(desc, checks) }
            },
        )?;
        let m = Arc::new(m);
        cache.insert(shader.name, m.clone());
        Ok(m)
    }

    /// Number of distinct pipelines compiled so far.
    pub fn pipeline_count(&self) -> usize {
        self.pipelines.lock().map(|p| p.len()).unwrap_or(0)
    }

    /// Record `dispatches` into one compute pass, submit and wait.
    pub fn run<'d>(
        &self,
        label: &str,
        dispatches: impl IntoIterator<Item = &'d Dispatch>,
    ) -> Result<()> {
        let mut enc = self.encoder(label);
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(label),
                timestamp_writes: None,
            });
            for d in dispatches {
                d.record(&mut pass);
            }
        }
        self.submit_wait(label, enc)
    }

    /// Run `dispatches` as one compute pass in their own submission and
    /// time it (ms): GPU timestamps at the pass's beginning and end when the
    /// device has timestamp queries (`true`), else the host clock around
    /// submit and wait (`false`).
    pub fn time_pass<'d>(
        &self,
        label: &str,
        dispatches: impl IntoIterator<Item = &'d Dispatch>,
    ) -> Result<(f64, bool)> {
        if !self.features.contains(wgpu::Features::TIMESTAMP_QUERY) {
            let t = std::time::Instant::now();
            self.run(label, dispatches)?;
            return Ok((t.elapsed().as_secs_f64() * 1e3, false));
        }
        let device = &self.device;
        let set = scoped(device, "timestamp queries", || {
            device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some(label),
                ty: wgpu::QueryType::Timestamp,
                count: 2,
            })
        })?;
        let resolve = scoped(device, "timestamp buffer", || {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamp resolve"),
                size: 256,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            })
        })?;
        let out = self.empty("timestamps", &[4], ewam_kernels::Dtype::U32)?;
        let mut enc = self.encoder(label);
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(label),
                timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                    query_set: &set,
                    beginning_of_pass_write_index: Some(0),
                    end_of_pass_write_index: Some(1),
                }),
            });
            for d in dispatches {
                d.record(&mut pass);
            }
        }
        enc.resolve_query_set(&set, 0..2, &resolve, 0);
        enc.copy_buffer_to_buffer(&resolve, 0, &out.buffer, out.offset, 16);
        self.submit_wait(label, enc)?;
        let w = self.download_u32(&out)?;
        let (t0, t1) = (
            w[0] as u64 | (w[1] as u64) << 32,
            w[2] as u64 | (w[3] as u64) << 32,
        );
        let period = self.queue.get_timestamp_period() as f64 * 1e-6; // ms per tick
        Ok((t1.saturating_sub(t0) as f64 * period, true))
    }

    pub fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }

    /// Command buffers submitted through this context so far (uploads
    /// through the queue's write calls excluded): tests count a call's.
    pub fn submissions(&self) -> u64 {
        self.submitted.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Finish and submit without waiting, with errors captured.
    pub fn submit(&self, label: &str, enc: wgpu::CommandEncoder) -> Result<wgpu::SubmissionIndex> {
        self.submitted
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        scoped(&self.device, label, || {
            self.queue.submit(Some(enc.finish()))
        })
    }

    /// Finish, submit and block until the GPU is done, with errors captured.
    pub fn submit_wait(&self, label: &str, enc: wgpu::CommandEncoder) -> Result<()> {
        let idx = self.submit(label, enc)?;
        self.wait(label, Some(idx))
    }

    /// Block until submission `idx` (or all work) completes.
    pub fn wait(&self, label: &str, idx: Option<wgpu::SubmissionIndex>) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: idx,
                timeout: None,
            })
            .map_err(|e| Error::Gpu {
                context: label.into(),
                kind: GpuErrorKind::Internal,
                message: e.to_string(),
            })?;
        self.check()
    }
}

impl Gpu for Context {
    fn device(&self) -> &wgpu::Device {
        &self.device
    }
    fn queue(&self) -> &wgpu::Queue {
        &self.queue
    }
    fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }
    fn features(&self) -> wgpu::Features {
        self.features
    }
    fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }
    fn dummy(&self) -> &wgpu::Buffer {
        &self.dummy
    }
    fn cooperative_matrices(&self) -> &[wgpu::CooperativeMatrixProperties] {
        &self.cooperative
    }
    fn precision(&self) -> Precision {
        self.precision
    }
    fn tuned(&self, class: &dyn ewam_kernels::gpu::Tunable) -> Option<String> {
        self.tuner.as_ref()?.lookup(self, class)
    }
    fn upload_bytes(
        &self,
        name: &str,
        shape: &[usize],
        dtype: ewam_kernels::Dtype,
        bytes: &[u8],
    ) -> Result<ewam_kernels::Tensor> {
        Context::upload_bytes(self, name, shape, dtype, bytes)
    }
    fn download_bytes(&self, t: &ewam_kernels::Tensor) -> Result<Vec<u8>> {
        Context::download_bytes(self, t)
    }
    fn run(&self, label: &str, dispatches: &[Dispatch]) -> Result<()> {
        Context::run(self, label, dispatches)
    }
    fn dummy_rw(&self) -> &wgpu::Buffer {
        &self.dummy_rw
    }

    fn scratch(&self, bytes: u64) -> Result<Arc<wgpu::Buffer>> {
        let mut slot = self
            .scratch
            .lock()
            .map_err(|_| Error::Internal("scratch buffer poisoned".into()))?;
        if let Some(b) = slot.as_ref().filter(|b| b.size() >= bytes) {
            return Ok(b.clone());
        }
        let size = bytes.max(4).div_ceil(256) * 256;
        let buf = scoped(&self.device, "split-K workspace", || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("split-K workspace"),
                size,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: false,
            })
        })?;
        let buf = Arc::new(buf);
        *slot = Some(buf.clone());
        Ok(buf)
    }

    fn pipeline(&self, key: &PipelineKey) -> Result<Arc<wgpu::ComputePipeline>> {
        let ck = key.cache_key();
        if let Some(p) = self
            .pipelines
            .lock()
            .map_err(|_| Error::Internal("pipeline cache poisoned".into()))?
            .get(&ck)
        {
            return Ok(p.clone());
        }
        let module = self.module(key.shader)?;
        let p = scoped(&self.device, &format!("pipeline {ck}"), || {
            self.device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(&ck),
                    layout: None,
                    module: &module,
                    entry_point: Some(key.entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &key.constants,
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: None,
                })
        })?;
        let p = Arc::new(p);
        self.pipelines
            .lock()
            .map_err(|_| Error::Internal("pipeline cache poisoned".into()))?
            .insert(ck, p.clone());
        Ok(p)
    }
}
