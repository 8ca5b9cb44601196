//! Finding the ONNX Runtime shared library and creating the process-wide ort environment once.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};

use anyhow::{anyhow, bail, Context};
use ort::environment::Environment;

/// Environment variable naming the ONNX Runtime library file directly.
pub const DYLIB_ENV: &str = "ORT_DYLIB_PATH";

#[cfg(target_os = "windows")]
fn is_ort_library(name: &str) -> bool {
    name.eq_ignore_ascii_case("onnxruntime.dll")
}
#[cfg(target_os = "macos")]
fn is_ort_library(name: &str) -> bool {
    name.starts_with("libonnxruntime.") && name.ends_with(".dylib")
}
#[cfg(not(any(target_os = "windows", target_os = "macos")))]
fn is_ort_library(name: &str) -> bool {
    // `libonnxruntime.so` or versioned `libonnxruntime.so.1.32.0`; not the
    // `libonnxruntime_providers_*.so` plugins next to it.
    name == "libonnxruntime.so" || name.starts_with("libonnxruntime.so.")
}

/// The ONNX Runtime library inside an `onnxruntime` Python package directory (`.../onnxruntime`).
fn library_in_package(pkg: &Path) -> Option<PathBuf> {
    let capi = pkg.join("capi");
    let mut found: Vec<PathBuf> = std::fs::read_dir(&capi)
        .ok()?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_str().is_some_and(is_ort_library))
        .map(|e| e.path())
        .collect();
    // Deterministic choice; the shortest name is the unversioned link when both exist.
    found.sort_by_key(|p| (p.as_os_str().len(), p.clone()));
    found.into_iter().next()
}

/// `site-packages` folders of a virtual environment root (`.venv`).
fn site_packages(venv: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    // Windows layout.
    out.push(venv.join("Lib").join("site-packages"));
    if let Ok(entries) = std::fs::read_dir(venv.join("lib")) {
        let mut dirs: Vec<PathBuf> = entries
            .filter_map(|e| e.ok())
            .filter(|e| {
                e.file_name()
                    .to_str()
                    .is_some_and(|n| n.starts_with("python3"))
            })
            .map(|e| e.path().join("site-packages"))
            .collect();
        // Newest Python first: compare by length, then name, so "python3.12" beats "python3.9".
        dirs.sort_by_key(|p| std::cmp::Reverse((p.as_os_str().len(), p.clone())));
        out.extend(dirs);
    }
    out
}

fn library_in_venv(venv: &Path) -> Option<PathBuf> {
    site_packages(venv)
        .iter()
        .find_map(|sp| library_in_package(&sp.join("onnxruntime")))
}

/// Locate the ONNX Runtime shared library, in this order:
/// 1. `ORT_DYLIB_PATH` if set (it must then name an existing file);
/// 2. `onnxruntime/capi/libonnxruntime.so*` in the site-packages of `$VIRTUAL_ENV`, then of
///    `./.venv`, then of `.venv` next to any ancestor of the executable (so
///    `target/debug/material-transfer` finds the repository's `.venv`);
/// 3. the package of whatever `python3` is on the PATH.
pub fn find_onnxruntime() -> anyhow::Result<PathBuf> {
    find_from(std::env::var_os(DYLIB_ENV), std::env::var_os("VIRTUAL_ENV"))
}

