//! The binary as a user installs it: copied alone into a directory outside the project, run
//! from another empty directory with no flags but `--out`. The default detector is built in,
//! and ONNX Runtime is found beside the binary, through `ORT_DYLIB_PATH` or in the Python
//! `onnxruntime` of the `python3` on PATH; `doctor` says which.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{bag, read_boxes, root};
use serde_json::Value;

/// A directory outside the project (whose `.ort/` an ancestor search would otherwise find)
/// holding a copy of the test build's binary in `bin/`, and an empty `work/` to run it from.
struct Installed {
    dir: tempfile::TempDir,
}

impl Installed {
    fn new(with_ort: bool) -> Installed {
        let dir = tempfile::Builder::new()
            .prefix("lidarlabel-install-")
            .tempdir_in(std::env::temp_dir())
            .unwrap();
        assert!(!dir.path().starts_with(root()));
        std::fs::create_dir_all(dir.path().join("bin")).unwrap();
        std::fs::create_dir_all(dir.path().join("work")).unwrap();
        std::fs::copy(common::bin(), dir.path().join("bin/lidarlabel")).unwrap();
        if with_ort {
            let ort = dir.path().join("bin/.ort");
            std::fs::create_dir_all(&ort).unwrap();
            for e in std::fs::read_dir(root().join(".ort")).unwrap() {
                let e = e.unwrap();
                let to = ort.join(e.file_name());
                // `std::fs::copy` follows the libonnxruntime.so link: a real file each.
                std::fs::copy(e.path(), to).unwrap();
            }
        }
        Installed { dir }
    }

    fn work(&self) -> PathBuf {
        self.dir.path().join("work")
    }

    /// The copy run from `work/` with a clean environment but `PATH` (and `env`).
    fn run(&self, args: &[&str], path: &str, env: &[(&str, &Path)]) -> Output {
        let mut c = Command::new(self.dir.path().join("bin/lidarlabel"));
        c.current_dir(self.work())
            .env_clear()
            .env("PATH", path)
            .env("HOME", self.dir.path())
            .args(args);
        for (k, v) in env {
            c.env(k, v);
        }
        c.output().unwrap()
    }
}

fn system_path() -> String {
    std::env::var("PATH").unwrap_or_default()
}

fn doctor(i: &Installed, path: &str, env: &[(&str, &Path)]) -> (Output, Value) {
    let o = i.run(&["doctor", "--json"], path, env);
    let v = serde_json::from_slice(&o.stdout).unwrap_or(Value::Null);
    (o, v)
}

