//! Boxes for the sweeps where the detector missed a tracked object (`tracking.fill_gaps`):
//! a track seen again within `max_gap` sweeps was there all along, so each missed sweep gets
//! the box interpolated between the detections either side of the gap, and the points inside
//! it that no detection took.
//!
//! Interpolated, not propagated: the gap is only known to be one once the track is seen
//! again, so both ends are there, and a straight line between them is at least as good as the
//! filter's prediction from one end.

use nalgebra::Point3;

use super::ego::{wrap_pi, yaw_of, Motion};
use crate::fusion::boxfit::Box3d;
use crate::fusion::denoise::in_box;

/// A box the track gave a sweep where the detector missed it.
#[derive(Debug, Clone, PartialEq)]
pub struct Fill {
    pub frame: u32,
    /// After the sweep's detected instances: `n + 1`, `n + 2`, … in the order the gaps close.
    pub instance: u32,
    pub track: u32,
    pub class: String,
    /// The lower of the two detections' scores either side of the gap: no detector vouched
    /// for this box, and it is trusted no more than the weaker of the two that did.
    pub score: f32,
    /// In the sweep's LiDAR frame.
    pub box3d: Box3d,
    /// Over the ground, in the sweep's axes, m/s.
    pub velocity: [f32; 2],
}

/// A box at a time, placed in a segment's frame by its sweep's pose.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Placed<'a> {
    pub box3d: &'a Box3d,
    pub pose: &'a Motion,
    pub stamp_ns: i64,
}

/// `a` in (-π/2, π/2]: a box turned by π is the same box.
fn half_turn(a: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let r = a.rem_euclid(pi);
    if r > pi / 2.0 {
        r - pi
    } else {
        r
    }
}

/// The box between `a` and `b` at `stamp_ns` (linear in time: centre, heading the short way
/// round, size), in the LiDAR frame of the sweep at `pose`; and its velocity over the ground
/// in that sweep's axes.
pub(crate) fn interpolate(
    a: Placed<'_>,
    b: Placed<'_>,
    pose: &Motion,
    stamp_ns: i64,
) -> (Box3d, [f32; 2]) {
    let world = |p: &Placed<'_>| {
        let c = p.box3d.center;
        let w = p.pose * Point3::new(c[0] as f64, c[1] as f64, c[2] as f64);
        (w, p.box3d.yaw as f64 + yaw_of(p.pose))
    };
    let ((ca, ya), (cb, yb)) = (world(&a), world(&b));
    let span = (b.stamp_ns - a.stamp_ns) as f64;
    let t = if span > 0.0 {
        ((stamp_ns - a.stamp_ns) as f64 / span).clamp(0.0, 1.0)
    } else {
        0.5
    };
    let c = ca + (cb - ca) * t;
    let yaw = ya + half_turn(yb - ya) * t;
    let lerp = |x: f32, y: f32| x + (y - x) * t as f32;
    let local = pose.inverse() * c;
    let v = if span > 0.0 {
        let v = pose.rotation.inverse() * ((cb - ca) / (span / 1e9));
        [v.x as f32, v.y as f32]
    } else {
        [0.0, 0.0]
    };
    (
        Box3d {
            center: [local.x as f32, local.y as f32, local.z as f32],
            length: lerp(a.box3d.length, b.box3d.length),
            width: lerp(a.box3d.width, b.box3d.width),
            height: lerp(a.box3d.height, b.box3d.height),
            yaw: wrap_pi(yaw - yaw_of(pose)) as f32,
        },
        v,
    )
}

/// The fill that point instance `id` names in a sweep of `detected` detected instances.
pub fn fill_of(fills: &[Fill], detected: u32, id: u32) -> Option<&Fill> {
    let k = id.checked_sub(detected + 1)? as usize;
    fills
        .get(k)
        .filter(|f| f.instance == id)
        .or_else(|| fills.iter().find(|f| f.instance == id))
}

