//! The JSON Schemas in schemas/ describe what the code reads and writes.

use crate::common;

use arrow_schema::DataType;
use lidarlabel_worker::{boxes_schema, candidates_schema, frames_schema, points_schema, Config};
use serde_json::Value;

fn load(name: &str) -> Value {
    serde_json::from_str(
        &std::fs::read_to_string(common::root().join("schemas").join(name)).unwrap(),
    )
    .unwrap()
}

/// Every key of the serialised default config is in the schema (and the reverse), with the
/// schema's default equal to the code's, and unknown keys are forbidden at every level.
fn walk(schema: &Value, value: &Value, path: &str) {
    match value {
        Value::Object(map) if schema.get("properties").is_some() => {
            assert_eq!(
                schema["additionalProperties"],
                Value::Bool(false),
                "{path}: unknown fields must be refused"
            );
            let props = schema["properties"].as_object().unwrap();
            let mut a: Vec<&String> = props.keys().collect();
            let mut b: Vec<&String> = map.keys().collect();
            a.sort();
            b.sort();
            assert_eq!(a, b, "{path}: schema and config fields differ");
            for (k, v) in map {
                walk(&props[k], v, &format!("{path}.{k}"));
            }
        }
        _ => {
            let d = &schema["default"];
            let same = match (d, value) {
                (Value::Number(x), Value::Number(y)) => {
                    (x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-6
                }
                _ => d == value,
            };
            assert!(same, "{path}: schema default {d} but the code's is {value}");
        }
    }
}

#[test]
fn config_schema_matches_the_config() {
    let schema = load("config.schema.json");
    let value = serde_json::to_value(Config::default()).unwrap();
    walk(&schema, &value, "config");
    // And the code refuses what the schema refuses.
    assert!(Config::from_json(r#"{"detecter": {}}"#).is_err());
    assert!(Config::from_json(r#"{"detector": {"tiling": "sometimes"}}"#).is_err());
    assert!(Config::from_json(r#"{"denoise": {"method": "dbscan"}}"#).is_err());
    assert_eq!(Config::from_json("{}").unwrap(), Config::default());
}

#[test]
fn job_config_schema_matches_the_job_config_and_takes_no_path() {
    use lidarlabel_worker::JobConfig;
    let schema = load("job_config.schema.json");
    let value = serde_json::to_value(JobConfig::default()).unwrap();
    walk(&schema, &value, "job_config");
    // Every string a job config can hold, found by walking the schema: topics, names and
    // enums. A new string field fails here until someone decides it cannot name a file.
    fn strings(schema: &Value, root: &Value, path: &str, out: &mut Vec<String>) {
        if let Some(r) = schema.get("$ref").and_then(|r| r.as_str()) {
            let target = root.pointer(r.trim_start_matches('#')).unwrap();
            return strings(target, root, path, out);
        }
        let types: Vec<&str> = match &schema["type"] {
            Value::String(t) => vec![t.as_str()],
            Value::Array(a) => a.iter().filter_map(|t| t.as_str()).collect(),
            _ => vec![],
        };
        if types.contains(&"string") && schema.get("enum").is_none() {
            let pattern = schema["pattern"].as_str().unwrap_or("");
            out.push(format!("{path} {pattern}").trim_end().to_string());
        }
        if let Some(props) = schema.get("properties").and_then(|p| p.as_object()) {
            for (k, v) in props {
                strings(v, root, &format!("{path}/{k}"), out);
            }
        }
        if let Some(v) = schema.get("additionalProperties").filter(|v| v.is_object()) {
            strings(v, root, &format!("{path}/*"), out);
        }
        if let Some(v) = schema.get("items").filter(|v| v.is_object()) {
            strings(v, root, &format!("{path}/[]"), out);
        }
    }
    let mut found = Vec::new();
    strings(&schema, &schema, "", &mut found);
    found.sort();
    assert_eq!(
        found,
        [
            "/calibration/cameras/[]/topic",
            "/camera_info/*",
            "/cameras/[]",
            "/detections/topics/*",
            "/detector/classes/[]",
            "/detector/model ^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$",
            "/lidar",
        ],
        "string fields of the job config: each must be a topic, a name or an enum, never a path"
    );
    // The run config's path fields are unknown to a job.
    let cfg = load("config.schema.json");
    for (ptr, field) in [
        ("/properties/detector/properties", "class_names"),
        ("/properties/detections/properties", "kitti_label2"),
        ("/properties/detections/properties", "file"),
        ("/properties/calibration/properties", "files"),
    ] {
        assert!(
            cfg.pointer(ptr).unwrap().get(field).is_some(),
            "{ptr}/{field}"
        );
        assert!(
            schema.pointer(ptr).unwrap().get(field).is_none(),
            "{ptr}/{field}"
        );
    }
    // Everything else is the run config's, word for word.
    let mut a = schema.clone();
    let mut b = cfg.clone();
    for v in [&mut a, &mut b] {
        let o = v.as_object_mut().unwrap();
        for k in ["$id", "title", "description"] {
            o.remove(k);
        }
        let props = o["properties"].as_object_mut().unwrap();
        props.remove("detections");
        props.remove("calibration");
        let det = props["detector"]["properties"].as_object_mut().unwrap();
        det.remove("model");
        det.remove("class_names");
    }
    assert_eq!(a, b, "the job config schema drifted from the run config's");
}

#[test]
fn dataset_schema_matches_the_parquet_writer() {
    let schema = load("dataset.schema.json");
    for (table, arrow) in [
        ("points", points_schema()),
        ("boxes", boxes_schema()),
        ("frames", frames_schema()),
        ("candidates", candidates_schema()),
    ] {
        let cols = schema["tables"][table]["columns"].as_array().unwrap();
        assert_eq!(cols.len(), arrow.fields().len(), "{table}");
        for (c, f) in cols.iter().zip(arrow.fields()) {
            let ty = match f.data_type() {
                DataType::UInt32 => "uint32",
                DataType::Int64 => "int64",
                DataType::Float32 => "float32",
                DataType::Float64 => "float64",
                DataType::Utf8 => "utf8",
                DataType::Boolean => "bool",
                t => panic!("{t:?}"),
            };
            assert_eq!(c["name"], f.name().as_str(), "{table}");
            assert_eq!(c["type"], ty, "{table}.{}", f.name());
            assert_eq!(c["nullable"], f.is_nullable(), "{table}.{}", f.name());
        }
    }
}

#[test]
fn written_files_have_the_schema() {
    let dir = common::scratch("schema");
    let out = dir.path().join("o");
    let model = common::shared().join("models/yolox_nano.onnx");
    let o = common::lidarlabel(&[
        "run",
        common::bag("kitti_dev").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    for (file, arrow) in [
        ("points.parquet", points_schema()),
        ("boxes.parquet", boxes_schema()),
        ("frames.parquet", frames_schema()),
        ("candidates.parquet", candidates_schema()),
    ] {
        let f = std::fs::File::open(out.join(file)).unwrap();
        let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
        assert_eq!(b.schema().fields(), arrow.fields(), "{file}");
        let kv = b.metadata().file_metadata().key_value_metadata().unwrap();
        let get = |k: &str| kv.iter().find(|e| e.key == k).and_then(|e| e.value.clone());
        assert_eq!(get("lidar_frame_id").as_deref(), Some("velo_link"));
        assert!(get("method").unwrap().contains("geometric"));
    }
}
