//! Six cameras around one LiDAR (`nuscenes_6cam`): every camera's calibration from the bag
//! against nuScenes' own matrices, and one object seen by two cameras labelled once.
//!
//! The 2D boxes are nuScenes' own per-camera boxes of its ground-truth objects
//! (`sample_info.json` `cam_instances`), so every camera has boxes and the objects that straddle
//! two views are known to be seen by both.

use crate::common;

use std::collections::{BTreeMap, BTreeSet, HashMap};

use lidarlabel_worker::{
    decode_cloud, label_frame, msgs,
    msgs::{types, PointCloud2},
    plan, project, Bag, CameraView, Config, DenoiseMethod, Detection, FrameLabels, Plan,
};
use serde_json::Value;

const CAMERAS: [&str; 6] = [
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
];

fn sample_info() -> Value {
    let p = common::shared().join("data/nuscenes/sample_info.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn matrix(v: &Value) -> Vec<Vec<f64>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect()
}

struct Sweep {
    plan: Plan,
    xyz: Vec<[f32; 3]>,
    stamp_ns: i64,
}

fn sweep() -> Sweep {
    let path = common::bag("nuscenes_6cam");
    let bag = Bag::open(&path).unwrap();
    let plan = plan(&bag, &Config::default()).unwrap();
    let mut cloud = None;
    let topics = [plan.lidar_topic.clone()].into_iter().collect();
    bag.read(&topics, |m| -> Result<(), lidarlabel_worker::BagError> {
        let pc: PointCloud2 = msgs::decode(types::POINT_CLOUD2, m.data).unwrap();
        cloud = Some(decode_cloud(&pc).unwrap());
        Ok(())
    })
    .unwrap();
    let cloud = cloud.expect("one sweep");
    assert_eq!(cloud.xyz.len(), 34_688);
    Sweep {
        plan,
        stamp_ns: cloud.stamp_ns,
        xyz: cloud.xyz,
    }
}

fn camera_index(plan: &Plan, name: &str) -> usize {
    plan.cameras
        .iter()
        .position(|c| c.name == name)
        .unwrap_or_else(|| panic!("camera {name} not in the plan"))
}

/// Pixel of a LiDAR point through `cam2img @ lidar2cam` (nuScenes' own convention).
fn reference_pixel(k: &[Vec<f64>], l2c: &[Vec<f64>], p: [f32; 3]) -> Option<[f64; 2]> {
    let p = [p[0] as f64, p[1] as f64, p[2] as f64, 1.0];
    let c: Vec<f64> = (0..3)
        .map(|r| (0..4).map(|j| l2c[r][j] * p[j]).sum())
        .collect();
    if c[2] <= 0.0 {
        return None;
    }
    let u = (0..3).map(|j| k[0][j] * c[j]).sum::<f64>() / c[2];
    let v = (0..3).map(|j| k[1][j] * c[j]).sum::<f64>() / c[2];
    Some([u, v])
}

#[test]
fn every_camera_projects_as_nuscenes_does() {
    let s = sweep();
    let info = sample_info();
    assert_eq!(s.plan.cameras.len(), 6, "six cameras from the bag");
    let calibs = s.plan.calibs_at(s.stamp_ns).unwrap();
    // In-image counts of data/nuscenes/README.md.
    let expected: HashMap<&str, usize> = [
        ("CAM_FRONT", 3067),
        ("CAM_FRONT_RIGHT", 3079),
        ("CAM_BACK_RIGHT", 3379),
        ("CAM_BACK", 4826),
        ("CAM_BACK_LEFT", 4097),
        ("CAM_FRONT_LEFT", 3704),
    ]
    .into();
    for name in CAMERAS {
        let c = camera_index(&s.plan, name);
        let img = &info["images"][name];
        let (k, l2c) = (matrix(&img["cam2img"]), matrix(&img["lidar2cam"]));
        let projected = project(&s.xyz, &calibs[c], 1e-6);
        let mut worst = 0f64;
        for p in &projected {
            let r = reference_pixel(&k, &l2c, s.xyz[p.index as usize]).expect("in front");
            let d = ((p.u as f64 - r[0]).powi(2) + (p.v as f64 - r[1]).powi(2)).sqrt();
            worst = worst.max(d);
        }
        assert!(worst <= 0.5, "{name}: worst {worst} px");
        let n = expected[name];
        assert!(
            projected.len().abs_diff(n) <= 2,
            "{name}: {} points in the image, nuScenes says {n}",
            projected.len()
        );
    }
}

/// nuScenes categories → COCO names (the detector's class list); the rest have no COCO class.
fn coco_class(category: i64) -> Option<&'static str> {
    match category {
        0 => Some("car"),
        1 | 2 | 4 => Some("truck"),
        3 => Some("bus"),
        5 => Some("bicycle"),
        6 => Some("motorcycle"),
        7 => Some("person"),
        _ => None,
    }
}