/// `find_onnxruntime` with the two environment variables passed in (testable without touching
/// the process environment).
fn find_from(
    dylib_env: Option<OsString>,
    virtual_env: Option<OsString>,
) -> anyhow::Result<PathBuf> {
    if let Some(p) = dylib_env.filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        bail!("{DYLIB_ENV} is set to {}, which is not a file; point it at libonnxruntime.so (or unset it)", p.display());
    }

    let mut venvs: Vec<PathBuf> = Vec::new();
    if let Some(v) = virtual_env.filter(|v| !v.is_empty()) {
        venvs.push(PathBuf::from(v));
    }
    if let Ok(cwd) = std::env::current_dir() {
        venvs.push(cwd.join(".venv"));
    }
    if let Ok(exe) = std::env::current_exe() {
        let exe = exe.canonicalize().unwrap_or(exe);
        venvs.extend(exe.ancestors().skip(1).map(|a| a.join(".venv")));
    }
    for venv in &venvs {
        if let Some(lib) = library_in_venv(venv) {
            return Ok(lib);
        }
    }

    if let Ok(out) = Command::new("python3")
        .args([
            "-c",
            "import onnxruntime,os;print(os.path.dirname(onnxruntime.__file__))",
        ])
        .output()
    {
        if out.status.success() {
            let dir = String::from_utf8_lossy(&out.stdout).trim().to_string();
            if let Some(lib) = library_in_package(Path::new(&dir)) {
                return Ok(lib);
            }
        }
    }

    bail!(
        "ONNX Runtime was not found: install it into the project's virtual environment \
         (`python3 -m venv .venv && .venv/bin/pip install onnxruntime`, version 1.20 or newer) \
         or set {DYLIB_ENV} to the path of libonnxruntime.so"
    )
}

/// The environment and the library file it was loaded from.
static ENV: OnceLock<(Environment, PathBuf)> = OnceLock::new();
static INIT: Mutex<()> = Mutex::new(());

/// Load ONNX Runtime (see `find_onnxruntime`) and create the process-wide environment. Safe to
/// call many times and from many threads: only the first successful call does the work. A failed
/// call can be retried (e.g. after fixing `ORT_DYLIB_PATH`).
pub fn init() -> anyhow::Result<()> {
    environment().map(|_| ())
}

/// The process-wide ort environment, created on first use; sessions are built from it
/// (`ort::session::Session::builder(environment()?)`).
pub fn environment() -> anyhow::Result<&'static Environment> {
    if let Some((env, _)) = ENV.get() {
        return Ok(env);
    }
    // Serialise initialisation: ort allows one environment per process, a second `build` fails.
    let _guard = INIT.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((env, _)) = ENV.get() {
        return Ok(env);
    }
    let path = find_onnxruntime()?;
    // ort's builder errors are not all Send + Sync; keep their text only.
    let env = ort::init_from(&path)
        .map_err(|e| anyhow!(e.to_string()))
        .with_context(|| format!("loading ONNX Runtime from {}", path.display()))?
        .with_name("material-transfer")
        .build()
        .map_err(|e| anyhow!(e.to_string()))
        .with_context(|| format!("creating the ONNX Runtime environment ({})", path.display()))?;
    tracing::info!(library = %path.display(), "ONNX Runtime loaded");
    Ok(&ENV.get_or_init(|| (env, path)).0)
}

