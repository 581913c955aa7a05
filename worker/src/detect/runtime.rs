//! Where ONNX Runtime's shared library is found (`ort` loads it at run time): the path the user
//! names (`--ort-lib`, then `ORT_DYLIB_PATH`), else `.ort/` as `scripts/setup.sh` installs it
//! (in the working directory or beside the executable), else the `onnxruntime` package of the
//! `python3` on PATH. A named path is never silently replaced by another.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::DetectError;

/// The oldest ONNX Runtime that `ort` 2.0.0-rc.15 loads (it refuses a lower minor version).
pub const MIN_VERSION: (u32, u32) = (1, 22);

/// A library found, how, and its version where the place says it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Located {
    pub path: PathBuf,
    /// `--ort-lib`, `ORT_DYLIB_PATH`, `.ort/` or `python3 onnxruntime`.
    pub how: &'static str,
    pub version: Option<String>,
}

/// `major.minor` of a version string, e.g. `1.32.0` → (1, 32).
fn major_minor(v: &str) -> Option<(u32, u32)> {
    let mut it = v.trim().split('.');
    Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?))
}

/// The directories whose `.ort/` is searched: the working directory, then the executable's
/// directory and its ancestors (a build's `target/debug/` finds the project's `.ort/`).
fn dot_ort_dirs() -> Vec<PathBuf> {
    let mut c = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        c.push(cwd);
    }
    if let Ok(exe) = std::env::current_exe() {
        c.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    c
}

/// The library inside a Python `onnxruntime` package directory: `capi/libonnxruntime.so*`
/// (the wheel ships only the versioned name).
fn in_python_package(pkg: &Path) -> Option<PathBuf> {
    let capi = pkg.join("capi");
    let mut libs: Vec<PathBuf> = std::fs::read_dir(&capi)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n == "libonnxruntime.so" || n.starts_with("libonnxruntime.so."))
        })
        .collect();
    libs.sort();
    libs.into_iter().next()
}

/// The `onnxruntime` package of `python` (a command on PATH or a path): its library, or why
/// there is none to use.
pub fn from_python(python: &str) -> Result<Located, String> {
    let o = Command::new(python)
        .args([
            "-c",
            "import os, onnxruntime as o; print(o.__version__); print(os.path.dirname(o.__file__))",
        ])
        .output()
        .map_err(|e| format!("{python}: not runnable ({e})"))?;
    if !o.status.success() {
        return Err(format!("{python}: no onnxruntime package"));
    }
    let text = String::from_utf8_lossy(&o.stdout);
    let mut lines = text.lines();
    let (Some(version), Some(dir)) = (lines.next(), lines.next()) else {
        return Err(format!("{python}: onnxruntime says nothing of itself"));
    };
    let version = version.trim().to_string();
    if major_minor(&version).is_none_or(|v| v < MIN_VERSION) {
        return Err(format!(
            "{python}: onnxruntime {version} in {dir} is older than {}.{} (skipped)",
            MIN_VERSION.0, MIN_VERSION.1
        ));
    }
    let pkg = PathBuf::from(dir.trim());
    let path = in_python_package(&pkg)
        .ok_or_else(|| format!("{python}: onnxruntime {version} has no capi/libonnxruntime.so"))?;
    Ok(Located {
        path,
        how: "python3 onnxruntime",
        version: Some(version),
    })
}

/// Finds ONNX Runtime in the order of the module doc; the error names every place tried.
pub fn locate(explicit: Option<&Path>) -> Result<Located, DetectError> {
    let named = |p: PathBuf, how: &'static str| {
        if p.is_file() {
            Ok(Located {
                path: p,
                how,
                version: None,
            })
        } else {
            Err(DetectError::RuntimeNotFound {
                looked: format!("{how} {} (no such file)", p.display()),
            })
        }
    };
    if let Some(p) = explicit {
        return named(p.to_path_buf(), "--ort-lib");
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return named(PathBuf::from(p), "ORT_DYLIB_PATH");
    }
    let dirs = dot_ort_dirs();
    for d in &dirs {
        let lib = d.join(".ort").join("libonnxruntime.so");
        if lib.is_file() {
            let version = std::fs::read_to_string(d.join(".ort").join("VERSION"))
                .ok()
                .map(|v| v.trim().to_string());
            return Ok(Located {
                path: lib,
                how: ".ort/",
                version,
            });
        }
    }
    let mut looked = vec![format!(
        ".ort/libonnxruntime.so in {}",
        dirs.iter()
            .map(|d| d.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    )];
    match from_python("python3") {
        Ok(l) => return Ok(l),
        Err(why) => looked.push(why),
    }
    Err(DetectError::RuntimeNotFound {
        looked: looked.join("; "),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_compare_by_major_and_minor() {
        assert_eq!(major_minor("1.32.0"), Some((1, 32)));
        assert_eq!(major_minor("1.9"), Some((1, 9)));
        assert!(major_minor("1.9.1").unwrap() < MIN_VERSION);
        assert!(major_minor("1.22.0").unwrap() >= MIN_VERSION);
        assert!(major_minor("2.0.0").unwrap() >= MIN_VERSION);
        assert_eq!(major_minor("dev"), None);
    }

    /// A fake `python3` that reports a package of `version` whose `capi/` holds the wheel's
    /// file names.
    fn fake_python(dir: &Path, version: &str) -> PathBuf {
        let pkg = dir.join("site/onnxruntime");
        std::fs::create_dir_all(pkg.join("capi")).unwrap();
        for f in [
            "libonnxruntime_providers_shared.so",
            "libonnxruntime.so.1.32.0",
            "onnxruntime_pybind11_state.so",
        ] {
            std::fs::write(pkg.join("capi").join(f), b"").unwrap();
        }
        let py = dir.join("python3");
        std::fs::write(
            &py,
            format!("#!/bin/sh\necho {version}\necho {}\n", pkg.display()),
        )
        .unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&py, std::fs::Permissions::from_mode(0o755)).unwrap();
        py
    }

    #[test]
    fn a_python_package_gives_its_library_unless_too_old() {
        let dir = tempfile::tempdir().unwrap();
        let py = fake_python(dir.path(), "1.32.0");
        let l = from_python(py.to_str().unwrap()).unwrap();
        assert_eq!(
            l.path,
            dir.path()
                .join("site/onnxruntime/capi/libonnxruntime.so.1.32.0")
        );
        assert_eq!(l.version.as_deref(), Some("1.32.0"));
        let old = tempfile::tempdir().unwrap();
        let py = fake_python(old.path(), "1.16.3");
        let e = from_python(py.to_str().unwrap()).unwrap_err();
        assert!(e.contains("1.16.3") && e.contains("older than 1.22"), "{e}");
        let e = from_python("/nonexistent/python3").unwrap_err();
        assert!(e.contains("not runnable"), "{e}");
    }
}
