//! The detectors a worker offers to jobs, by name. A job config names a detector, never a
//! file (`crate::job_config`): the operator installs models on the workers (`--model`, the
//! default, and `--models DIR`), and a worker maps the name to its file when it claims a job.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// What the API may say of a model: its name and content hash, never where it lies.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelRecord {
    pub name: String,
    pub sha256: String,
}

/// The default detector, YOLOX-Nano (Apache-2.0, `worker/models/`), built into the binary so
/// that a run needs no model file and works from any directory.
pub const EMBEDDED_MODEL: &[u8] = include_bytes!("../../models/yolox_nano.onnx");
/// The embedded model's name, as jobs and summaries name it.
pub const EMBEDDED_MODEL_NAME: &str = "yolox_nano";

/// The embedded model's name and sha256 (hashed once: 3.7 MB).
pub fn embedded_record() -> &'static ModelRecord {
    static R: std::sync::OnceLock<ModelRecord> = std::sync::OnceLock::new();
    R.get_or_init(|| ModelRecord {
        name: EMBEDDED_MODEL_NAME.into(),
        sha256: format!("{:x}", Sha256::digest(EMBEDDED_MODEL)),
    })
}

/// One installed model.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    pub record: ModelRecord,
    /// Its file; `None` = the embedded model.
    pub path: Option<PathBuf>,
    /// `NAME.names` beside the model: its class names, one per line.
    pub class_names: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum ModelsError {
    #[error("cannot read model {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("models directory {0}: no .onnx file in it")]
    Empty(PathBuf),
    #[error("model file {path}: '{name}' is not a model name (letters, digits, '.', '_', '-'; at most 64, starting with a letter or digit)")]
    BadName { path: PathBuf, name: String },
    #[error("two models are named '{0}'")]
    Duplicate(String),
}

/// Whether `s` can name a model: a file stem, never a path (no `/`, no `..` alone).
pub fn is_model_name(s: &str) -> bool {
    let b = s.as_bytes();
    (1..=64).contains(&b.len())
        && b[0].is_ascii_alphanumeric()
        && b.iter()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, b'.' | b'_' | b'-'))
}

