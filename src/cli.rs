//! The `ewam` command line.

use clap::{Parser, Subcommand};
use ewam_kernels::Gpu;

use crate::context::{AdapterChoice, Context, OPTIONAL_FEATURES};
use crate::Result;

#[derive(Parser, Debug)]
#[command(
    name = "ewam",
    version,
    about = "Portable GPU inference for EWAM world-action robot policies"
)]
pub struct Cli {
    /// Use the adapter whose name contains NAME (case-insensitive).
    #[arg(long, global = true, value_name = "NAME")]
    pub adapter: Option<String>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print the adapter the engine uses, its features and key limits.
    Info {
        /// Also list every adapter present.
        #[arg(long)]
        all: bool,
    },
}

/// Run the CLI; returns the process exit code.
pub fn main() -> i32 {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("error: {e}");
            1
        }
    }
}

pub fn run(cli: Cli) -> Result<()> {
    let choice = AdapterChoice {
        name: cli.adapter.clone(),
    };
    match cli.command {
        Command::Info { all } => info(&choice, all),
    }
}

fn info(choice: &AdapterChoice, all: bool) -> Result<()> {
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
