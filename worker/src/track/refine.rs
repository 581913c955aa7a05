//! One box per track, from all its sweeps: a sweep seldom shows a whole object, so its box
//! length sits on the class prior, and the same parked car gets another size every sweep.
//!
//! - A **static** object's points from every sweep, in the segment's frame (ego motion by
//!   ICP), give its heading (the L-shape of all of them, in the sweep that saw most) and its
//!   extents (1st to 99th percentile along and across); its size is the larger of those and
//!   the median of the sweeps' own sizes, which hold the prior their fusion chose where a
//!   sweep saw little. An aggregate over 1.5 × every sweep's own size is leakage stacked up:
//!   the sweeps' sizes are pooled instead, as a moving object's are.
//! - A **moving** object's points cannot be stacked without its own motion, so its size is
//!   pooled from the sweeps' fits (the upper quartile of length and width: a partial view only
//!   ever shortens a face; the median height), and its heading is its direction of motion
//!   above 2 m/s, unless most of a box-shaped object's sweeps fitted it across that direction.
//! - Either way each sweep's box keeps the faces that sweep saw (it grows or shrinks away
//!   from the sensor to the track's size).

use nalgebra::{Point3, Vector3};

use super::ego::{wrap_pi, yaw_of, Motion};
use crate::config::SizePriors;
use crate::fusion::boxfit::{lshape_orientation, size_prior, Box3d};

/// One sweep's observation of a track.
#[derive(Debug, Clone)]
pub(crate) struct Obs {
    pub frame: u32,
    pub instance: u32,
    pub stamp_ns: i64,
    /// The sweep's pose in the segment's frame.
    pub pose: Motion,
    pub class: String,
    /// The sweep's own box, in its LiDAR frame.
    pub box3d: Box3d,
    pub num_points: u32,
    /// The detection's.
    pub score: f32,
}

/// A box of a track's sweep after refinement, in that sweep's LiDAR frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refined {
    pub box3d: Box3d,
    /// Over the ground, in the sweep's axes, m/s.
    pub velocity: [f32; 2],
}

/// Below this speed (m/s, fitted over the whole track) an object is static: a sweep's box
/// centre wanders by a few tenths of a metre with the part in view, which over a second of
/// sweeps reads as well under 1 m/s; a walker is 1.4 m/s.
const STATIC_SPEED: f64 = 0.7;
/// Over this speed the direction of motion is the heading: below it the centres' wander
/// decides the direction.
const HEADING_SPEED: f64 = 2.0;

/// The velocity (segment frame, m/s) of a least-squares line through the box centres over
/// time.
fn fitted_velocity(obs: &[Obs]) -> Vector3<f64> {
    let pts: Vec<(f64, Vector3<f64>)> = obs
        .iter()
        .map(|o| {
            let c = o.box3d.center;
            let w = o.pose * Point3::new(c[0] as f64, c[1] as f64, c[2] as f64);
            ((o.stamp_ns - obs[0].stamp_ns) as f64 / 1e9, w.coords)
        })
        .collect();
    let n = pts.len() as f64;
    let tm = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let cm = pts.iter().map(|p| p.1).sum::<Vector3<f64>>() / n;
    let var: f64 = pts.iter().map(|p| (p.0 - tm).powi(2)).sum();
    if var <= 0.0 {
        return Vector3::zeros();
    }
    let mut v = pts
        .iter()
        .map(|p| (p.1 - cm) * (p.0 - tm))
        .sum::<Vector3<f64>>()
        / var;
    v.z = 0.0;
    v
}

fn quantile(mut v: Vec<f32>, q: f32) -> f32 {
    v.sort_by(f32::total_cmp);
    let k = ((v.len() - 1) as f32 * q).round() as usize;
    v[k.min(v.len() - 1)]
}

/// The most frequent class of the track (ties to the first seen).
fn majority(obs: &[Obs]) -> &str {
    let mut best = (0, obs[0].class.as_str());
    for o in obs {
        let n = obs.iter().filter(|p| p.class == o.class).count();
        if n > best.0 {
            best = (n, o.class.as_str());
        }
    }
    best.1
}