fn summary(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn a_copied_binary_labels_a_bag_from_any_directory_with_the_built_in_detector() {
    let i = Installed::new(true);
    let bag = bag("kitti_dev");
    let o = i.run(
        &["run", bag.to_str().unwrap(), "--out", "out"],
        &system_path(),
        &[],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = i.work().join("out");
    let s = summary(&out);
    // The built-in detector, recorded by name and hash (../shared/models/MODELS.md's).
    assert_eq!(s["model"]["name"], "yolox_nano");
    assert_eq!(
        s["model"]["sha256"],
        "d39bee73564e338080378b0ad567fbb40e818b55bbfaf971de82a0267ed16b8a"
    );
    assert!(s["config"]["detector"]["model"].is_null(), "{s}");
    assert!(
        s["detections_source"]
            .as_str()
            .unwrap()
            .contains("yolox_nano (embedded"),
        "{s}"
    );
    // The same boxes as the shared model file gives: the built-in one is that model.
    let file = common::scratch("install-file");
    let o = common::lidarlabel(&[
        "run",
        bag.to_str().unwrap(),
        "--out",
        file.path().join("out").to_str().unwrap(),
        "--model",
        common::shared()
            .join("models/yolox_nano.onnx")
            .to_str()
            .unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (a, b) = (read_boxes(&out), read_boxes(&file.path().join("out")));
    assert!(a.len() >= 2, "{a:?}");
    assert_eq!(a, b);
    assert_eq!(s["objects"], summary(&file.path().join("out"))["objects"]);

    // doctor names what it found: the .ort/ beside the binary, the built-in model.
    let (o, v) = doctor(&i, &system_path(), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(v["onnx_runtime"]["found_by"], ".ort/", "{v}");
    assert_eq!(
        v["onnx_runtime"]["path"],
        i.dir
            .path()
            .join("bin/.ort/libonnxruntime.so")
            .to_str()
            .unwrap()
    );
    assert_eq!(v["onnx_runtime"]["version"], "1.32.0");
    assert!(
        v["onnx_runtime"]["build"]
            .as_str()
            .unwrap()
            .contains("ORT Build Info"),
        "{v}"
    );
    assert_eq!(v["default_model"]["name"], "yolox_nano");
    assert_eq!(v["default_model"]["embedded"], true);
    assert_eq!(v["job_store"]["kind"], "sqlite");
    // The runs above kept ONNX Runtime's optimised graph of the built-in model where doctor
    // says, under the HOME they ran with: one file, however many sessions built it.
    let cache = i.dir.path().join(".cache/lidarlabel");
    assert_eq!(v["optimized_models"]["dir"], cache.to_str().unwrap(), "{v}");
    let kept: Vec<_> = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    // The built-in model and the shared file it was copied from are one model (one sha256).
    assert_eq!(kept.len(), 1, "{kept:?}");
    assert!(kept[0].ends_with(".optimized.onnx"), "{kept:?}");
}

#[test]
fn onnx_runtime_is_found_in_the_python_package_when_nowhere_else() {
    let python = common::python();
    if python == Path::new("python3") {
        panic!("no .venv: run scripts/setup.sh --tests (it installs onnxruntime there)");
    }
    let venv_bin = python.parent().unwrap().to_str().unwrap().to_string();
    let i = Installed::new(false);
    // The venv's python3 first on PATH: its onnxruntime 1.32.0 (tests/python requirements).
    let path = format!("{venv_bin}:/usr/bin:/bin");
    let (o, v) = doctor(&i, &path, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(v["onnx_runtime"]["found_by"], "python3 onnxruntime", "{v}");
    assert_eq!(v["onnx_runtime"]["version"], "1.32.0");
    let lib = v["onnx_runtime"]["path"].as_str().unwrap();
    assert!(lib.contains("onnxruntime/capi/libonnxruntime.so"), "{lib}");
    // And it labels with it.
    let bag = bag("kitti_dev");
    let o = i.run(&["run", bag.to_str().unwrap(), "--out", "out"], &path, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(summary(&i.work().join("out"))["objects"].as_u64().unwrap() >= 2);

    // ORT_DYLIB_PATH comes before it, and a named file that is not there is an error that
    // names it, never replaced by another.
    let lib = root().join(".ort/libonnxruntime.so");
    let (o, v) = doctor(&i, &path, &[("ORT_DYLIB_PATH", &lib)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(v["onnx_runtime"]["found_by"], "ORT_DYLIB_PATH");
    let missing = i.dir.path().join("missing.so");
    let (o, v) = doctor(&i, &path, &[("ORT_DYLIB_PATH", &missing)]);
    assert_eq!(o.status.code(), Some(1));
    let e = v["onnx_runtime"]["error"].as_str().unwrap();
    assert!(e.contains("missing.so"), "{e}");
}

#[test]
fn without_onnx_runtime_doctor_and_run_name_every_place_tried() {
    let i = Installed::new(false);
    // A python3 whose onnxruntime is too old for ort: named and skipped.
    let fake = i.dir.path().join("fakebin");
    std::fs::create_dir_all(fake.join("site/onnxruntime/capi")).unwrap();
    std::fs::write(
        fake.join("site/onnxruntime/capi/libonnxruntime.so.1.16.3"),
        b"",
    )
    .unwrap();
    std::fs::write(
        fake.join("python3"),
        format!(
            "#!/bin/sh\necho 1.16.3\necho {}\n",
            fake.join("site/onnxruntime").display()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(fake.join("python3"), std::fs::Permissions::from_mode(0o755)).unwrap();
    let path = format!("{}:/usr/bin:/bin", fake.display());
    let (o, v) = doctor(&i, &path, &[]);
    assert_eq!(o.status.code(), Some(1), "{v}");
    let e = v["onnx_runtime"]["error"].as_str().unwrap();
    assert!(
        e.contains(".ort/libonnxruntime.so")
            && e.contains(i.work().to_str().unwrap())
            && e.contains("onnxruntime 1.16.3")
            && e.contains("older than 1.22")
            && e.contains("scripts/setup.sh"),
        "{e}"
    );
    // The default model is still there: only the runtime is missing.
    assert_eq!(v["default_model"]["ok"], true);
    let bag = bag("kitti_dev");
    let o = i.run(&["run", bag.to_str().unwrap(), "--out", "out"], &path, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("ONNX Runtime library not found") && err.contains("1.16.3"),
        "{err}"
    );
    assert!(!i.work().join("out").exists());
}
