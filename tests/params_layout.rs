//! Every Rust parameter block of the kernel crate has the size of the WGSL
//! struct it is uploaded as: the uniform at `@group(0) @binding(0)` of the
//! compiled shader text (prelude included), reflected with naga. A field
//! added on one side only changes one of the two sizes, and the failure names
//! the shader, the struct and both sizes.

use ewam::kernels::shaders::ALL;
use ewam::kernels::{params_layouts, ParamsLayout};

/// Size in bytes of the uniform struct at group 0 binding 0 of the layout's
/// shader, checked to be named `layout.struct_name`; or why not.
fn wgsl_size(layout: &ParamsLayout) -> Result<u32, String> {
    let s = layout.shader;
    let module = naga::front::wgsl::parse_str(s.source)
        .map_err(|e| format!("shader {}: {}", s.name, e.emit_to_string(s.source)))?;
    let binding = naga::ResourceBinding {
        group: 0,
        binding: 0,
    };
    let (_, var) = module
        .global_variables
        .iter()
        .find(|(_, v)| v.binding == Some(binding))
        .ok_or_else(|| format!("shader {}: no variable at @group(0) @binding(0)", s.name))?;
    if var.space != naga::AddressSpace::Uniform {
        return Err(format!(
            "shader {}: @group(0) @binding(0) is in {:?}, not a uniform",
            s.name, var.space
        ));
    }
    let ty = &module.types[var.ty];
    if ty.name.as_deref() != Some(layout.struct_name) {
        return Err(format!(
            "shader {}: the uniform at @group(0) @binding(0) is of type {:?}, not struct {}",
            s.name, ty.name, layout.struct_name
        ));
    }
    Ok(ty.inner.size(module.to_ctx()))
}

/// `Ok` when the Rust block and the WGSL struct have the same size.
fn check(layout: &ParamsLayout) -> Result<(), String> {
    let wgsl = wgsl_size(layout)? as usize;
    if wgsl != layout.rust_size {
        return Err(format!(
            "shader {}: WGSL struct {} is {wgsl} bytes, the Rust parameter block {} bytes",
            layout.shader.name, layout.struct_name, layout.rust_size
        ));
    }
    Ok(())
}

#[test]
fn every_params_block_matches_its_wgsl_struct() {
    let layouts = params_layouts();
    for s in ALL {
        let n = layouts
            .iter()
            .filter(|l| std::ptr::eq(l.shader, *s))
            .count();
        assert_eq!(n, 1, "shader {}: {n} entries in params_layouts()", s.name);
    }
    assert_eq!(layouts.len(), ALL.len(), "params_layouts() != shaders::ALL");
    let failures: Vec<String> = layouts.iter().filter_map(|l| check(l).err()).collect();
    assert!(
        failures.is_empty(),
        "parameter blocks that differ from their WGSL struct:\n{}",
        failures.join("\n")
    );
    for l in &layouts {
        eprintln!(
            "{}: {} = {} bytes",
            l.shader.name, l.struct_name, l.rust_size
        );
    }
}

#[test]
fn a_size_mismatch_is_reported_with_shader_struct_and_both_sizes() {
    let good = params_layouts()[0];
    let wgsl = wgsl_size(&good).expect("the real layout reflects");
    let bad = ParamsLayout {
        rust_size: good.rust_size + 4,
        ..good
    };
    let err = check(&bad).expect_err("a 4-byte difference must be reported");
    for part in [
        good.shader.name.to_string(),
        good.struct_name.to_string(),
        format!("{wgsl} bytes"),
        format!("{} bytes", good.rust_size + 4),
    ] {
        assert!(err.contains(&part), "{err:?} does not name {part:?}");
    }
    let renamed = ParamsLayout {
        struct_name: "NotParams",
        ..good
    };
    let err = check(&renamed).expect_err("a wrong struct name must be reported");
    assert!(
        err.contains("NotParams") && err.contains(good.shader.name),
        "{err}"
    );
}
