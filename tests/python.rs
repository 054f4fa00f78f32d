//! The Python client (`clients/python`) and its `formation` command line,
//! tested by their own pytest suite against this build's binary. `.ci/run`
//! installs the package with its test extras (`pip install
//! './clients/python[test]'`).

use std::path::Path;
use std::process::Command;

#[test]
fn the_python_client_passes_its_tests() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("clients/python");
    let probe =
        Command::new("python3").args(["-c", "import formation_client, pytest, jsonschema, matplotlib"]).output();
    match probe {
        Ok(o) if o.status.success() => {}
        Ok(o) => panic!(
            "the Python client is not installed: pip install './clients/python[test]' (.ci/run does): {}",
            String::from_utf8_lossy(&o.stderr)
        ),
        Err(e) => panic!("python3 is not installed ({e}); .ci/run installs it"),
    }
    let out = Command::new("python3")
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"])
        .current_dir(&dir)
        .env("FORMATION_SERVER", env!("CARGO_BIN_EXE_formation-server"))
        .output()
        .expect("pytest runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("{text}");
    assert!(out.status.success(), "the Python client's tests failed:\n{text}");
    // Every test ran: none was skipped or deselected into a pass.
    assert!(!text.contains("skipped") && !text.contains("deselected"), "{text}");
    assert!(text.contains(" passed"), "{text}");
}