/// Gives a sweep's unlabelled points inside its fills (footprint and height, the first fill
/// where two overlap) to them: `instance` is the sweep's per-point instance, and `fills` are
/// numbered after its detected instances. Returns each fill's points, in `fills`' order.
pub fn label_fills(xyz: &[[f32; 3]], instance: &mut [u32], fills: &[Fill]) -> Vec<Vec<[f32; 3]>> {
    let mut taken = vec![Vec::new(); fills.len()];
    if fills.is_empty() {
        return taken;
    }
    for (p, id) in xyz.iter().zip(instance.iter_mut()) {
        if *id != 0 {
            continue;
        }
        if let Some(k) = fills.iter().position(|f| in_box(&f.box3d, p)) {
            *id = fills[k].instance;
            taken[k].push(*p);
        }
    }
    taken
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Vector3};

    fn car(x: f32, y: f32, yaw: f32) -> Box3d {
        Box3d {
            center: [x, y, -0.8],
            length: 4.0,
            width: 1.8,
            height: 1.5,
            yaw,
        }
    }

    #[test]
    fn the_box_between_two_detections_follows_the_ego_motion() {
        // The ego drives 1 m a sweep along x, turning 0.02 rad a sweep; a parked car at
        // (20, 3) in the segment's frame, heading 0.1 rad.
        let pose =
            |k: f64| Isometry3::new(Vector3::new(k, 0.0, 0.0), Vector3::new(0.0, 0.0, 0.02 * k));
        let seen = |k: f64| {
            let m = pose(k);
            let c = m.inverse() * Point3::new(20.0, 3.0, -0.8);
            (
                car(c.x as f32, c.y as f32, (0.1 - 0.02 * k) as f32),
                m,
                (k * 1e8) as i64,
            )
        };
        let (a, b) = (seen(0.0), seen(3.0));
        fn place(s: &(Box3d, Motion, i64)) -> Placed<'_> {
            Placed {
                box3d: &s.0,
                pose: &s.1,
                stamp_ns: s.2,
            }
        }
        for k in [1.0, 2.0] {
            let (want, m, t) = seen(k);
            let (got, v) = interpolate(place(&a), place(&b), &m, t);
            for i in 0..3 {
                assert!((got.center[i] - want.center[i]).abs() < 1e-4, "{got:?}");
            }
            assert!((got.yaw - want.yaw).abs() < 1e-5, "{got:?} {want:?}");
            assert!(v[0].abs() < 1e-4 && v[1].abs() < 1e-4, "parked: {v:?}");
        }
    }

    #[test]
    fn headings_a_half_turn_apart_are_the_same_box() {
        let m = Motion::identity();
        let (a, b) = (car(10.0, 0.0, 3.1), car(10.0, 0.0, -3.1));
        let at = |box3d, stamp_ns| Placed {
            box3d,
            pose: &m,
            stamp_ns,
        };
        let (got, _) = interpolate(at(&a, 0), at(&b, 200), &m, 100);
        // 3.1 and -3.1 are 0.083 rad apart the short way (through ±π), not 6.2.
        assert!(half_turn(got.yaw as f64 - 3.1).abs() < 0.05, "{got:?}");
    }

    #[test]
    fn fills_take_only_points_no_detection_took() {
        let fill = Fill {
            frame: 0,
            instance: 2,
            track: 7,
            class: "car".into(),
            score: 0.5,
            box3d: car(10.0, 0.0, 0.0),
            velocity: [0.0, 0.0],
        };
        let xyz = [
            [10.0, 0.0, -0.8], // inside, free
            [11.0, 0.5, -0.5], // inside, a detection's
            [10.0, 0.0, 0.5],  // above it
            [13.0, 0.0, -0.8], // ahead of it
            [9.0, -0.8, -1.4], // inside, free
        ];
        let mut inst = vec![0, 1, 0, 0, 0];
        let taken = label_fills(&xyz, &mut inst, std::slice::from_ref(&fill));
        assert_eq!(inst, [2, 1, 0, 0, 2]);
        assert_eq!(taken[0].len(), 2);
    }
}
