//! `ewam info`: the adapter the engine uses, its features and key limits.

use ewam_kernels::{Gpu, Precision};

use crate::context::{AdapterChoice, Context, OPTIONAL_FEATURES};
use crate::Result;

/// Arguments of `ewam info`.
#[derive(clap::Args, Debug, Clone)]
pub struct InfoArgs {
    /// Also list every adapter present.
    #[arg(long)]
    pub all: bool,
}

/// `ewam info`.
pub fn run(choice: &AdapterChoice, a: &InfoArgs) -> Result<()> {
    let all = a.all;
    if all {
        println!("adapters present (preference order):");
        for a in crate::context::adapters() {
            let i = a.get_info();
            println!(
                "  {} ({}, {:?}, driver {} {})",
                i.name,
                i.backend.to_str(),
                i.device_type,
                i.driver,
                i.driver_info
            );
        }
    }
    let ctx = Context::with_choice(choice)?;
    let i = ctx.adapter_info();
    let l = ctx.limits();
    println!("adapter:      {}", i.name);
    println!("backend:      {}", i.backend.to_str());
    println!(
        "device type:  {:?}{}",
        i.device_type,
        if ctx.is_software() { " (software)" } else { "" }
    );
    println!("driver:       {} {}", i.driver, i.driver_info);
    let used = ctx.features();
    let names: Vec<String> = FEATURE_NAMES
        .iter()
        .filter(|(f, _)| OPTIONAL_FEATURES.contains(*f))
        .map(|(f, n)| format!("{}{}", if used.contains(*f) { "+" } else { "-" }, n))
        .collect();
    println!("features:     {} (+ requested, - absent)", names.join(" "));
    println!("cooperative matrices: {}", cooperative_line(&ctx));
    println!(
        "precision:    {} (GEMM {}){}",
        ctx.precision(),
        match ctx.precision() {
            Precision::F16 => "on the matrix units",
            Precision::F32 => "on the SIMT units",
        },
        if choice.precision.is_none() {
            ", the adapter's default"
        } else {
            ""
        }
    );
    println!(
        "subgroup size: {}..{}",
        i.subgroup_min_size, i.subgroup_max_size
    );
    println!("limits:");
    println!(
        "  max_storage_buffer_binding_size    {} ({} MiB)",
        l.max_storage_buffer_binding_size,
        l.max_storage_buffer_binding_size >> 20
    );
    println!(
        "  max_buffer_size                    {} ({} MiB)",
        l.max_buffer_size,
        l.max_buffer_size >> 20
    );
    println!(
        "  max_storage_buffers_per_shader_stage {}",
        l.max_storage_buffers_per_shader_stage
    );
    println!(
        "  max_compute_workgroup_storage_size {}",
        l.max_compute_workgroup_storage_size
    );
    println!(
        "  max_compute_invocations_per_workgroup {}",
        l.max_compute_invocations_per_workgroup
    );
    println!(
        "  max_compute_workgroups_per_dimension {}",
        l.max_compute_workgroups_per_dimension
    );
    println!(
        "  min_storage_buffer_offset_alignment {}",
        l.min_storage_buffer_offset_alignment
    );
    Ok(())
}

/// `ewam info`'s cooperative-matrix line: the configurations the device was
/// opened with, `off (EWAM_COOP=off; ...)` when the adapter has some but the
/// switch keeps them off, else `none`.
fn cooperative_line(ctx: &Context) -> String {
    let list = |v: &[wgpu::CooperativeMatrixProperties]| {
        v.iter()
            .map(crate::context::describe_cooperative)
            .collect::<Vec<_>>()
            .join(", ")
    };
    let used = ctx.cooperative_matrices();
    if !used.is_empty() {
        return format!("{} (requested)", list(used));
    }
    let adapter = ctx.adapter();
    if adapter
        .features()
        .contains(crate::context::COOPERATIVE_FEATURE)
    {
        let offered = adapter.cooperative_matrix_properties();
        if !offered.is_empty() {
            return format!("off (EWAM_COOP=off; the adapter has {})", list(&offered));
        }
    }
    "none".into()
}

const FEATURE_NAMES: &[(wgpu::Features, &str)] = &[
    (wgpu::Features::SHADER_F16, "shader-f16"),
    (wgpu::Features::SUBGROUP, "subgroups"),
    (wgpu::Features::TIMESTAMP_QUERY, "timestamp-query"),
    (
        wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS,
        "timestamp-query-inside-encoders",
    ),
    (
        wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES,
        "timestamp-query-inside-passes",
    ),
];