/// The library `init` loaded, if it has run successfully (for logs and the health endpoint).
pub fn loaded_library() -> Option<&'static Path> {
    ENV.get().map(|(_, p)| p.as_path())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_name_filter() {
        #[cfg(not(any(target_os = "windows", target_os = "macos")))]
        {
            assert!(is_ort_library("libonnxruntime.so"));
            assert!(is_ort_library("libonnxruntime.so.1.32.0"));
            assert!(!is_ort_library("libonnxruntime_providers_shared.so"));
            assert!(!is_ort_library("onnxruntime.py"));
        }
    }

    #[test]
    fn finds_library_in_a_fake_venv() {
        let dir = tempfile::tempdir().unwrap();
        let capi = dir
            .path()
            .join(".venv/lib/python3.11/site-packages/onnxruntime/capi");
        std::fs::create_dir_all(&capi).unwrap();
        #[cfg(not(any(target_os = "windows", target_os = "macos")))]
        {
            std::fs::write(capi.join("libonnxruntime_providers_shared.so"), b"").unwrap();
            std::fs::write(capi.join("libonnxruntime.so.1.32.0"), b"").unwrap();
            let lib = library_in_venv(&dir.path().join(".venv")).unwrap();
            assert_eq!(lib.file_name().unwrap(), "libonnxruntime.so.1.32.0");
        }
        assert!(library_in_venv(&dir.path().join("missing")).is_none());
    }

    fn repo_venv_python() -> Option<PathBuf> {
        let py = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
        py.is_file().then_some(py)
    }

    /// init() with the repository's .venv (pip's onnxruntime), then a real session on a tiny
    /// ONNX graph written by the venv's `onnx` package. Skips when the .venv is absent.
    #[test]
    fn init_and_run_a_tiny_session() {
        let Some(python) = repo_venv_python() else {
            eprintln!("skipping: no .venv in the repository");
            return;
        };
        let venv = python.parent().unwrap().parent().unwrap();
        if std::env::var_os(DYLIB_ENV).is_none() && library_in_venv(venv).is_none() {
            eprintln!("skipping: onnxruntime is not installed in .venv");
            return;
        }
        init().expect("init");
        init().expect("second init is a no-op");
        assert!(loaded_library().is_some());
        let env = environment().unwrap();
        assert!(std::ptr::eq(env, environment().unwrap()));
        // Concurrent callers get the same environment.
        let handles: Vec<_> = (0..4)
            .map(|_| std::thread::spawn(|| environment().map(|e| e as *const _ as usize)))
            .collect();
        let addrs: Vec<usize> = handles
            .into_iter()
            .map(|h| h.join().unwrap().unwrap())
            .collect();
        assert!(addrs.iter().all(|&a| a == env as *const _ as usize));

        let dir = tempfile::tempdir().unwrap();
        let model = dir.path().join("add.onnx");
        let script = "import sys, onnx\n\
from onnx import helper, TensorProto\n\
x = helper.make_tensor_value_info('x', TensorProto.FLOAT, [2, 3])\n\
y = helper.make_tensor_value_info('y', TensorProto.FLOAT, [2, 3])\n\
node = helper.make_node('Add', ['x', 'x'], ['y'])\n\
g = helper.make_graph([node], 'double', [x], [y])\n\
m = helper.make_model(g, opset_imports=[helper.make_opsetid('', 17)])\n\
m.ir_version = 8\n\
onnx.save(m, sys.argv[1])\n";
        let status = Command::new(&python)
            .arg("-c")
            .arg(script)
            .arg(&model)
            .status();
        match status {
            Ok(s) if s.success() => {}
            _ => {
                eprintln!("skipping the session part: the .venv python could not write an ONNX file (onnx missing?)");
                return;
            }
        }
        let mut session = ort::session::Session::builder(env)
            .map_err(|e| anyhow!(e.to_string()))
            .unwrap()
            .commit_from_file(&model)
            .map_err(|e| anyhow!(e.to_string()))
            .unwrap();
        let input = ndarray::Array2::<f32>::from_shape_fn((2, 3), |(i, j)| (i * 3 + j) as f32);
        let tensor = ort::value::Tensor::from_array(input.clone()).unwrap();
        let outputs = session.run(ort::inputs!["x" => tensor]).unwrap();
        let y = outputs["y"].try_extract_array::<f32>().unwrap();
        let expect = (&input * 2.0).into_dyn();
        assert_eq!(y.to_owned(), expect);
    }

    #[test]
    fn dylib_env_var_wins_and_is_checked() {
        let err = find_from(Some("/nope/libonnxruntime.so".into()), None)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("ORT_DYLIB_PATH") && err.contains("/nope"),
            "{err}"
        );
        let file = tempfile::NamedTempFile::new().unwrap();
        let found = find_from(Some(file.path().as_os_str().to_owned()), None).unwrap();
        assert_eq!(found, file.path());
    }

    #[test]
    fn virtual_env_is_searched() {
        let dir = tempfile::tempdir().unwrap();
        let capi = dir
            .path()
            .join("lib/python3.12/site-packages/onnxruntime/capi");
        std::fs::create_dir_all(&capi).unwrap();
        #[cfg(not(any(target_os = "windows", target_os = "macos")))]
        {
            std::fs::write(capi.join("libonnxruntime.so.1.99.0"), b"").unwrap();
            let found = find_from(None, Some(dir.path().as_os_str().to_owned())).unwrap();
            assert_eq!(found, capi.join("libonnxruntime.so.1.99.0"));
        }
    }
}
