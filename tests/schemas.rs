//! The JSON Schemas in schemas/ describe what the code reads and writes.

mod common;

use arrow_schema::DataType;
use lidarlabel_worker::config::Config;
use lidarlabel_worker::dataset::{boxes_schema, candidates_schema, frames_schema, points_schema};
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
                DataType::Utf8 => "utf8",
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
