//! ONNX Runtime's graph optimisation of a model, kept on disk from one run to the next.
//!
//! Building a session of YOLOX-Nano at the `All` level took 33–79 ms on two cores, most of it
//! the graph optimisation (constant folding, fusions, the NCHWc layout); loading the graph
//! ONNX Runtime had optimised before, with optimisation off, took 10–14 ms, and its outputs
//! were bit-identical. The optimised graph depends on the model, ONNX Runtime's build and
//! the CPU (the NCHWc blocking follows the vector width, and ONNX Runtime warns that such a
//! graph is for the machine it was made on), so those three name the file.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use sha2::{Digest, Sha256};

/// Where optimised models are kept: `LIDARLABEL_CACHE_DIR`, else
/// `$XDG_CACHE_HOME/lidarlabel`, else `$HOME/.cache/lidarlabel`. `LIDARLABEL_CACHE_DIR=off`
/// (or empty) keeps nothing.
pub fn default_dir() -> Option<PathBuf> {
    dir_from(|k| std::env::var_os(k))
}

fn dir_from(var: impl Fn(&str) -> Option<std::ffi::OsString>) -> Option<PathBuf> {
    if let Some(d) = var("LIDARLABEL_CACHE_DIR") {
        return (!d.is_empty() && d != "off").then(|| PathBuf::from(d));
    }
    let base = var("XDG_CACHE_HOME")
        .filter(|d| Path::new(d).is_absolute())
        .map(PathBuf::from)
        .or_else(|| var("HOME").map(|h| PathBuf::from(h).join(".cache")))?;
    Some(base.join("lidarlabel"))
}

/// The CPU as far as an optimised graph depends on it: its model name and feature flags.
/// `None` where they cannot be read (no `/proc/cpuinfo`): then nothing is kept, rather than
/// a graph that may not suit the next machine to share the directory.
fn machine() -> Option<&'static str> {
    static M: OnceLock<Option<String>> = OnceLock::new();
    M.get_or_init(|| {
        let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
        // The first processor's lines: the others repeat them on every machine ONNX Runtime
        // supports (it plans for one kind of core).
        let keep = |l: &&str| {
            let key = l.split(':').next().unwrap_or("").trim();
            matches!(
                key,
                "vendor_id" | "model name" | "flags" | "Features" | "CPU part"
            )
        };
        let first: Vec<&str> = info
            .split("\n\n")
            .next()
            .unwrap_or("")
            .lines()
            .filter(keep)
            .collect();
        (!first.is_empty()).then(|| format!("{}\n{}", std::env::consts::ARCH, first.join("\n")))
    })
    .as_deref()
}

/// The file in `dir` that holds the optimised graph of the model with sha256 `model`, made
/// by the ONNX Runtime whose build `runtime` describes (`ort::info()`), on this CPU.
pub fn path_in(dir: &Path, model: &str, runtime: &str) -> Option<PathBuf> {
    path_for(dir, model, runtime, machine()?)
}

fn path_for(dir: &Path, model: &str, runtime: &str, machine: &str) -> Option<PathBuf> {
    let mut h = Sha256::new();
    for part in ["optimisation level all", model, runtime, machine] {
        h.update(part.as_bytes());
        h.update([0u8]);
    }
    let key = format!("{:x}", h.finalize());
    Some(dir.join(format!("{}.optimized.onnx", &key[..32])))
}

/// A name beside `path` for ONNX Runtime to write to, unique to this call, so that sessions
/// built at once never write one file together: it is renamed into place when complete.
pub fn scratch_beside(path: &Path) -> PathBuf {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{}-{n}.partial", std::process::id()));
    path.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_directory_follows_the_environment() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(n, _)| *n == k)
                    .map(|(_, v)| std::ffi::OsString::from(v))
            }
        };
        assert_eq!(
            dir_from(env(&[("LIDARLABEL_CACHE_DIR", "/c"), ("HOME", "/h")])),
            Some(PathBuf::from("/c"))
        );
        assert_eq!(dir_from(env(&[("LIDARLABEL_CACHE_DIR", "off")])), None);
        assert_eq!(dir_from(env(&[("LIDARLABEL_CACHE_DIR", "")])), None);
        assert_eq!(
            dir_from(env(&[("XDG_CACHE_HOME", "/x"), ("HOME", "/h")])),
            Some(PathBuf::from("/x/lidarlabel"))
        );
        // The XDG rule: a relative XDG_CACHE_HOME is ignored.
        assert_eq!(
            dir_from(env(&[("XDG_CACHE_HOME", "rel"), ("HOME", "/h")])),
            Some(PathBuf::from("/h/.cache/lidarlabel"))
        );
        assert_eq!(dir_from(env(&[])), None);
    }

    #[test]
    fn model_runtime_and_cpu_each_name_a_different_file() {
        let d = Path::new("/c");
        let base = path_for(d, "m1", "ort 1.32", "avx2").unwrap();
        assert_eq!(base, path_for(d, "m1", "ort 1.32", "avx2").unwrap());
        for other in [
            path_for(d, "m2", "ort 1.32", "avx2"),
            path_for(d, "m1", "ort 1.33", "avx2"),
            path_for(d, "m1", "ort 1.32", "avx512f"),
        ] {
            assert_ne!(other.unwrap(), base);
        }
        assert!(base.starts_with(d));
        let s1 = scratch_beside(&base);
        assert_ne!(s1, scratch_beside(&base));
        assert_eq!(s1.parent(), base.parent());
    }

    #[test]
    fn this_machine_s_cpu_is_read() {
        // Linux, where the tests run: the CPU is known, so graphs are kept.
        let m = machine().expect("/proc/cpuinfo");
        assert!(m.starts_with(std::env::consts::ARCH));
        assert!(m.lines().count() >= 2, "{m}");
    }
}
