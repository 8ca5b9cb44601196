//! The library's modules import one way: each top-level module of `src/` may use only the
//! modules below it in `LAYERS`, so the job system never reaches into the HTTP layer, the engine
//! never into the job system, and the runtime and map I/O into neither; and the job system's
//! own modules import each other without a cycle.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// Top to bottom; a module may import the modules of later rows, never of its own or an
/// earlier one (`runtime` and `material` sit side by side).
const LAYERS: &[&[&str]] = &[
    &["cli"],
    &["api"],
    &["service"],
    &["engine"],
    &["job"],
    &["runtime", "material"],
    &["error_code"],
];

fn rank(module: &str) -> Option<usize> {
    LAYERS.iter().position(|row| row.contains(&module))
}

/// A file's module path below the crate root: `src/engine/step/pixel.rs` -> engine, step, pixel.
fn module_path(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    parts
}

/// `line` without its comment and the contents of its string literals.
fn code_of(line: &str) -> String {
    let mut out = String::new();
    let (mut in_str, mut escaped) = (false, false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        if in_str {
            match c {
                _ if escaped => escaped = false,
                '\\' => escaped = true,
                '"' => in_str = false,
                _ => {}
            }
            continue;
        }
        match c {
            '"' => in_str = true,
            '/' if chars.peek() == Some(&'/') => break,
            _ => out.push(c),
        }
    }
    out
}

fn name_at(tail: &str) -> String {
    tail.chars()
        .take_while(|c| c.is_alphanumeric() || *c == '_')
        .collect()
}

/// Each `super::super::...::name` in `code`: how many `super`s, and the name after them.
fn super_paths(code: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(i) = rest.find("super::") {
        rest = &rest[i..];
        let mut ups = 0;
        while let Some(t) = rest.strip_prefix("super::") {
            ups += 1;
            rest = t;
        }
        out.push((ups, name_at(rest)));
    }
    out
}

/// The top-level modules a file's code names, through `crate::x` or through enough `super::`
/// to climb to the crate root (counting the inline modules it is written in).
fn imports(module: &[String], text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut braces = 0usize;
    // Brace depth at which each enclosing inline `mod x {` opened.
    let mut inline: Vec<usize> = Vec::new();
    for line in text.lines() {
        let code = code_of(line);
        let depth = module.len() + inline.len();
        let mut rest = code.as_str();
        while let Some(i) = rest.find("crate::") {
            rest = &rest[i + "crate::".len()..];
            out.insert(name_at(rest));
        }
        for (ups, name) in super_paths(&code) {
            if ups >= depth {
                out.insert(name);
            }
        }
        let trimmed = code.trim_start();
        let opens_mod = (trimmed.starts_with("mod ") || trimmed.starts_with("pub mod "))
            && trimmed.trim_end().ends_with('{');
        if opens_mod {
            inline.push(braces);
        }
        for c in code.chars() {
            match c {
                '{' => braces += 1,
                '}' => {
                    braces = braces.saturating_sub(1);
                    if inline.last() == Some(&braces) {
                        inline.pop();
                    }
                }
                _ => {}
            }
        }
    }
    out
}

/// The modules directly under `parent` (e.g. `service`) that a file of `parent`'s names, through
/// `crate::parent::x` or through exactly enough `super::` to climb to `parent`.
fn sibling_imports(parent: &str, module: &[String], text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let prefix = format!("crate::{parent}::");
    for line in text.lines() {
        let code = code_of(line);
        let mut rest = code.as_str();
        while let Some(i) = rest.find(&prefix) {
            rest = &rest[i + prefix.len()..];
            out.insert(name_at(rest));
        }
        for (ups, name) in super_paths(&code) {
            // A file's own test module (`mod tests`) climbs one more to reach the same place.
            if ups + 1 == module.len() || (ups == module.len() && text.contains("mod tests")) {
                out.insert(name);
            }
        }
    }
    out.remove(&module[1]);
    out
}

