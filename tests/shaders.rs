//! Every shader the engine compiles parses and validates with naga under the
//! capabilities the engine requests, as the exact text the pipeline cache
//! compiles (its `shaders/common/` prelude files, then its kernel file). The
//! kernel files on disk are exactly `kernels::shaders::ALL`, each compiled-in
//! source is the concatenation of the files it declares, and every prelude
//! file is used by at least one shader, so this test can neither pass on an
//! empty folder nor miss a file.

use std::path::Path;

use ewam::context::{naga_capabilities, COOPERATIVE_FEATURE, OPTIONAL_FEATURES};
use ewam::kernels::shaders::{Shader, ALL};

/// `(stem, text)` of every `.wgsl` file directly under `dir`, sorted.
fn wgsl_files(dir: &Path) -> Vec<(String, String)> {
    let entries = std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let mut files: Vec<(String, String)> = entries
        .map(|e| e.expect("shaders/ entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
        .map(|p| {
            let stem = p
                .file_stem()
                .expect("file stem")
                .to_string_lossy()
                .into_owned();
            let src =
                std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            (stem, src)
        })
        .collect();
    files.sort();
    files
}

fn shaders_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders")
}

fn text_of<'a>(files: &'a [(String, String)], name: &str, what: &str) -> &'a str {
    files
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, s)| s.as_str())
        .unwrap_or_else(|| panic!("{what} {name}.wgsl not found on disk"))
}

/// naga's verdict on one compiled-in source: its entry points, or the error.
fn validate(s: &Shader) -> Result<Vec<String>, String> {
    let caps = naga_capabilities(OPTIONAL_FEATURES | COOPERATIVE_FEATURE);
    let module = naga::front::wgsl::parse_str(s.source)
        .map_err(|e| format!("{}: {}", s.name, e.emit_to_string(s.source)))?;
    let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps);
    v.validate(&module)
        .map_err(|e| format!("{}: {}", s.name, e.emit_to_string(s.source)))?;
    Ok(module.entry_points.iter().map(|e| e.name.clone()).collect())
}

#[test]
fn every_shader_validates_as_compiled() {
    let kernels = wgsl_files(&shaders_dir());
    assert!(!kernels.is_empty(), "no .wgsl files under shaders/");
    let mut failures = Vec::new();
    let mut validated = 0;
    for s in ALL {
        match validate(s) {
            Ok(entries) => {
                assert!(!entries.is_empty(), "{} has no entry point", s.name);
                eprintln!(
                    "{} (prelude {:?}): valid; entry points {entries:?}",
                    s.name, s.prelude
                );
                validated += 1;
            }
            Err(e) => failures.push(e),
        }
    }
    assert!(
        failures.is_empty(),
        "invalid shaders:\n{}",
        failures.join("\n")
    );
    assert_eq!(
        validated,
        ALL.len(),
        "validated count != shaders::ALL.len()"
    );
    assert_eq!(
        validated,
        kernels.len(),
        "validated count != kernel files on disk"
    );
    let mut compiled: Vec<&str> = ALL.iter().map(|s| s.name).collect();
    compiled.sort();
    let on_disk: Vec<&str> = kernels.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        compiled, on_disk,
        "shaders::ALL names != .wgsl files on disk"
    );
    eprintln!("{validated} shaders validated");
}

#[test]
fn compiled_source_is_prelude_then_kernel_and_every_prelude_file_is_used() {
    let dir = shaders_dir();
    let kernels = wgsl_files(&dir);
    let common = wgsl_files(&dir.join("common"));
    assert!(!common.is_empty(), "no .wgsl files under shaders/common/");
    for (name, text) in &common {
        assert!(
            text.ends_with('\n'),
            "common/{name}.wgsl must end with a newline (it is concatenated)"
        );
    }
    for s in ALL {
        let mut seen = std::collections::BTreeSet::new();
        let mut expected = String::new();
        for p in s.prelude {
            assert!(seen.insert(*p), "{}: prelude {p} listed twice", s.name);
            expected.push_str(text_of(&common, p, "prelude"));
        }
        expected.push_str(text_of(&kernels, s.name, "kernel"));
        assert!(
            s.source == expected,
            "{}: compiled-in source != prelude {:?} + {}.wgsl on disk",
            s.name,
            s.prelude,
            s.name
        );
    }
    let unused: Vec<&str> = common
        .iter()
        .map(|(n, _)| n.as_str())
        .filter(|n| !ALL.iter().any(|s| s.prelude.contains(n)))
        .collect();
    assert!(
        unused.is_empty(),
        "shaders/common/ files no shader declares: {unused:?}"
    );
}
