//! Ego motion from the sweeps themselves (`lidarlabel_worker::register_sweeps`): a known motion
//! recovered from two different samplings of one real KITTI scan, the real consecutive sweeps
//! of a KITTI raw drive registered, and unrelated KITTI frames recognised as scene cuts.

use std::collections::HashSet;

use crate::common::{bag, kitti_velodyne};
use lidarlabel_worker::{
    decode_cloud,
    msgs::{decode, types, PointCloud2},
    plan, register_sweeps, static_points, Bag, BagError, Config, EgoMotion, EgoParams, Motion,
};

fn xyz(id: &str) -> Vec<[f32; 3]> {
    kitti_velodyne(id)
        .iter()
        .map(|p| [p[0], p[1], p[2]])
        .collect()
}

fn moved(m: EgoMotion) -> (Motion, f32) {
    match m {
        EgoMotion::Moved {
            motion, overlap, ..
        } => (motion, overlap),
        cut => panic!("expected a registration, got {cut:?}"),
    }
}

#[test]
fn a_known_motion_is_recovered_from_two_samplings_of_one_scan() {
    let prm = EgoParams::default();
    for id in ["000003", "000011"] {
        let scan = xyz(id);
        // The sensor moved 1.2 m forward and 0.25 m left and turned 3° left (12 m/s at
        // 10 Hz): p_prev = R p_cur + t. The two sweeps keep alternate points, so no point
        // is in both, as no return repeats between real sweeps.
        let (yaw, t) = (3f64.to_radians(), [1.2, 0.25, 0.0]);
        let (s, c) = yaw.sin_cos();
        let prev: Vec<[f32; 3]> = scan.iter().step_by(2).copied().collect();
        let cur: Vec<[f32; 3]> = scan
            .iter()
            .skip(1)
            .step_by(2)
            .map(|p| {
                let d = [p[0] as f64 - t[0], p[1] as f64 - t[1], p[2] as f64 - t[2]];
                // Rᵀ d, R the turn about z.
                [
                    (c * d[0] + s * d[1]) as f32,
                    (-s * d[0] + c * d[1]) as f32,
                    d[2] as f32,
                ]
            })
            .collect();
        let (a, b) = (static_points(&prev, &prm), static_points(&cur, &prm));
        let (m, overlap) = moved(register_sweeps(&a, &b, Motion::identity(), &prm));
        let tr = &m.translation.vector;
        let dt = ((tr.x - t[0]).powi(2) + (tr.y - t[1]).powi(2) + (tr.z - t[2]).powi(2)).sqrt();
        let dyaw = (m.rotation.euler_angles().2 - yaw).abs().to_degrees();
        // No roll or pitch crept in: the whole rotation is the turn about z.
        let tilt = (m.rotation.angle() - m.rotation.euler_angles().2.abs())
            .abs()
            .to_degrees();
        assert!(dt < 0.05, "{id}: translation off by {dt:.3} m: {m:?}");
        assert!(dyaw < 0.2, "{id}: yaw off by {dyaw:.3}°");
        assert!(tilt < 0.2, "{id}: tilt {tilt:.3}°");
        assert!(overlap > 0.8, "{id}: overlap {overlap}");
    }
}

#[test]
fn consecutive_sweeps_of_a_drive_register_and_unrelated_frames_cut() {
    let prm = EgoParams::default();
    // kitti_raw_seq20: 20 consecutive sweeps of one KITTI raw drive.
    let b = Bag::open(&bag("kitti_raw_seq20")).unwrap();
    let p = plan(&b, &Config::default()).unwrap();
    let topics: HashSet<String> = [p.lidar_topic.clone()].into();
    let mut clouds = Vec::new();
    b.read(&topics, |m| -> Result<(), BagError> {
        let msg: PointCloud2 = decode(types::POINT_CLOUD2, m.data).unwrap();
        clouds.push(static_points(&decode_cloud(&msg).unwrap().xyz, &prm));
        Ok(())
    })
    .unwrap();
    assert_eq!(clouds.len(), 20);
    let mut last = Motion::identity();
    let mut steps = Vec::new();
    for (k, w) in clouds.windows(2).enumerate() {
        // From the last motion (constant velocity) and from standing still: one answer, so
        // no start locks onto a local minimum.
        let (m, overlap) = moved(register_sweeps(&w[0], &w[1], last, &prm));
        let (still, _) = moved(register_sweeps(&w[0], &w[1], Motion::identity(), &prm));
        assert!(
            (m.translation.vector - still.translation.vector).norm() < 0.01,
            "sweep {k}: {m:?} from the last motion, {still:?} from rest"
        );
        // A car on a road: under 3 m and 5° a sweep, and no roll or pitch to speak of.
        assert!(m.translation.vector.norm() < 3.0, "sweep {k}: {m:?}");
        assert!(m.translation.vector.z.abs() < 0.05, "sweep {k}: {m:?}");
        assert!(
            m.rotation.euler_angles().2.abs().to_degrees() < 5.0,
            "sweep {k}: {m:?}"
        );
        assert!(
            (m.rotation.angle() - m.rotation.euler_angles().2.abs())
                .abs()
                .to_degrees()
                < 0.2,
            "sweep {k}: {m:?}"
        );
        assert!(overlap > 0.7, "sweep {k}: overlap {overlap}");
        steps.push(m.translation.vector.norm());
        last = m;
    }
    // The drive moves: and at 10 Hz a car's step changes by at most 5 m/s² · (0.1 s)² =
    // 5 cm from one sweep to the next.
    assert!(steps.iter().all(|s| *s > 0.1), "{steps:?}");
    for w in steps.windows(2) {
        assert!((w[1] - w[0]).abs() < 0.05, "{steps:?}");
    }
    // The shared object frames are from different drives: no motion joins them.
    let ids = ["000001", "000002", "000010", "000012"];
    let statics: Vec<Vec<[f32; 3]>> = ids.iter().map(|id| static_points(&xyz(id), &prm)).collect();
    for (w, pair) in statics.windows(2).zip(ids.windows(2)) {
        let r = register_sweeps(&w[0], &w[1], Motion::identity(), &prm);
        assert!(
            matches!(r, EgoMotion::SceneCut { .. }),
            "{pair:?} registered as one scene: {r:?}"
        );
    }
}
