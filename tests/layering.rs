//! The house has one way through it, and this test keeps it so
//! (`cargo test --test layering`):
//!
//! - the simulation core's `Cargo.toml` names no async runtime, web
//!   framework, JSON, logging or I/O crate, and its source touches no file,
//!   socket, clock, thread or terminal;
//! - the service's rooms use only rooms below them, so there is no import
//!   circle: `wire` and `telemetry` at the bottom, then `channels` (a state
//!   as Foxglove's channels) and `session`, then the sinks (`hub`,
//!   `recorder`, which do not know each other), `config`, `registry`,
//!   `cluster` and `experiments`, `http`, and the entry point in `lib.rs`;
//! - `channels` touches no file, socket or clock;
//! - inside `http`, the routes and the two WebSockets do not use each other.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The text of a file without its comments (line comments only: the
/// project does not use block comments).
fn code(path: &Path) -> String {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| match l.find("//") {
            Some(i) => &l[..i],
            None => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn the_core_cannot_name_io_async_json_or_logging() {
    let manifest = std::fs::read_to_string(root().join("crates/formation-core/Cargo.toml")).unwrap();
    let mut section = "";
    let mut deps = Vec::new();
    for line in manifest.lines().map(str::trim) {
        if line.starts_with('[') {
            section = line;
        } else if section == "[dependencies]" && !line.is_empty() && !line.starts_with('#') {
            deps.push(line.split(['=', ' ', '.']).next().unwrap().to_string());
        }
    }
    assert!(deps.contains(&"nalgebra".to_string()), "the manifest was not read: {deps:?}");
    let forbidden = [
        "tokio",
        "async-std",
        "futures",
        "futures-util",
        "axum",
        "hyper",
        "tower",
        "tower-http",
        "reqwest",
        "serde",
        "serde_json",
        "schemars",
        "tracing",
        "log",
        "mcap",
        "chrono",
        "time",
        "libc",
        "mio",
        "tungstenite",
    ];
    for d in &deps {
        assert!(!forbidden.contains(&d.as_str()), "formation-core depends on {d}");
    }

    let mut files = Vec::new();
    rust_files(&root().join("crates/formation-core/src"), &mut files);
    assert!(files.len() > 10);
    for f in files {
        let text = code(&f);
        for banned in [
            "std::fs",
            "std::net",
            "std::thread",
            "std::time",
            "std::process",
            "std::env",
            "println!",
            "eprintln!",
            "std::io",
        ] {
            assert!(!text.contains(banned), "{} uses {banned}", f.display());
        }
    }
}

/// The room of a file under `src/`, and of a `crate::` path.
fn room_of_file(rel: &Path) -> String {
    let parts: Vec<String> = rel.with_extension("").iter().map(|p| p.to_string_lossy().into_owned()).collect();
    match parts.as_slice() {
        [one] => one.clone(),
        [sinks, sink, ..] if sinks == "sinks" && sink != "mod" => format!("sinks::{sink}"),
        [first, ..] => first.clone(),
        [] => unreachable!(),
    }
}

fn rank(room: &str) -> u32 {
    match room {
        "wire" | "telemetry" => 0,
        "admission" => 1,
        "session" => 1,
        "channels" => 1,
        "sinks::hub" | "sinks::recorder" | "sinks" => 2,
        "config" => 3,
        "registry" => 4,
        "cluster" => 5,
        "experiments" => 5,
        "http" => 6,
        "headless" | "probe" | "os" => 0,
        "tokens_file" => 4,
        "lib" => 7,
        other => panic!("a room the layering does not know: {other}; give it its place in tests/layering.rs"),
    }
}

#[test]
fn the_service_rooms_use_only_the_rooms_below_them() {
    let src = root().join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        if rel.starts_with("bin") {
            continue;
        }
        let from = room_of_file(rel);
        let text = code(f);
        for (i, _) in text.match_indices("crate::") {
            let path: String = text[i + "crate::".len()..]
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
                .collect();
            let mut segs = path.split("::");
            let first = segs.next().unwrap_or("");
            let to = if first == "sinks" {
                segs.next().map_or("sinks".to_string(), |s| format!("sinks::{s}"))
            } else {
                first.to_string()
            };
            if to.is_empty() || to == from {
                continue;
            }
            edges.entry(from.clone()).or_default().insert(to);
        }
    }
    assert!(edges.get("http").is_some_and(|e| e.contains("registry")), "nothing was read: {edges:?}");
    for (from, tos) in &edges {
        for to in tos {
            assert!(rank(to) < rank(from), "{from} uses {to}, which is not below it (every edge: {edges:?})");
        }
    }
    // The two sinks do not know each other, and headless knows only the core.
    for (a, b) in [("sinks::hub", "sinks::recorder"), ("sinks::recorder", "sinks::hub")] {
        assert!(!edges.get(a).is_some_and(|e| e.contains(b)), "{a} uses {b}");
    }
    assert!(!edges.contains_key("headless"), "headless uses {:?}", edges.get("headless"));
}

/// The layer of each file of `src/session/`: a file uses only the files
/// of the layers below it. The actor and the wheel are one layer: the
/// wheel ticks actors, and an actor parks itself on the wheel.
fn session_layer(file: &str) -> u32 {
    match file {
        "history" => 0,
        "command" | "decimation" | "sink" | "background" | "shares" => 1,
        "shared" => 2,
        "actor" | "wheel" => 3,
        "handle" | "advance" | "rewind" => 4,
        "mod" => 5,
        other => {
            panic!("a file of session/ the layering does not know: {other}; give it its layer in tests/layering.rs")
        }
    }
}

#[test]
fn the_files_of_a_session_use_only_the_layers_below_them() {
    let dir = root().join("src/session");
    let mut files = Vec::new();
    rust_files(&dir, &mut files);
    let names: BTreeSet<String> =
        files.iter().map(|f| f.file_stem().unwrap().to_string_lossy().into_owned()).filter(|n| n != "mod").collect();
    let mut edges = 0;
    for f in &files {
        let from = f.file_stem().unwrap().to_string_lossy().into_owned();
        let text = code(f);
        // `super::file::Item` and `super::{file::Item, Item}`.
        let mut used = BTreeSet::new();
        for (i, _) in text.match_indices("super::") {
            let rest = &text[i + "super::".len()..];
            let list = match rest.strip_prefix('{') {
                Some(inner) => inner[..inner.find('}').unwrap_or(inner.len())].to_string(),
                None => rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect(),
            };
            for item in list.split(',') {
                let first = item.trim().split("::").next().unwrap_or("").to_string();
                if names.contains(&first) {
                    used.insert(first);
                }
            }
        }
        if from == "mod" {
            continue;
        }
        for to in used {
            edges += 1;
            assert!(
                session_layer(&to) < session_layer(&from)
                    || matches!((from.as_str(), to.as_str()), ("actor", "wheel") | ("wheel", "actor")),
                "session/{from}.rs uses session/{to}.rs, which is not below it"
            );
        }
    }
    assert!(edges >= 5, "too few uses were read ({edges}): is the parsing still right?");
}

#[test]
fn the_routes_and_the_websocket_do_not_use_each_other() {
    let http = root().join("src/http");
    let pairs = [
        ("ws.rs", "sessions"),
        ("sessions.rs", "ws"),
        ("recordings.rs", "ws"),
        ("ws.rs", "recordings"),
        ("ws.rs", "foxglove"),
        ("sessions.rs", "foxglove"),
        ("foxglove/mod.rs", "ws"),
        ("foxglove/mod.rs", "sessions"),
    ];
    for (file, other) in pairs {
        let text = code(&http.join(file));
        for pattern in [format!("super::{other}"), format!("http::{other}")] {
            assert!(!text.contains(&pattern), "http/{file} uses {pattern}");
        }
    }
}

#[test]
fn the_channels_do_no_io() {
    let mut files = Vec::new();
    rust_files(&root().join("src/channels"), &mut files);
    assert!(files.len() >= 4, "{files:?}");
    for f in files {
        let text = code(&f);
        for banned in ["std::fs", "std::net", "std::thread", "Instant::now", "SystemTime", "tokio", "std::io::Write"] {
            assert!(!text.contains(banned), "{} uses {banned}", f.display());
        }
    }
}
