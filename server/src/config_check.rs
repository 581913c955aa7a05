//! Job configs are checked by the pipeline crate's [`lidarlabel_worker::check_job_config`] (JSON
//! Schema, then the typed `JobConfig`); here the refusal becomes the API's 422, and a named
//! detector is checked against those the workers have registered, and the topics it names
//! against those of its bag.

use lidarlabel_worker::{JobConfig, ModelRecord};

use crate::error::ApiError;
use crate::job_db::Topic;

pub use lidarlabel_worker::JOB_CONFIG_SCHEMA;

/// Checks a submitted config; the error names the first offending field as a JSON pointer.
pub fn check(value: &serde_json::Value) -> Result<JobConfig, ApiError> {
    lidarlabel_worker::check_job_config(value)
        .map_err(|e| ApiError::invalid_config(e.field, e.message))
}

/// Refuses a job whose detector no worker offers (`offered`: the job store's registry).
pub fn check_detector(job: &JobConfig, offered: &[ModelRecord]) -> Result<(), ApiError> {
    match &job.detector.model {
        Some(name) if !offered.iter().any(|m| &m.name == name) => {
            let names: Vec<&str> = offered.iter().map(|m| m.name.as_str()).collect();
            Err(ApiError::invalid_config(
                Some("/detector/model".into()),
                format!(
                    "/detector/model: no worker offers a detector named '{name}' (offered: {}; GET /api/v1/detectors)",
                    if names.is_empty() { "none yet".to_string() } else { names.join(", ") }
                ),
            ))
        }
        _ => Ok(()),
    }
}

/// What a topic named in a job config must carry, by the last part of its message type
/// (ROS 1 `sensor_msgs/PointCloud2`, ROS 2 `sensor_msgs/msg/PointCloud2`).
#[derive(Clone, Copy)]
enum Carries {
    Cloud,
    Image,
    CameraInfo,
    Detections,
}

impl Carries {
    fn types(self) -> &'static [&'static str] {
        match self {
            Carries::Cloud => &["PointCloud2"],
            Carries::Image => &["Image", "CompressedImage"],
            Carries::CameraInfo => &["CameraInfo"],
            Carries::Detections => &["Detection2DArray"],
        }
    }
    fn what(self) -> &'static str {
        match self {
            Carries::Cloud => "PointCloud2",
            Carries::Image => "image",
            Carries::CameraInfo => "CameraInfo",
            Carries::Detections => "Detection2DArray",
        }
    }
}

/// A JSON pointer's reference token (RFC 6901): topics are full of `/`.
fn token(s: &str) -> String {
    s.replace('~', "~0").replace('/', "~1")
}

