//! The size limits of ARCHITECTURE.md, kept by a test (`cargo test --test
//! sizes`): no production file over 600 lines (unit tests at the end of a
//! file not counted) and no function over 100, in the service, the core,
//! the load tool and the dashboard, but for the exceptions listed there.

use std::path::{Path, PathBuf};

const MAX_FILE_LINES: usize = 600;
const MAX_FUNCTION_LINES: usize = 100;

/// Functions allowed past the limit, with why in ARCHITECTURE.md.
const EXCEPTIONS: &[(&str, &str)] = &[];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn files(dir: &Path, ext: &str, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            files(&path, ext, out);
        } else if path.extension().is_some_and(|e| e == ext) {
            out.push(path);
        }
    }
}

/// The production lines of a file: up to its `#[cfg(test)] mod tests`.
fn production(text: &str) -> Vec<&str> {
    let lines: Vec<&str> = text.lines().collect();
    let end = (0..lines.len())
        .find(|&i| {
            lines[i].trim() == "#[cfg(test)]" && lines.get(i + 1).is_some_and(|l| l.trim().starts_with("mod tests"))
        })
        .unwrap_or(lines.len());
    lines[..end].to_vec()
}

/// The name of the function a line opens, if it opens one: `fn name(` in
/// Rust, `name(…) {` (a method) or `function name(` in JavaScript.
fn opens(line: &str, js: bool) -> Option<String> {
    let t = line.trim_start();
    let ident = |s: &str| s.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect::<String>();
    if !js {
        let i = t.find("fn ")?;
        let before = &t[..i];
        let words_ok = before.split_whitespace().all(|w| {
            matches!(w, "pub" | "async" | "const" | "unsafe") || w.starts_with("pub(") || w == "extern" || w == "\"C\""
        });
        return (words_ok && (i == 0 || before.ends_with(' '))).then(|| ident(&t[i + 3..])).filter(|n| !n.is_empty());
    }
    let t = t.strip_prefix("async ").unwrap_or(t);
    let t = t.strip_prefix("function ").unwrap_or(t);
    let name = ident(t);
    let rest = &t[name.len()..];
    let keyword = matches!(name.as_str(), "if" | "for" | "while" | "switch" | "catch" | "return" | "");
    (!keyword && rest.starts_with('(') && line.trim_end().ends_with('{')).then_some(name)
}

/// Lines from `start` to the brace that closes the one it opens (strings
/// and line comments left out of the count of braces).
fn length(lines: &[&str], start: usize) -> Option<usize> {
    let mut depth = 0i64;
    let mut opened = false;
    for (k, line) in lines[start..].iter().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        let mut in_str = false;
        let mut prev = ' ';
        for c in code.chars() {
            if c == '"' && prev != '\\' {
                in_str = !in_str;
            } else if !in_str && c == '{' {
                depth += 1;
                opened = true;
            } else if !in_str && c == '}' {
                depth -= 1;
            }
            prev = c;
        }
        if !opened && code.contains(';') {
            return None;
        }
        if opened && depth <= 0 {
            return Some(k + 1);
        }
    }
    None
}

#[test]
fn no_production_file_or_function_is_past_the_limits() {
    let root = root();
    let mut all = Vec::new();
    for dir in ["src", "crates/formation-core/src", "tools/formation-load/src"] {
        files(&root.join(dir), "rs", &mut all);
    }
    files(&root.join("clients/web"), "js", &mut all);
    assert!(all.len() > 100, "too few files were read: {}", all.len());
    let mut problems = Vec::new();
    let mut functions = 0;
    for path in &all {
        let rel = path.strip_prefix(&root).unwrap().to_string_lossy().into_owned();
        let text = std::fs::read_to_string(path).unwrap();
        let lines = production(&text);
        if lines.len() > MAX_FILE_LINES {
            problems.push(format!("{rel}: {} lines", lines.len()));
        }
        let js = rel.ends_with(".js");
        for (i, line) in lines.iter().enumerate() {
            let Some(name) = opens(line, js) else { continue };
            let Some(n) = length(&lines, i) else { continue };
            functions += 1;
            if n > MAX_FUNCTION_LINES && !EXCEPTIONS.contains(&(rel.as_str(), name.as_str())) {
                problems.push(format!("{rel}:{}: {name} is {n} lines", i + 1));
            }
        }
    }
    assert!(functions > 1000, "too few functions were read: {functions}");
    assert!(
        problems.is_empty(),
        "past the limits (split by role, or list it in ARCHITECTURE.md):\n{}",
        problems.join("\n")
    );
}

#[test]
fn the_measure_sees_a_long_function_and_a_long_file() {
    let body = "    x += 1;\n".repeat(MAX_FUNCTION_LINES);
    let text = format!("fn long() {{\n{body}}}\n");
    let lines = production(&text);
    assert_eq!(opens(lines[0], false).as_deref(), Some("long"));
    assert_eq!(length(&lines, 0), Some(MAX_FUNCTION_LINES + 2));
    let js = "  draw(now) {\n    if (x) {\n      y();\n    }\n  }\n";
    let lines = production(js);
    assert_eq!(opens(lines[0], true).as_deref(), Some("draw"));
    assert_eq!(opens(lines[1], true), None);
    assert_eq!(length(&lines, 0), Some(5));
    let tests = "fn a() {}\n#[cfg(test)]\nmod tests {\n}\n";
    assert_eq!(production(tests).len(), 1);
}