/// The refined box of each of `obs` (≥ 2 sweeps of one track, in order), from `points`, the
/// track's aggregated points in the segment's frame. Returns them and whether the object moves.
pub(crate) fn refine_track(
    obs: &[Obs],
    points: &[[f32; 3]],
    priors: SizePriors,
) -> (Vec<Refined>, bool) {
    let v = fitted_velocity(obs);
    // A box-shaped class (a vehicle) is longer than wide: its longer extent in any sweep is
    // its length, whatever heading that sweep's fit took (far away, a sweep's fit flips).
    let boxy = size_prior(majority(obs), priors).is_some_and(|p| !p.compact);
    if v.norm() < STATIC_SPEED {
        if let Some(r) = refine_static(obs, points, boxy) {
            return (r, false);
        }
    }
    // A direction of motion across the heading most of a box-shaped object's sweeps fitted is
    // the centres' wander (a far object, a view that changed, a centre grown to the prior),
    // not its motion.
    let across = obs
        .iter()
        .filter(|o| {
            let h = o.pose.rotation.inverse() * v;
            let (l, _) = extents_along(&o.box3d, h.y.atan2(h.x));
            l != o.box3d.length
        })
        .count();
    let use_motion = !(boxy && 2 * across > obs.len());
    (refine_moving(obs, &v, use_motion, boxy), true)
}

/// Extents as (length, width): for a box-shaped class the longer one is the length.
fn oriented((l, w): (f32, f32), boxy: bool) -> (f32, f32) {
    if boxy {
        (l.max(w), l.min(w))
    } else {
        (l, w)
    }
}

/// The extent of `v` between its 1st and 99th percentile: a few stray returns of one sweep
/// (the edge of a neighbour, a mirror) do not widen what all the sweeps saw.
fn trimmed(mut v: Vec<f32>) -> (f32, f32) {
    v.sort_by(f32::total_cmp);
    let k = v.len() / 100;
    (v[k], v[v.len() - 1 - k])
}

