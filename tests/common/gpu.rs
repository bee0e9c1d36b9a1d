//! The GPU context of a test binary: one per process, shared by its tests.

use std::sync::OnceLock;

use ewam::Context;

static CTX: OnceLock<Result<Context, String>> = OnceLock::new();

/// The shared context, or `None` when no adapter can be created: the test
/// is then skipped with a message naming it and the error, or fails under
/// CI (see [`super::skip`]). Every GPU test starts with this call.
pub fn ctx() -> Option<&'static Context> {
    match CTX.get_or_init(|| Context::new().map_err(|e| e.to_string())) {
        Ok(c) => Some(c),
        Err(e) => {
            super::skip(&format!("no adapter: {e}"));
            None
        }
    }
}

/// The shared context when it has matrix units (`coop_tile` is set), else
/// `None` after a skip that `EWAM_REQUIRE_COOP=1` turns into a failure (see
/// [`super::skip_unless_required`]).
pub fn coop_ctx() -> Option<&'static Context> {
    let ctx = ctx()?;
    if ewam::kernels::gpu::coop_tile(ctx).is_none() {
        super::skip_unless_required(
            "EWAM_REQUIRE_COOP",
            &format!(
                "no matrix units on {} (run under tools/mesa-next-run)",
                ctx.describe()
            ),
        );
        return None;
    }
    Some(ctx)
}

/// A context of its own at the f16 precision (weights held as f16, f16
/// operands on the matrix units, f32 accumulation) when the adapter has
/// matrix units, else `None` after [`coop_ctx`]'s skip. The precision tests
/// start with this call.
pub fn f16_ctx() -> Option<Context> {
    coop_ctx()?;
    let f16 = Context::new()
        .and_then(|c| c.with_precision(ewam::kernels::Precision::F16))
        .unwrap();
    Some(f16)
}
