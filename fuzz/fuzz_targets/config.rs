//! A job config: the pipeline's Config::from_json (with validate) and the service's check
//! (`job_config`: JSON Schema, then the typed JobConfig, which names no file).
#![no_main]

use libfuzzer_sys::fuzz_target;
use lidarlabel_worker::{Config, Model, ModelRecord};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let direct = Config::from_json(text);
    if let Ok(value) = serde_json::from_str::<serde_json::Value>(text) {
        let Ok(job) = lidarlabel_worker::check_job_config(&value) else {
            return;
        };
        // What the API accepts names no file: a detector by name, never a path, and the run
        // config it becomes reads only the model file the worker has under that name.
        if let Some(name) = &job.detector.model {
            assert!(lidarlabel_worker::is_model_name(name), "{text}");
        }
        let model = Model {
            record: ModelRecord {
                name: "worker-model".into(),
                sha256: String::new(),
            },
            path: Some("/worker/models/worker-model.onnx".into()),
            class_names: None,
        };
        let cfg = job.into_config(&model);
        assert!(cfg.validate().is_ok(), "{text}");
        assert_eq!(cfg.detector.model, model.path);
        assert!(cfg.detector.class_names.is_none(), "{text}");
        assert!(
            cfg.detections.as_ref().is_none_or(|d| !d.reads_files()),
            "{text}"
        );
        assert!(
            cfg.calibration.as_ref().is_none_or(|c| c.files.is_empty()),
            "{text}"
        );
        // What the API accepts the pipeline accepts too, and reads the same way.
        if let Ok(mut d) = direct {
            d.detector.model = model.path.clone();
            assert_eq!(d, cfg, "{text}");
        }
    }
});