fn refine_static(obs: &[Obs], points: &[[f32; 3]], boxy: bool) -> Option<Vec<Refined>> {
    if points.len() < 10 {
        return None;
    }
    let r = obs.iter().max_by_key(|o| o.num_points)?;
    let inv = r.pose.inverse();
    let local: Vec<[f32; 3]> = points
        .iter()
        .map(|p| {
            let q = inv * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    // The heading from the L-shape of everything the sweeps saw, in the sweep that saw most;
    // no prior: the extents are what was seen, and the sweeps' boxes already hold the prior
    // their fusion chose (by the vehicle's height, which the class name alone does not give).
    // Up to 4096 of them and half-degree steps: a track is fitted once, and its many points
    // from several views pin the heading finer than one sweep's 256 points at 1° do.
    let xy: Vec<[f32; 2]> = local
        .iter()
        .step_by(local.len().div_ceil(4096).max(1))
        .map(|p| [p[0], p[1]])
        .collect();
    let (theta, _) = lshape_orientation(&xy, 180);
    let yaw_r = theta as f64;
    let (s, c) = (yaw_r.sin() as f32, yaw_r.cos() as f32);
    let (along, across) = oriented(trimmed_extents(&local, c, s), boxy);
    // The length axis: the aggregate's longer extent, for a box-shaped class.
    let yaw_r = if boxy && along != trimmed_extents(&local, c, s).0 {
        yaw_r + std::f64::consts::FRAC_PI_2
    } else {
        yaw_r
    };
    // The sweeps' own sizes along the same axes, pooled: a sweep grown to the class prior
    // where it saw little.
    let own: Vec<(f32, f32)> = obs
        .iter()
        .map(|o| {
            let yaw = yaw_r + yaw_of(&r.pose) - yaw_of(&o.pose);
            oriented(extents_along(&o.box3d, yaw), boxy)
        })
        .collect();
    let med_l = quantile(own.iter().map(|e| e.0).collect(), 0.5);
    let med_w = quantile(own.iter().map(|e| e.1).collect(), 0.5);
    let max_l = own.iter().map(|e| e.0).fold(0.0, f32::max);
    let max_w = own.iter().map(|e| e.1).fold(0.0, f32::max);
    // Far over every sweep's own size is the sweeps' leakage (or an ego drift) stacked up,
    // not the object: keep the sweeps' boxes, pooled as a moving object's are.
    if along > 1.5 * max_l || across > 1.5 * max_w {
        return None;
    }
    let (length, width) = (along.max(med_l), across.max(med_w));
    let height = quantile(obs.iter().map(|o| o.box3d.height).collect(), 0.5);
    let yaw = yaw_r + yaw_of(&r.pose);
    // Each sweep's box keeps the faces that sweep saw, rather than the one box carried through
    // the chained ego poses: their error adds up over the sweeps (a few cm a sweep), the faces
    // a sweep saw are where its own points put them.
    Some(
        obs.iter()
            .map(|o| Refined {
                box3d: anchor(&o.box3d, yaw - yaw_of(&o.pose), length, width, height),
                velocity: [0.0, 0.0],
            })
            .collect(),
    )
}

/// The trimmed extents of `pts` along the axis (c, s) and across it.
fn trimmed_extents(pts: &[[f32; 3]], c: f32, s: f32) -> (f32, f32) {
    let (u0, u1) = trimmed(pts.iter().map(|p| p[0] * c + p[1] * s).collect());
    let (v0, v1) = trimmed(pts.iter().map(|p| -p[0] * s + p[1] * c).collect());
    (u1 - u0, v1 - v0)
}

/// A box's extents along heading `yaw` and across it (its length and width, swapped when its
/// own heading is across `yaw`).
fn extents_along(b: &Box3d, yaw: f64) -> (f32, f32) {
    let d = (yaw - b.yaw as f64).rem_euclid(std::f64::consts::PI);
    if d > std::f64::consts::FRAC_PI_4 && d < 3.0 * std::f64::consts::FRAC_PI_4 {
        (b.width, b.length)
    } else {
        (b.length, b.width)
    }
}

/// `own` (a sweep's box, sensor at the origin) with the track's heading `yaw` and size: its
/// extents along and across `yaw` grow (or shrink) to the track's away from the sensor, so
/// that the faces in view stay where they are; its bottom stays.
fn anchor(own: &Box3d, yaw: f64, length: f32, width: f32, height: f32) -> Box3d {
    let (l, w) = extents_along(own, yaw);
    let (s, c) = (yaw.sin() as f32, yaw.cos() as f32);
    let (u, n) = ([c, s], [-s, c]);
    let along = own.center[0] * u[0] + own.center[1] * u[1];
    let side = own.center[0] * n[0] + own.center[1] * n[1];
    let dl = (length - l) / 2.0 * along.signum();
    let dw = (width - w) / 2.0 * side.signum();
    let bottom = own.center[2] - own.height / 2.0;
    Box3d {
        center: [
            own.center[0] + dl * u[0] + dw * n[0],
            own.center[1] + dl * u[1] + dw * n[1],
            bottom + height / 2.0,
        ],
        length,
        width,
        height,
        yaw: wrap_pi(yaw) as f32,
    }
}

fn refine_moving(obs: &[Obs], v: &Vector3<f64>, use_motion: bool, boxy: bool) -> Vec<Refined> {
    let moving = use_motion && v.norm() >= HEADING_SPEED;
    // Each sweep's heading (its motion, or its own fit), and its extents along and across it.
    let per: Vec<(f64, Vector3<f64>)> = obs
        .iter()
        .map(|o| {
            let vs = o.pose.rotation.inverse() * v;
            let yaw = if moving {
                vs.y.atan2(vs.x)
            } else {
                o.box3d.yaw as f64
            };
            (yaw, vs)
        })
        .collect();
    let extents: Vec<(f32, f32)> = obs
        .iter()
        .zip(&per)
        .map(|(o, &(yaw, _))| oriented(extents_along(&o.box3d, yaw), boxy))
        .collect();
    let length = quantile(extents.iter().map(|e| e.0).collect(), 0.75);
    let width = quantile(extents.iter().map(|e| e.1).collect(), 0.75);
    let height = quantile(obs.iter().map(|o| o.box3d.height).collect(), 0.5);
    obs.iter()
        .zip(&per)
        .map(|(o, &(yaw, vs))| Refined {
            box3d: anchor(&o.box3d, yaw, length, width, height),
            velocity: [vs.x as f32, vs.y as f32],
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn obs(frame: u32, x: f32, length: f32, pose: Motion) -> Obs {
        Obs {
            frame,
            instance: 1,
            stamp_ns: frame as i64 * 100_000_000,
            pose,
            class: "car".into(),
            box3d: Box3d {
                center: [x, 5.0, -0.9],
                length,
                width: 1.6,
                height: 1.5,
                yaw: 0.0,
            },
            num_points: 100 + frame,
            score: 0.9,
        }
    }

    #[test]
    fn a_moving_track_gets_one_size_and_its_heading_from_motion() {
        // Ahead and to the left, moving along +x at 10 m/s; the sensor still.
        let o: Vec<Obs> = (0..6)
            .map(|k| {
                obs(
                    k,
                    10.0 + k as f32,
                    [3.9, 4.4, 3.9, 4.6, 4.0, 3.9][k as usize],
                    Motion::identity(),
                )
            })
            .collect();
        let (r, moving) = refine_track(&o, &[], SizePriors::Kitti);
        assert!(moving);
        let l = r[0].box3d.length;
        assert!(r
            .iter()
            .all(|b| b.box3d.length == l && b.box3d.width == r[0].box3d.width));
        assert!((l - 4.4).abs() < 1e-6, "{l}");
        assert!(r.iter().all(|b| b.box3d.yaw.abs() < 0.01));
        assert!((r[2].velocity[0] - 10.0).abs() < 0.1, "{:?}", r[2].velocity);
        // The sweep whose box was 3.9 m long grew by 0.5 m away from the sensor (+x).
        assert!(
            (r[0].box3d.center[0] - 10.25).abs() < 1e-4,
            "{:?}",
            r[0].box3d
        );
    }

    #[test]
    fn a_static_track_takes_the_size_its_sweeps_saw_together() {
        // The sensor drives 1 m a sweep along +x past a parked car at (10, 5) in segment
        // coordinates; the car's points are two faces of a 4.4 × 1.7 m box.
        let mut pts = Vec::new();
        for i in 0..=44 {
            pts.push([7.8 + i as f32 * 0.1, 4.15, -0.5]);
        }
        for i in 0..=17 {
            pts.push([7.8, 4.15 + i as f32 * 0.1, -0.5]);
        }
        pts.push([7.8, 4.15, -1.65]);
        let o: Vec<Obs> = (0..4)
            .map(|k| {
                let pose = Motion::from_parts(
                    Translation3::new(k as f64, 0.0, 0.0),
                    UnitQuaternion::identity(),
                );
                obs(k, 10.0 - k as f32, 3.9, pose)
            })
            .collect();
        let (r, moving) = refine_track(&o, &pts, SizePriors::Kitti);
        assert!(!moving);
        for (k, b) in r.iter().enumerate() {
            assert!((b.box3d.length - 4.4).abs() < 0.05, "{:?}", b.box3d);
            // The sweep's own near face stays (its 3.9 m box grows away from the sensor).
            let near = 10.0 - k as f32 - 3.9 / 2.0;
            let got = b.box3d.center[0] - b.box3d.length / 2.0;
            assert!((got - near).abs() < 0.05, "{k}: {:?}", b.box3d);
            assert_eq!(b.velocity, [0.0, 0.0]);
        }
    }
}