pub(crate) fn sha256_file(path: &Path) -> Result<String, ModelsError> {
    let io = |source| ModelsError::Io {
        path: path.into(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf).map_err(io)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(format!("{:x}", h.finalize()))
}

impl Model {
    /// No model: what a run that detects nothing (boxes from the bag's topics), or a check
    /// that reads no file, is given.
    pub fn none() -> Model {
        Model {
            record: ModelRecord {
                name: String::new(),
                sha256: String::new(),
            },
            path: None,
            class_names: None,
        }
    }

    /// The model built into the binary.
    pub fn embedded() -> Model {
        Model {
            record: embedded_record().clone(),
            path: None,
            class_names: None,
        }
    }

    /// The model at `path`, named by its file stem.
    pub fn open(path: &Path) -> Result<Model, ModelsError> {
        let name = path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or_default()
            .to_string();
        if !is_model_name(&name) {
            return Err(ModelsError::BadName {
                path: path.into(),
                name,
            });
        }
        let names = path.with_extension("names");
        Ok(Model {
            record: ModelRecord {
                name,
                sha256: sha256_file(path)?,
            },
            path: Some(path.into()),
            class_names: names.is_file().then_some(names),
        })
    }
}

/// The models of a worker: the default (for jobs that name none) and the named ones, the
/// default among them.
#[derive(Debug, Clone, PartialEq)]
pub struct Models {
    default: Model,
    named: BTreeMap<String, Model>,
}

impl Models {
    /// `default` is the model of jobs that name none (`None` = the embedded one); every
    /// `*.onnx` of `dir` joins it, by file stem.
    pub fn new(default: Option<&Path>, dir: Option<&Path>) -> Result<Models, ModelsError> {
        let default = match default {
            Some(p) => Model::open(p)?,
            None => Model::embedded(),
        };
        let mut named = BTreeMap::from([(default.record.name.clone(), default.clone())]);
        if let Some(dir) = dir {
            let io = |source| ModelsError::Io {
                path: dir.into(),
                source,
            };
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(io)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "onnx") && p.is_file())
                .collect();
            files.sort();
            if files.is_empty() {
                return Err(ModelsError::Empty(dir.into()));
            }
            for f in files {
                let m = Model::open(&f)?;
                match named.get(&m.record.name) {
                    // The default found again in the directory is one model.
                    Some(d) if d.record == m.record => {}
                    Some(_) => return Err(ModelsError::Duplicate(m.record.name)),
                    None => {
                        named.insert(m.record.name.clone(), m);
                    }
                }
            }
        }
        Ok(Models { default, named })
    }

    pub fn default_model(&self) -> &Model {
        &self.default
    }

    /// The model a job asks for: its name, or the default.
    pub fn get(&self, name: Option<&str>) -> Option<&Model> {
        match name {
            None => Some(&self.default),
            Some(n) => self.named.get(n),
        }
    }

    /// Every model, the default included, by name.
    pub fn records(&self) -> Vec<ModelRecord> {
        self.named.values().map(|m| m.record.clone()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_file_stems_never_paths() {
        for ok in ["yolox_nano", "yolov8n-coco.v2", "A1"] {
            assert!(is_model_name(ok), "{ok}");
        }
        for bad in [
            "",
            "/etc/hostname",
            "../m",
            ".hidden",
            "a/b",
            "a\\b",
            "a b",
            "m\0",
            &"x".repeat(65),
        ] {
            assert!(!is_model_name(bad), "{bad:?}");
        }
    }

    #[test]
    fn a_directory_names_its_models_and_hashes_them() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.onnx"), b"model a").unwrap();
        std::fs::write(dir.path().join("b.onnx"), b"model b").unwrap();
        std::fs::write(dir.path().join("b.names"), "car\nperson\n").unwrap();
        std::fs::write(dir.path().join("notes.txt"), "not a model").unwrap();
        let m = Models::new(Some(&dir.path().join("a.onnx")), Some(dir.path())).unwrap();
        let names: Vec<String> = m.records().into_iter().map(|r| r.name).collect();
        assert_eq!(names, ["a", "b"]);
        assert_eq!(m.get(None).unwrap().record.name, "a");
        let b = m.get(Some("b")).unwrap();
        // sha256("model b"), as `sha256sum` gives it.
        assert_eq!(
            b.record.sha256,
            "edb66ad36d417fddc847957fb7080fb106bd4de3aaea4596dc8caef5956e922a"
        );
        assert_ne!(b.record.sha256, m.get(Some("a")).unwrap().record.sha256);
        assert_eq!(b.class_names.as_deref(), Some(&*dir.path().join("b.names")));
        assert_eq!(b.path.as_deref(), Some(&*dir.path().join("b.onnx")));
        assert!(m.get(Some("notes")).is_none());
        assert!(m.get(Some("/etc/hostname")).is_none());
    }

    #[test]
    fn the_embedded_model_is_yolox_nano_as_models_md_hashes_it() {
        let m = Models::new(None, None).unwrap();
        let d = m.default_model();
        assert_eq!(d.path, None);
        assert_eq!(d.record.name, "yolox_nano");
        // ../shared/models/MODELS.md
        assert_eq!(
            d.record.sha256,
            "d39bee73564e338080378b0ad567fbb40e818b55bbfaf971de82a0267ed16b8a"
        );
        assert_eq!(EMBEDDED_MODEL.len(), 3_713_911);
        assert_eq!(m.get(Some("yolox_nano")), Some(d));
    }

    #[test]
    fn an_empty_directory_or_a_clash_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let other = tempfile::tempdir().unwrap();
        std::fs::write(other.path().join("a.onnx"), b"one").unwrap();
        assert!(matches!(
            Models::new(Some(&other.path().join("a.onnx")), Some(dir.path())),
            Err(ModelsError::Empty(_))
        ));
        std::fs::write(dir.path().join("a.onnx"), b"another").unwrap();
        assert!(matches!(
            Models::new(Some(&other.path().join("a.onnx")), Some(dir.path())),
            Err(ModelsError::Duplicate(n)) if n == "a"
        ));
    }
}