/// A cycle among the modules under `parent`, as `a -> b -> a`, if their imports have one.
fn cycle_under(parent: &str, files: &[(Vec<String>, String)]) -> Option<String> {
    let mut edges: std::collections::BTreeMap<String, BTreeSet<String>> = Default::default();
    for (module, text) in files.iter().filter(|(m, _)| m.len() >= 2 && m[0] == parent) {
        edges
            .entry(module[1].clone())
            .or_default()
            .extend(sibling_imports(parent, module, text));
    }
    fn visit(
        n: &str,
        edges: &std::collections::BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<String> {
        if let Some(i) = path.iter().position(|p| p == n) {
            let mut c = path[i..].to_vec();
            c.push(n.to_string());
            return Some(c.join(" -> "));
        }
        if done.contains(n) {
            return None;
        }
        path.push(n.to_string());
        for m in edges.get(n).into_iter().flatten() {
            if let Some(c) = visit(m, edges, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(n.to_string());
        None
    }
    let mut done = BTreeSet::new();
    for n in edges.keys() {
        if let Some(c) = visit(n, &edges, &mut Vec::new(), &mut done) {
            return Some(c);
        }
    }
    None
}

/// Every import that goes up or sideways, as `file: module -> module`.
fn violations(files: &[(Vec<String>, String)]) -> Vec<String> {
    let mut bad = Vec::new();
    for (module, text) in files {
        let Some(own) = rank(&module[0]) else {
            bad.push(format!(
                "{}: `{}` is not in LAYERS",
                module.join("::"),
                module[0]
            ));
            continue;
        };
        for used in imports(module, text) {
            if used == module[0] {
                continue;
            }
            match rank(&used) {
                Some(r) if r > own => {}
                _ => bad.push(format!("{}: {} -> {used}", module.join("::"), module[0])),
            }
        }
    }
    bad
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

#[test]
fn imports_run_one_way() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut paths = Vec::new();
    rust_files(&src, &mut paths);
    let files: Vec<(Vec<String>, String)> = paths
        .iter()
        .map(|p| (module_path(&src, p), std::fs::read_to_string(p).unwrap()))
        // The crate root and the binary put the modules together.
        .filter(|(m, _)| m != &["lib"] && m != &["main"])
        .collect();
    assert!(files.len() > 40, "found only {} files", files.len());
    let bad = violations(&files);
    assert!(
        bad.is_empty(),
        "imports against LAYERS:\n  {}",
        bad.join("\n  ")
    );
}

#[test]
fn the_job_services_modules_import_each_other_without_a_cycle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut paths = Vec::new();
    rust_files(&src.join("service"), &mut paths);
    let files: Vec<(Vec<String>, String)> = paths
        .iter()
        .map(|p| (module_path(&src, p), std::fs::read_to_string(p).unwrap()))
        .collect();
    assert!(files.len() > 15, "found only {} files", files.len());
    assert_eq!(cycle_under("service", &files), None);
    // The check itself sees a cycle through `super::` and through `crate::`.
    let file = |m: &str, text: &str| {
        (
            m.split("::").map(str::to_string).collect::<Vec<_>>(),
            text.to_string(),
        )
    };
    let circle = [
        file("service::job_service", "use super::worker::run;"),
        file("service::worker", "use crate::service::webhook::Hook;"),
        file("service::webhook", "use super::job_service::Shared;"),
        file("service::store::pg", "use crate::service::bridge::Bridge;"),
    ];
    assert_eq!(
        cycle_under("service", &circle).as_deref(),
        Some("job_service -> worker -> webhook -> job_service")
    );
    assert_eq!(cycle_under("service", &circle[1..]), None);
}

#[test]
fn the_check_sees_upward_and_sideways_imports() {
    let file = |m: &str, text: &str| {
        (
            m.split("::").map(str::to_string).collect::<Vec<_>>(),
            text.to_string(),
        )
    };
    let files = [
        file("engine::job_run", "use crate::service::store::SqliteStore;"),
        file(
            "service::worker",
            "let a = crate::api::ApiError::ShuttingDown;",
        ),
        file("runtime::session", "use crate::engine::Graphs;"),
        file("material", "use crate::runtime::Bundle;"),
        file(
            "engine::step::pixel",
            "use super::super::super::api::router;",
        ),
        // Allowed: downward, within the module, and in comments.
        file(
            "api::jobs",
            "use crate::service::JobService; use crate::error_code::ErrorCode;",
        ),
        file("engine::step::pixel", "use super::super::graphs::view4;"),
        file("job::spec", "// unlike crate::service::intake"),
        file("job::spec", "let s = \"crate::service\";"),
        file("error_code", "mod tests {\n    use super::*;\n}"),
        // From a top-level file, one `super` is the crate root.
        file("error_code", "use super::api::ApiError;"),
    ];
    assert_eq!(
        violations(&files),
        [
            "engine::job_run: engine -> service",
            "service::worker: service -> api",
            "runtime::session: runtime -> engine",
            "material: material -> runtime",
            "engine::step::pixel: engine -> api",
            "error_code: error_code -> api",
        ]
    );
}
