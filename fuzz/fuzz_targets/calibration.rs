//! A calibration file: UTF-8 text recognised by content (the project's YAML/JSON document, a
//! KITTI calib.txt, a ROS camera_info YAML) → `parse_calibration_text` → every entry's model
//! projecting a few points.
#![no_main]

use libfuzzer_sys::fuzz_target;
use lidarlabel_worker::parse_calibration_text;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(entries) = parse_calibration_text(text, "fuzz input", "fuzz", Some("/fuzz/camera"))
    else {
        return;
    };
    for e in entries {
        for p in [[0.0, 0.0, 1.0], [1.0, -1.0, 5.0], [-3.0, 2.0, 0.01]] {
            std::hint::black_box(e.model.project(p));
        }
        if let Some(ext) = e.cam_from_lidar {
            std::hint::black_box(ext.translation.vector.norm());
        }
    }
});