fn class_names() -> Vec<String> {
    std::fs::read_to_string(common::shared().join("models/coco.names"))
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect()
}

/// Each camera's ground-truth 2D boxes, in plan camera order.
fn gt_boxes(plan: &Plan, names: &[String]) -> Vec<Vec<Detection>> {
    let info = sample_info();
    let mut dets = vec![Vec::new(); plan.cameras.len()];
    for name in CAMERAS {
        let c = camera_index(plan, name);
        for inst in info["cam_instances"][name].as_array().unwrap() {
            let Some(class) = coco_class(inst["bbox_label"].as_i64().unwrap()) else {
                continue;
            };
            let b: Vec<f32> = inst["bbox"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect();
            dets[c].push(Detection {
                class_id: names.iter().position(|n| n == class).unwrap(),
                score: 1.0,
                bbox: [b[0], b[1], b[2], b[3]],
            });
        }
    }
    dets
}

fn label(s: &Sweep, dets: &[Vec<Detection>], only: Option<usize>, cfg: &Config) -> FrameLabels {
    let calibs = s.plan.calibs_at(s.stamp_ns).unwrap();
    let none: Vec<Detection> = Vec::new();
    let views: Vec<CameraView<'_>> = calibs
        .iter()
        .enumerate()
        .map(|(c, calib)| CameraView {
            camera: c,
            calib,
            detections: if only.is_none_or(|o| o == c) {
                &dets[c]
            } else {
                &none
            },
        })
        .collect();
    label_frame(&s.xyz, &views, &cfg.fusion, &cfg.denoise, &class_names())
}

fn check_merged(method: DenoiseMethod) {
    let s = sweep();
    let names = class_names();
    let dets = gt_boxes(&s.plan, &names);
    let mut cfg = Config::default();
    cfg.denoise.method = method;
    let joint = label(&s, &dets, None, &cfg);

    // Points are labelled from all six cameras.
    let cams: BTreeSet<usize> = joint.instances.iter().map(|i| i.camera).collect();
    assert_eq!(
        cams.len(),
        6,
        "{method:?}: instances led by cameras {cams:?}"
    );

    // Which points each camera alone labels: an object seen by two cameras is one whose
    // points both cameras label.
    let alone: Vec<FrameLabels> = (0..6).map(|c| label(&s, &dets, Some(c), &cfg)).collect();
    let mut seen_twice = 0;
    for a in 0..6 {
        for b in a + 1..6 {
            let mut overlap: BTreeMap<(u32, u32), Vec<usize>> = BTreeMap::new();
            for (i, (&x, &y)) in alone[a].instance.iter().zip(&alone[b].instance).enumerate() {
                if x > 0 && y > 0 {
                    overlap.entry((x, y)).or_default().push(i);
                }
            }
            for ((x, y), pts) in overlap {
                seen_twice += 1;
                let ids: BTreeSet<u32> = pts
                    .iter()
                    .map(|&i| joint.instance[i])
                    .filter(|&id| id > 0)
                    .collect();
                assert!(
                    ids.len() == 1,
                    "{method:?}: object {x} of {} and {y} of {} share {} points, labelled as \
                     instances {ids:?} together",
                    CAMERAS[a],
                    CAMERAS[b],
                    pts.len()
                );
                // ... and all of what either camera labelled of it is that one instance.
                let id = *ids.iter().next().unwrap();
                let union: Vec<usize> = (0..s.xyz.len())
                    .filter(|&i| alone[a].instance[i] == x || alone[b].instance[i] == y)
                    .collect();
                let others = union
                    .iter()
                    .filter(|&&i| joint.instance[i] != 0 && joint.instance[i] != id)
                    .count();
                // A point of it may still go to a nearer object that also claims it.
                assert!(
                    others * 10 <= union.len() || others <= 1,
                    "{method:?}: {others} of the {} points of the object seen by {} and {} went \
                     to other instances",
                    union.len(),
                    CAMERAS[a],
                    CAMERAS[b]
                );
                let boxes = joint.instances.iter().filter(|i| i.id == id).count();
                assert_eq!(boxes, 1);
            }
        }
    }
    eprintln!("{method:?}: {seen_twice} objects seen by two cameras, each one instance");
    assert!(
        seen_twice >= 2,
        "{method:?}: only {seen_twice} objects seen by two cameras"
    );
}

#[test]
fn an_object_seen_by_two_cameras_is_one_instance_geometric() {
    check_merged(DenoiseMethod::Geometric);
}

#[test]
fn an_object_seen_by_two_cameras_is_one_instance_kmeans() {
    check_merged(DenoiseMethod::Kmeans);
}
