//! A CameraInfo message: CDR → msgs::decode → CameraModel::from_camera_info → project.
//! The last 24 bytes of the input are also a point to project.
#![no_main]

use libfuzzer_sys::fuzz_target;
use lidarlabel_worker::{
    msgs,
    msgs::{types, CameraInfo},
    CameraModel,
};

fuzz_target!(|data: &[u8]| {
    let Ok(info) = msgs::decode::<CameraInfo>(types::CAMERA_INFO, data) else {
        return;
    };
    let Ok(model) = CameraModel::from_camera_info("/fuzz/camera", &info) else {
        return;
    };
    let mut points = vec![
        [0.0, 0.0, 1.0],
        [1.0, -1.0, 5.0],
        [-3.0, 2.0, 0.01],
        [0.0, 0.0, -1.0],
        [1e30, 1e30, 1.0],
        [f64::NAN, 0.0, 1.0],
    ];
    if data.len() >= 24 {
        let t = &data[data.len() - 24..];
        let f = |i: usize| f64::from_le_bytes(t[i * 8..i * 8 + 8].try_into().unwrap());
        points.push([f(0), f(1), f(2)]);
    }
    for p in points {
        if let Some([u, v]) = model.project(p) {
            std::hint::black_box((u, v));
        }
    }
});
