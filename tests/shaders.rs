//! Every `.wgsl` file under `shaders/` parses and validates with naga under
//! the capabilities the engine requests, and the set of files on disk is
//! exactly the set compiled into the engine (`kernels::shaders::ALL`), so
//! this test can neither pass on an empty folder nor miss a file.

use std::path::Path;

use ewam::context::{naga_capabilities, OPTIONAL_FEATURES};
use ewam::kernels::shaders::ALL;

fn shader_files() -> Vec<(String, String)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let entries = std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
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

#[test]
fn every_shader_file_validates_and_is_compiled_in() {
    let files = shader_files();
    assert!(!files.is_empty(), "no .wgsl files under shaders/");
    let caps = naga_capabilities(OPTIONAL_FEATURES);
    let mut validated = Vec::new();
    let mut failures = Vec::new();
    for (name, src) in &files {
        let module = match naga::front::wgsl::parse_str(src) {
            Ok(m) => m,
            Err(e) => {
                failures.push(format!("{name}.wgsl: {}", e.emit_to_string(src)));
                continue;
            }
        };
        let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps);
        match v.validate(&module) {
            Ok(_) => {
                let entries: Vec<&str> = module
                    .entry_points
                    .iter()
                    .map(|e| e.name.as_str())
                    .collect();
                assert!(!entries.is_empty(), "{name}.wgsl has no entry point");
                eprintln!("{name}.wgsl: valid; entry points {entries:?}");
                validated.push(name.clone());
            }
            Err(e) => failures.push(format!("{name}.wgsl: {}", e.emit_to_string(src))),
        }
    }
    assert!(
        failures.is_empty(),
        "invalid shaders:\n{}",
        failures.join("\n")
    );
    assert_eq!(
        validated.len(),
        files.len(),
        "validated count != files on disk"
    );
    assert_eq!(
        validated.len(),
        ALL.len(),
        "validated count != shaders::ALL.len()"
    );
    let mut compiled: Vec<&str> = ALL.iter().map(|s| s.name).collect();
    compiled.sort();
    let on_disk: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        compiled, on_disk,
        "shaders::ALL names != .wgsl files on disk"
    );
    // What the engine compiles is what was validated here.
    for s in ALL {
        let (_, src) = files
            .iter()
            .find(|(n, _)| n == s.name)
            .expect("name matched above");
        assert_eq!(
            s.source,
            src.as_str(),
            "{}: compiled-in source differs from the file",
            s.name
        );
    }
    eprintln!("{} shaders validated", validated.len());
}