/// Refuses a job naming a topic its bag does not have, or one of another message type: the
/// bag's topics are known from its upload, so the job need not fail on a worker later. The
/// error names the field and lists the bag's topics of the kind it needs. A bag recorded
/// without its topic list (none) is not checked.
pub fn check_topics(job: &JobConfig, topics: &[Topic]) -> Result<(), ApiError> {
    if topics.is_empty() {
        return Ok(());
    }
    let check = |field: String, name: &str, kind: Carries| -> Result<(), ApiError> {
        let base = |t: &Topic| t.type_name.rsplit('/').next().unwrap_or("").to_string();
        let fits = |t: &Topic| kind.types().contains(&base(t).as_str());
        let of_kind: Vec<&str> = topics
            .iter()
            .filter(|t| fits(t))
            .map(|t| t.name.as_str())
            .collect();
        let listed = if of_kind.is_empty() {
            "none".to_string()
        } else {
            of_kind.join(", ")
        };
        match topics.iter().find(|t| t.name == name) {
            Some(t) if fits(t) => Ok(()),
            Some(t) => Err(ApiError::invalid_config(
                Some(field.clone()),
                format!(
                    "{field}: topic '{name}' of the bag carries {}, not {} (its {} topics: {listed})",
                    t.type_name,
                    kind.what(),
                    kind.what()
                ),
            )),
            None => Err(ApiError::invalid_config(
                Some(field.clone()),
                format!(
                    "{field}: the bag has no topic '{name}' (its {} topics: {listed})",
                    kind.what()
                ),
            )),
        }
    };
    if let Some(lidar) = &job.lidar {
        check("/lidar".into(), lidar, Carries::Cloud)?;
    }
    for (i, cam) in job.cameras.iter().enumerate() {
        check(format!("/cameras/{i}"), cam, Carries::Image)?;
    }
    for (image, info) in &job.camera_info {
        let field = format!("/camera_info/{}", token(image));
        check(field.clone(), image, Carries::Image)?;
        check(field, info, Carries::CameraInfo)?;
    }
    if let Some(c) = &job.calibration {
        for (i, cam) in c.cameras.iter().enumerate() {
            if let Some(topic) = &cam.topic {
                check(
                    format!("/calibration/cameras/{i}/topic"),
                    topic,
                    Carries::Image,
                )?;
            }
        }
    }
    for image in job.camera_options.keys() {
        // "*" is every camera; a key that looks like a topic must be one of the bag's.
        if image.starts_with('/') {
            check(
                format!("/camera_options/{}", token(image)),
                image,
                Carries::Image,
            )?;
        }
    }
    if let Some(d) = &job.detections {
        for (camera, topic) in &d.topics {
            // The key is an image topic or a camera's name (its image frame_id): only a
            // key that looks like a topic is checked as one.
            let field = format!("/detections/topics/{}", token(camera));
            if camera.starts_with('/') {
                check(field.clone(), camera, Carries::Image)?;
            }
            check(field, topic, Carries::Detections)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refused(v: serde_json::Value) -> (Option<String>, String) {
        let e = check(&v).unwrap_err();
        (e.field, e.message)
    }

    #[test]
    fn an_integral_float_where_an_integer_goes_names_its_field() {
        let (field, message) = refused(serde_json::json!({"denoise": {"k": 2.0}}));
        assert_eq!(field.as_deref(), Some("/denoise/k"), "{message}");
        assert!(
            message.contains("/denoise/k") && message.contains("non-negative integer"),
            "{message}"
        );
        let (field, _) = refused(serde_json::json!({"detector": {"intra_threads": 1.0}}));
        assert_eq!(field.as_deref(), Some("/detector/intra_threads"));
        // An integer is fine, and validate()'s own bounds keep their field.
        assert_eq!(
            check(&serde_json::json!({"denoise": {"k": 3}}))
                .unwrap()
                .denoise
                .k,
            3
        );
        let (field, _) = refused(serde_json::json!({"denoise": {"max_iterations": 1_000_000}}));
        assert_eq!(field.as_deref(), Some("/denoise/max_iterations"));
    }

    fn topic(name: &str, type_name: &str) -> Topic {
        Topic {
            name: name.into(),
            type_name: type_name.into(),
            count: 10,
        }
    }

    #[test]
    fn topics_a_bag_lacks_or_of_another_type_name_their_field_and_list_the_bag_s() {
        let bag = [
            topic("/velodyne_points", "sensor_msgs/msg/PointCloud2"),
            topic("/cam/image_raw", "sensor_msgs/msg/Image"),
            topic("/cam/camera_info", "sensor_msgs/msg/CameraInfo"),
            topic("/cam/dets", "vision_msgs/msg/Detection2DArray"),
        ];
        let job = |v: serde_json::Value| check(&v).unwrap();
        let ok = job(serde_json::json!({
            "lidar": "/velodyne_points",
            "cameras": ["/cam/image_raw"],
            "camera_info": {"/cam/image_raw": "/cam/camera_info"},
            "detections": {"topics": {"/cam/image_raw": "/cam/dets"}},
        }));
        check_topics(&ok, &bag).unwrap();
        // Nothing named: nothing to check; a bag without a topic list: not checked.
        check_topics(&job(serde_json::json!({})), &bag).unwrap();
        check_topics(&job(serde_json::json!({"lidar": "/points"})), &[]).unwrap();

        let e = check_topics(&job(serde_json::json!({"lidar": "/points"})), &bag).unwrap_err();
        assert_eq!(e.status, axum::http::StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(e.field.as_deref(), Some("/lidar"));
        assert!(
            e.message.contains("no topic '/points'") && e.message.contains("/velodyne_points"),
            "{}",
            e.message
        );
        let e = check_topics(
            &job(serde_json::json!({"cameras": ["/cam/image_raw", "/velodyne_points"]})),
            &bag,
        )
        .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("/cameras/1"));
        assert!(
            e.message.contains("PointCloud2") && e.message.contains("/cam/image_raw"),
            "{}",
            e.message
        );
        let e = check_topics(
            &job(serde_json::json!({"camera_info": {"/cam/image_raw": "/cam/info"}})),
            &bag,
        )
        .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("/camera_info/~1cam~1image_raw"));
        assert!(e.message.contains("/cam/camera_info"), "{}", e.message);
        let e = check_topics(
            &job(serde_json::json!({"calibration": {"cameras": [{"topic": "/cam/image", "width": 10, "height": 10,
                "K": [1.0, 0.0, 5.0, 0.0, 1.0, 5.0, 0.0, 0.0, 1.0]}]}})),
            &bag,
        )
        .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("/calibration/cameras/0/topic"));
        assert!(e.message.contains("no topic '/cam/image'"), "{}", e.message);
        let e = check_topics(
            &job(serde_json::json!({"camera_options": {"/cam/nope": {"mode": "raw"}}})),
            &bag,
        )
        .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("/camera_options/~1cam~1nope"));
        check_topics(
            &job(serde_json::json!({"camera_options": {"*": {"mode": "raw"}, "/cam/image_raw": {"mode": "raw"}}})),
            &bag,
        )
        .unwrap();
        let e = check_topics(
            &job(serde_json::json!({"detections": {"topics": {"left": "/cam/image_raw"}}})),
            &bag,
        )
        .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("/detections/topics/left"));
        assert!(e.message.contains("/cam/dets"), "{}", e.message);
    }
}
