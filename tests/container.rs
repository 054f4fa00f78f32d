//! The container image's recipe against the tree, without building it
//! (`bash docker/ci.sh build` builds it; .ci/run does both): everything
//! the release build reads is copied into the build stage and sent in the
//! build context, and what must never be sent is not.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(root().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

/// The sources of the build stage's `COPY` lines (from the first `FROM`
/// to the next).
fn copied() -> BTreeSet<String> {
    let dockerfile = read("docker/Dockerfile");
    let build_stage = dockerfile.split("\nFROM ").nth(1).expect("a FROM line");
    assert!(build_stage.starts_with("rust:"), "the first stage is not the Rust build: {build_stage:.40}");
    let mut out = BTreeSet::new();
    for line in build_stage.lines().map(str::trim) {
        if let Some(rest) = line.strip_prefix("COPY ") {
            let words: Vec<&str> = rest.split_whitespace().filter(|w| !w.starts_with("--")).collect();
            assert!(words.len() >= 2, "a COPY with no destination: {line}");
            out.extend(words[..words.len() - 1].iter().map(|w| w.trim_end_matches('/').to_string()));
        }
    }
    assert!(out.contains("Cargo.lock"), "the build stage was not read: {out:?}");
    out
}

fn is_copied(copied: &BTreeSet<String>, rel: &Path) -> bool {
    copied.iter().any(|c| rel.starts_with(c))
}

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if path.is_dir() && name != "target" && name != "node_modules" {
            files(&path, out);
        } else if path.is_file() {
            out.push(path);
        }
    }
}

/// The workspace's members, from the root manifest.
fn members() -> Vec<String> {
    let manifest: toml::Table = read("Cargo.toml").parse().unwrap();
    manifest["workspace"]["members"].as_array().unwrap().iter().map(|m| m.as_str().unwrap().to_string()).collect()
}

/// Every file a Rust source names with `include_str!`/`include_bytes!`
/// (its literal, or the literal pieces of a `concat!` of a prefix and a
/// name), resolved from the including file's folder.
fn included(source: &Path, text: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for mac in ["include_str!(", "include_bytes!("] {
        for (i, _) in text.match_indices(mac) {
            let args = &text[i + mac.len()..];
            let args = args.strip_prefix("concat!(").unwrap_or(args);
            let Some(lit) = args.strip_prefix('"').and_then(|a| a.split('"').next()) else {
                panic!(
                    "{}: {mac} of something other than a literal; teach tests/container.rs to read it",
                    source.display()
                );
            };
            out.push(source.parent().unwrap().join(lit));
        }
    }
    out
}

#[test]
fn the_build_stage_copies_everything_the_build_reads() {
    let copied = copied();
    let root = root();
    // The manifests: every workspace member (cargo reads them all).
    for m in members() {
        assert!(is_copied(&copied, Path::new(&m)), "docker/Dockerfile does not copy the workspace member {m}");
    }
    // What the crates' sources read at compile time, and their build scripts.
    let mut checked = 0;
    for dir in ["src", "crates", "tools", "benches"] {
        let mut all = Vec::new();
        files(&root.join(dir), &mut all);
        for f in all {
            let rel = f.strip_prefix(&root).unwrap();
            if f.file_name().is_some_and(|n| n == "build.rs") {
                assert!(is_copied(&copied, rel), "docker/Dockerfile does not copy the build script {}", rel.display());
            }
            if f.extension().is_none_or(|e| e != "rs") || !is_copied(&copied, rel) {
                continue;
            }
            let text = std::fs::read_to_string(&f).unwrap();
            for inc in included(&f, &text) {
                let inc = normalise(&inc);
                let inc_rel = inc
                    .strip_prefix(&root)
                    .unwrap_or_else(|_| panic!("{} includes {} from outside the tree", rel.display(), inc.display()));
                assert!(
                    is_copied(&copied, inc_rel),
                    "{} includes {}, which docker/Dockerfile does not copy into the build stage (it copies {copied:?})",
                    rel.display(),
                    inc_rel.display()
                );
                checked += 1;
            }
        }
    }
    // The dashboard's assets and the Foxglove schemas at least.
    assert!(checked >= 5, "only {checked} includes were found; the scan is broken");
}

/// `a/b/../c` as `a/c`, without touching the file system.
fn normalise(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for part in p.components() {
        match part {
            std::path::Component::ParentDir => {
                out.pop();
            }
            std::path::Component::CurDir => {}
            other => out.push(other),
        }
    }
    out
}

/// `.dockerignore` in the form it is written in: everything excluded,
/// then the copied folders let in, then exclusions inside them.
#[test]
fn the_build_context_sends_what_is_copied_and_no_secrets() {
    let ignore = read(".dockerignore");
    let lines: Vec<&str> = ignore.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).collect();
    assert_eq!(lines.first(), Some(&"*"), ".dockerignore should start by excluding everything");
    let copied = copied();
    let let_in: BTreeSet<String> =
        lines.iter().filter_map(|l| l.strip_prefix('!')).map(|l| l.trim_end_matches('/').to_string()).collect();
    for c in &copied {
        assert!(let_in.contains(c), "docker/Dockerfile copies {c}, which .dockerignore does not let in");
    }
    for c in &let_in {
        assert!(copied.contains(c), ".dockerignore lets in {c}, which docker/Dockerfile does not copy");
    }
    for secret in ["docker/tokens", "**/target"] {
        assert!(lines.contains(&secret), ".dockerignore does not name {secret}");
    }
    let gitignore = read(".gitignore");
    assert!(gitignore.lines().any(|l| l.trim() == "/docker/tokens"), ".gitignore does not keep docker/tokens out");
}

/// The Kubernetes manifests, validated by `kubernetes-validate` (PyPI,
/// installed by .ci/run) against Kubernetes' own schemas, strictly: no
/// unknown field. A manifest with a misspelt field is refused, so the
/// validator is really looking.
#[test]
fn the_kubernetes_manifests_are_valid() {
    let dir = root().join("deploy/kubernetes");
    let mut manifests: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    manifests.sort();
    assert_eq!(manifests.len(), 2, "{manifests:?}");
    let validate = |files: &[PathBuf]| {
        std::process::Command::new("kubernetes-validate")
            .arg("--strict")
            .args(files)
            .output()
            .expect("kubernetes-validate runs (pip install kubernetes-validate; .ci/run does)")
    };
    let out = validate(&manifests);
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{said}");
    assert_eq!(said.matches(" passed for resource ").count(), 4, "two resources a file: {said}");

    let bad = std::env::temp_dir().join(format!("formation-bad-manifest-{}.yaml", std::process::id()));
    let text = std::fs::read_to_string(dir.join("formation.yaml"))
        .unwrap()
        .replace("terminationGracePeriodSeconds:", "terminationGracePeriod:");
    std::fs::write(&bad, text).unwrap();
    let out = validate(std::slice::from_ref(&bad));
    let _ = std::fs::remove_file(&bad);
    assert!(!out.status.success(), "a misspelt field passed: {}", String::from_utf8_lossy(&out.stdout));
}
