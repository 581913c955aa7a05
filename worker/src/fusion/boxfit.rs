//! Oriented 3D boxes from an instance's points: the minimum-area rectangle in the ground
//! plane and the z extent, gravity-aligned.

use crate::config::SizePriors;

/// A gravity-aligned box in the LiDAR frame; `yaw` is the heading of `length`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Box3d {
    pub center: [f32; 3],
    pub length: f32,
    pub width: f32,
    pub height: f32,
    pub yaw: f32,
}

/// Smallest extent written, so that a box of one point still has positive size.
pub const MIN_EXTENT: f32 = 0.05;

fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Convex hull (Andrew's monotone chain), counter-clockwise, without repeated end point.
pub fn convex_hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p: Vec<[f64; 2]> = points.to_vec();
    // Points that compare equal here are the same bits, so an unstable sort gives the same
    // order as a stable one, without its buffer.
    p.sort_unstable_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(p.len() * 2);
    for &pt in &p {
        while hull.len() >= 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], pt) <= 0.0 {
            hull.pop();
        }
        hull.push(pt);
    }
    // The upper hull may not pop into the lower one.
    let lower = hull.len() + 1;
    for &pt in p.iter().rev().skip(1) {
        while hull.len() >= lower && cross(hull[hull.len() - 2], hull[hull.len() - 1], pt) <= 0.0 {
            hull.pop();
        }
        hull.push(pt);
    }
    hull.pop();
    hull
}

/// Minimum-area enclosing rectangle: (centre, length ≥ width, yaw of the long side).
pub fn min_area_rect(points: &[[f64; 2]]) -> ([f64; 2], f64, f64, f64) {
    let hull = convex_hull(points);
    match hull.len() {
        0 => return ([0.0, 0.0], 0.0, 0.0, 0.0),
        1 => return (hull[0], 0.0, 0.0, 0.0),
        _ => {}
    }
    let mut best = (f64::INFINITY, 0.0f64, [0.0f64; 4]);
    for i in 0..hull.len() {
        let a = hull[i];
        let b = hull[(i + 1) % hull.len()];
        let theta = (b[1] - a[1]).atan2(b[0] - a[0]);
        let (s, c) = theta.sin_cos();
        let (mut u0, mut u1, mut v0, mut v1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for p in &hull {
            let u = p[0] * c + p[1] * s;
            let v = -p[0] * s + p[1] * c;
            u0 = u0.min(u);
            u1 = u1.max(u);
            v0 = v0.min(v);
            v1 = v1.max(v);
        }
        let area = (u1 - u0) * (v1 - v0);
        if area < best.0 - 1e-12 {
            best = (area, theta, [u0, u1, v0, v1]);
        }
    }
    let (_, theta, [u0, u1, v0, v1]) = best;
    let (s, c) = theta.sin_cos();
    let (um, vm) = ((u0 + u1) / 2.0, (v0 + v1) / 2.0);
    let centre = [um * c - vm * s, um * s + vm * c];
    let (du, dv) = (u1 - u0, v1 - v0);
    if du >= dv {
        (centre, du, dv, wrap_half_pi(theta))
    } else {
        (
            centre,
            dv,
            du,
            wrap_half_pi(theta + std::f64::consts::FRAC_PI_2),
        )
    }
}

/// Maps an undirected heading into (-π/2, π/2].
fn wrap_half_pi(mut a: f64) -> f64 {
    use std::f64::consts::PI;
    while a > PI / 2.0 {
        a -= PI;
    }
    while a <= -PI / 2.0 {
        a += PI;
    }
    a
}

/// Fits the box of an instance's points.
pub fn fit_box(points: &[[f32; 3]]) -> Box3d {
    let xy: Vec<[f64; 2]> = points.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
    let (c, l, w, yaw) = min_area_rect(&xy);
    let (z0, z1) = points
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), p| {
            (a.min(p[2]), b.max(p[2]))
        });
    let (z0, z1) = if points.is_empty() {
        (0.0, 0.0)
    } else {
        (z0, z1)
    };
    Box3d {
        center: [c[0] as f32, c[1] as f32, (z0 + z1) / 2.0],
        length: (l as f32).max(MIN_EXTENT),
        width: (w as f32).max(MIN_EXTENT),
        height: (z1 - z0).max(MIN_EXTENT),
        yaw: yaw as f32,
    }
}

/// How far past its class size prior an object may grow (the fragments of
/// [`crate::fusion::denoise::object_points`], the points beyond the image border, the union of two
/// cameras' views): a quarter, for vehicles a little larger than the class mean (KITTI's car
/// lengths reach about 1.2 × their mean).
pub const PRIOR_SLACK: f32 = 1.25;

/// Typical extents of a class (length ≥ width, height), m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SizePrior {
    pub length: f32,
    pub width: f32,
    pub height: f32,
    /// A compact body (a person, a rider on a bicycle) rather than a box-shaped hull: the
    /// LiDAR's points spread over its depth (limbs, wheels, the rider over the frame), so
    /// they are centred on it, where a vehicle shows only its near faces.
    pub compact: bool,
}

/// The size prior of a COCO class name in the prior set `set`; `None` for classes without
/// one.
///
/// KITTI's class means as Frustum PointNets tabulates them (Car 3.88 × 1.63 × 1.53, Truck
/// 10.14 × 2.59 × 3.25, Pedestrian 0.84 × 0.66 × 1.76, Cyclist 1.76 × 0.60 × 1.74, Tram
/// 16.17 × 2.53 × 3.53); nuScenes' as mmdetection3d does (car 4.63 × 1.97 × 1.74, truck 6.93
/// × 2.51 × 2.84, bus 11.19 × 2.94 × 3.47, pedestrian 0.73 × 0.67 × 1.77, bicycle 1.68 ×
/// 0.60 × 1.29, motorcycle 2.11 × 0.77 × 1.47). A class one dataset lacks takes the other's
/// (KITTI has no bus or motorcycle, nuScenes no tram); `Mean` is the mean of the two.
pub fn size_prior(class: &str, set: SizePriors) -> Option<SizePrior> {
    let p = |length, width, height, compact| SizePrior {
        length,
        width,
        height,
        compact,
    };
    let kitti = match class {
        "car" => p(3.88, 1.63, 1.53, false),
        "truck" => p(10.14, 2.59, 3.25, false),
        "bus" => p(11.19, 2.94, 3.47, false),
        "train" => p(16.17, 2.53, 3.53, false),
        "person" => p(0.84, 0.66, 1.76, true),
        "bicycle" => p(1.76, 0.60, 1.74, true),
        "motorcycle" => p(2.11, 0.77, 1.47, true),
        _ => return None,
    };
    let nuscenes = match class {
        "car" => p(4.63, 1.97, 1.74, false),
        "truck" => p(6.93, 2.51, 2.84, false),
        "person" => p(0.73, 0.67, 1.77, true),
        "bicycle" => p(1.68, 0.60, 1.29, true),
        _ => kitti,
    };
    Some(match set {
        SizePriors::Kitti => kitti,
        SizePriors::Nuscenes => nuscenes,
        SizePriors::Mean => p(
            (kitti.length + nuscenes.length) / 2.0,
            (kitti.width + nuscenes.width) / 2.0,
            (kitti.height + nuscenes.height) / 2.0,
            kitti.compact,
        ),
    })
}

/// The heading search of [`fit_lshape`]: the rectangle orientation, in [0, π/2), whose
/// sensor-facing edges the points hug most tightly (the variance criterion of Zhang et al.,
/// "Efficient L-shape fitting for vehicle detection using laser scanners", 2017). Returns
/// the angle and the rectangle's extents `[c1 min, c1 max, c2 min, c2 max]` along it and
/// across it.
pub fn lshape_orientation(xy: &[[f32; 2]], steps: usize) -> (f32, [f32; 4]) {
    let steps = steps.max(1);
    let step = std::f32::consts::FRAC_PI_2 / steps as f32;
    // An exhaustive search: the criterion is not smooth enough for coarse-to-fine (a 3°
    // grid refined at 0.5° moved boxes of the shared frames by several degrees).
    let mut best = (f32::NEG_INFINITY, 0.0f32, [0f32; 4]);
    for first in (0..steps).step_by(LANES) {
        let thetas: [f32; LANES] = std::array::from_fn(|l| (first + l) as f32 * step);
        let scores = variance_scores(xy, &thetas);
        for (l, (score, ext)) in scores.into_iter().enumerate().take(steps - first) {
            if score > best.0 {
                best = (score, thetas[l], ext);
            }
        }
    }
    (best.1, best.2)
}

/// Headings scored at once by [`variance_scores`]: a multiple of the vector width.
const LANES: usize = 8;

/// [`variance_score`] of `LANES` headings in one pass over the points, each heading in its
/// own lane with the same operations in the same order as the one-heading version, so the
/// scores are bit for bit the same; the lanes make it vector code.
fn variance_scores(xy: &[[f32; 2]], thetas: &[f32; LANES]) -> [(f32, [f32; 4]); LANES] {
    let sc: [(f32, f32); LANES] = thetas.map(f32::sin_cos);
    let (s, c): ([f32; LANES], [f32; LANES]) = (sc.map(|v| v.0), sc.map(|v| v.1));
    let (mut a0, mut a1) = ([f32::INFINITY; LANES], [f32::NEG_INFINITY; LANES]);
    let (mut b0, mut b1) = ([f32::INFINITY; LANES], [f32::NEG_INFINITY; LANES]);
    for p in xy {
        for l in 0..LANES {
            let c1 = p[0] * c[l] + p[1] * s[l];
            let c2 = -p[0] * s[l] + p[1] * c[l];
            a0[l] = a0[l].min(c1);
            a1[l] = a1[l].max(c1);
            b0[l] = b0[l].min(c2);
            b1[l] = b1[l].max(c2);
        }
    }
    let lo1: [bool; LANES] = std::array::from_fn(|l| a0[l].abs() <= a1[l].abs());
    let lo2: [bool; LANES] = std::array::from_fn(|l| b0[l].abs() <= b1[l].abs());
    let (mut s1, mut q1, mut n1) = ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
    let (mut s2, mut q2, mut n2) = ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
    for p in xy {
        for l in 0..LANES {
            let c1 = p[0] * c[l] + p[1] * s[l];
            let c2 = -p[0] * s[l] + p[1] * c[l];
            let d1 = if lo1[l] { c1 - a0[l] } else { a1[l] - c1 };
            let d2 = if lo2[l] { c2 - b0[l] } else { b1[l] - c2 };
            // Adding +0.0 leaves a sum as it is (the sums start at +0.0 and the distances
            // are never negative), so both sums can take every point, one of them zero.
            let near1 = d1 < d2;
            let (e1, e2) = if near1 { (d1, 0.0) } else { (0.0, d2) };
            s1[l] += e1;
            q1[l] += e1 * e1;
            n1[l] += if near1 { 1.0 } else { 0.0 };
            s2[l] += e2;
            q2[l] += e2 * e2;
            n2[l] += if near1 { 0.0 } else { 1.0 };
        }
    }
    std::array::from_fn(|l| {
        (
            -(variance(s1[l], q1[l], n1[l]) + variance(s2[l], q2[l], n2[l])),
            [a0[l], a1[l], b0[l], b1[l]],
        )
    })
}

fn variance(s: f32, q: f32, n: f32) -> f32 {
    if n > 0.0 {
        (q / n - (s / n).powi(2)).max(0.0)
    } else {
        0.0
    }
}

/// The variance criterion of one heading: minus the summed variances of the points'
/// distances to the sensor-facing edge each is nearer to; and the rectangle's extents.
fn variance_score(
    xy: &[[f32; 2]],
    theta: f32,
    scratch: &mut (Vec<f32>, Vec<f32>),
) -> (f32, [f32; 4]) {
    let (c1, c2) = (&mut scratch.0, &mut scratch.1);
    let (s, c) = theta.sin_cos();
    let (mut a0, mut a1, mut b0, mut b1) = (
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
    );
    for (i, p) in xy.iter().enumerate() {
        c1[i] = p[0] * c + p[1] * s;
        c2[i] = -p[0] * s + p[1] * c;
        a0 = a0.min(c1[i]);
        a1 = a1.max(c1[i]);
        b0 = b0.min(c2[i]);
        b1 = b1.max(c2[i]);
    }
    // The visible edge of each axis is the one facing the sensor (at the origin). Each point
    // belongs to the visible edge it is nearer to; the criterion is how tightly the points hug
    // their edges: the variance of their distances (Zhang et al.'s variance criterion, which
    // they found the most robust of their three).
    let (lo1, lo2) = (a0.abs() <= a1.abs(), b0.abs() <= b1.abs());
    let (mut s1, mut q1, mut n1, mut s2, mut q2, mut n2) = (0f32, 0f32, 0f32, 0f32, 0f32, 0f32);
    for i in 0..xy.len() {
        let d1 = if lo1 { c1[i] - a0 } else { a1 - c1[i] };
        let d2 = if lo2 { c2[i] - b0 } else { b1 - c2[i] };
        if d1 < d2 {
            s1 += d1;
            q1 += d1 * d1;
            n1 += 1.0;
        } else {
            s2 += d2;
            q2 += d2 * d2;
            n2 += 1.0;
        }
    }
    (
        -(variance(s1, q1, n1) + variance(s2, q2, n2)),
        [a0, a1, b0, b1],
    )
}

/// Grows the extent `[lo, hi]` (coordinates along one box axis; the sensor is at `s`) to
/// `want`, away from the sensor: the near face is seen, the far one is not.
fn grow(lo: f32, hi: f32, s: f32, want: f32) -> (f32, f32) {
    if hi - lo >= want {
        return (lo, hi);
    }
    if s <= lo {
        (lo, lo + want)
    } else if s >= hi {
        (hi - want, hi)
    } else {
        // Seen face-on across this axis: both ends may be cut, grow both.
        let m = (lo + hi) / 2.0;
        (m - want / 2.0, m + want / 2.0)
    }
}

/// Fits a box to an object's points (LiDAR frame, sensor at the origin): L-shape heading,
/// extents grown to the class prior away from the sensor, bottom on the local ground
/// `ground_z` (`None` = the lowest point).
pub fn fit_lshape(points: &[[f32; 3]], prior: Option<SizePrior>, ground_z: Option<f32>) -> Box3d {
    if points.len() < 2 {
        return fit_box(points);
    }
    let xy: Vec<[f32; 2]> = points.iter().map(|p| [p[0], p[1]]).collect();
    // The heading from at most `ORIENTATION_POINTS` of them (every k-th: points come ring by
    // ring, so a stride keeps every ring), the extents from all.
    const ORIENTATION_POINTS: usize = 256;
    let stride = xy.len().div_ceil(ORIENTATION_POINTS).max(1);
    let sample: Vec<[f32; 2]> = xy.iter().step_by(stride).copied().collect();
    let (mut theta, _) = lshape_orientation(&sample, 90);
    let mut scratch = (vec![0.0; xy.len()], vec![0.0; xy.len()]);
    let (_, [mut a0, mut a1, mut b0, mut b1]) = variance_score(&xy, theta, &mut scratch);
    let n = points.len() as f32;
    let centroid = xy
        .iter()
        .fold([0f32; 2], |m, p| [m[0] + p[0] / n, m[1] + p[1] / n]);
    let ray = centroid[1].atan2(centroid[0]);
    // Which axis is the length: the clearly longer visible edge; when neither edge is longer
    // than the class is wide, the view is end-on or partial: only one face of the object is
    // seen, and a face seen end-on is across the viewing ray, so the heading is the ray
    // (an L-shape search over a single face, often a few points far away, picks a heading
    // from noise).
    let (e1, e2) = (a1 - a0, b1 - b0);
    let end_on = prior.is_some_and(|p| e1.max(e2) <= p.width * 1.2);
    let along1 = if end_on {
        theta = ray.rem_euclid(std::f32::consts::FRAC_PI_2);
        [a0, a1, b0, b1] = variance_score(&xy, theta, &mut scratch).1;
        crate::fusion::boxfit::angle_diff_half_pi(theta, ray) <= std::f32::consts::FRAC_PI_4
    } else {
        e1 >= e2
    };
    let (s, c) = theta.sin_cos();
    // Extents in the (axis 1, axis 2) frame; the sensor sits at (0, 0).
    let (mut r1, mut r2) = ((a0, a1), (b0, b1));
    if let Some(p) = prior {
        let (want1, want2) = if along1 {
            (p.length, p.width)
        } else {
            (p.width, p.length)
        };
        if p.compact {
            // Centred on the points (their median, robust to a stray return behind), as
            // large as they spread but at least the class's size and at most twice it.
            let (mut u, mut v): (Vec<f32>, Vec<f32>) = xy
                .iter()
                .map(|q| (q[0] * c + q[1] * s, -q[0] * s + q[1] * c))
                .unzip();
            let (mu, mv) = (median(&mut u), median(&mut v));
            let h1 = (a1 - a0).clamp(want1, 2.0 * want1) / 2.0;
            let h2 = (b1 - b0).clamp(want2, 2.0 * want2) / 2.0;
            r1 = (mu - h1, mu + h1);
            r2 = (mv - h2, mv + h2);
        } else {
            r1 = grow(a0, a1, 0.0, want1);
            r2 = grow(b0, b1, 0.0, want2);
        }
    }
    let (m1, m2) = ((r1.0 + r1.1) / 2.0, (r2.0 + r2.1) / 2.0);
    let centre = [m1 * c - m2 * s, m1 * s + m2 * c];
    let (length, width, yaw) = if along1 {
        (r1.1 - r1.0, r2.1 - r2.0, theta)
    } else {
        (
            r2.1 - r2.0,
            r1.1 - r1.0,
            theta + std::f32::consts::FRAC_PI_2,
        )
    };
    let ztop = points
        .iter()
        .map(|p| p[2])
        .fold(f32::NEG_INFINITY, f32::max);
    let zlow = points.iter().map(|p| p[2]).fold(f32::INFINITY, f32::min);
    let bottom = ground_z.map(|g| g.min(zlow)).unwrap_or(zlow);
    Box3d {
        center: [centre[0], centre[1], (bottom + ztop) / 2.0],
        length: length.max(MIN_EXTENT),
        width: width.max(MIN_EXTENT),
        height: (ztop - bottom).max(MIN_EXTENT),
        yaw: wrap_half_pi(yaw as f64) as f32,
    }
}

/// The median of `v` (reordered), 0 when empty.
fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f32::total_cmp).1
}

/// |a − b| for undirected axes, in [0, π/2].
pub fn angle_diff_half_pi(a: f32, b: f32) -> f32 {
    let d = (a - b).rem_euclid(std::f32::consts::PI);
    d.min(std::f32::consts::PI - d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_heading_search_in_lanes_scores_exactly_as_one_heading_at_a_time() {
        // Scattered points (a fixed linear congruential sequence) on both sides of the
        // sensor, with duplicates and a point at the origin, in clouds of every size
        // around the lane width.
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 40.0 - 20.0
        };
        for n in [1usize, 2, 7, 8, 9, 63, 256, 1000] {
            let mut xy: Vec<[f32; 2]> = (0..n).map(|_| [next(), next()]).collect();
            if n > 2 {
                xy[1] = xy[0];
                xy[2] = [0.0, 0.0];
            }
            for steps in [1usize, 7, 90, 180] {
                let step = std::f32::consts::FRAC_PI_2 / steps as f32;
                let mut scratch = (vec![0f32; n], vec![0f32; n]);
                let mut want = (f32::NEG_INFINITY, 0.0f32, [0f32; 4]);
                for k in 0..steps {
                    let theta = k as f32 * step;
                    let one = variance_score(&xy, theta, &mut scratch);
                    let lanes = variance_scores(&xy, &[theta; LANES]);
                    for (score, ext) in lanes {
                        assert_eq!(score.to_bits(), one.0.to_bits(), "n {n} θ {theta}");
                        assert_eq!(ext.map(f32::to_bits), one.1.map(f32::to_bits));
                    }
                    if one.0 > want.0 {
                        want = (one.0, theta, one.1);
                    }
                }
                let (theta, ext) = lshape_orientation(&xy, steps);
                assert_eq!(theta.to_bits(), want.1.to_bits(), "n {n} steps {steps}");
                assert_eq!(ext.map(f32::to_bits), want.2.map(f32::to_bits));
            }
        }
    }

    #[test]
    fn rotated_rectangle_is_recovered() {
        // A 4 m × 2 m rectangle at 30°, sampled on its outline.
        let yaw = 30f64.to_radians();
        let (s, c) = yaw.sin_cos();
        let mut pts = Vec::new();
        for i in 0..=40 {
            for &(u, v) in &[(i as f64 * 0.1 - 2.0, -1.0), (i as f64 * 0.1 - 2.0, 1.0)] {
                pts.push([
                    (5.0 + u * c - v * s) as f32,
                    (3.0 + u * s + v * c) as f32,
                    (i % 3) as f32 * 0.5,
                ]);
            }
        }
        let b = fit_box(&pts);
        assert!((b.length - 4.0).abs() < 1e-3, "{b:?}");
        assert!((b.width - 2.0).abs() < 1e-3, "{b:?}");
        assert!((b.yaw as f64 - yaw).abs() < 1e-4, "{b:?}");
        assert!((b.center[0] - 5.0).abs() < 1e-3 && (b.center[1] - 3.0).abs() < 1e-3);
        assert!((b.height - 1.0).abs() < 1e-6 && (b.center[2] - 0.5).abs() < 1e-6);
    }

    /// The outline of a 4.2 m × 1.8 m car at `centre`, heading `yaw`: the faces a sensor at
    /// the origin sees (its points nearer than the centre).
    fn visible_outline(centre: [f32; 2], yaw: f32) -> Vec<[f32; 3]> {
        let (s, c) = yaw.sin_cos();
        let mut pts = Vec::new();
        for i in 0..=42 {
            for &(u, v) in &[
                (i as f32 * 0.1 - 2.1, -0.9),
                (i as f32 * 0.1 - 2.1, 0.9),
                (-2.1, i as f32 * 1.8 / 42.0 - 0.9),
                (2.1, i as f32 * 1.8 / 42.0 - 0.9),
            ] {
                let p = [centre[0] + u * c - v * s, centre[1] + u * s + v * c];
                // A point on a face turned away from the sensor is hidden.
                let (nu, nv) = if v.abs() == 0.9 {
                    (0.0, v.signum())
                } else {
                    (u.signum(), 0.0)
                };
                let n = [nu * c - nv * s, nu * s + nv * c];
                if n[0] * p[0] + n[1] * p[1] < 0.0 {
                    for z in [-1.2, -0.8] {
                        pts.push([p[0], p[1], z]);
                    }
                }
            }
        }
        pts
    }

    #[test]
    fn an_l_shaped_view_gives_the_heading_and_the_box() {
        let yaw = 25f32.to_radians();
        let pts = visible_outline([15.0, 4.0], yaw);
        let b = fit_lshape(&pts, size_prior("car", SizePriors::Kitti), Some(-1.7));
        assert!(
            angle_diff_half_pi(b.yaw, yaw) < 1.5f32.to_radians(),
            "{b:?}"
        );
        assert!(
            (b.length - 4.2).abs() < 0.1 && (b.width - 1.8).abs() < 0.1,
            "{b:?}"
        );
        assert!(
            (b.center[0] - 15.0).abs() < 0.1 && (b.center[1] - 4.0).abs() < 0.1,
            "{b:?}"
        );
        // Bottom on the ground, top at the highest point.
        assert!((b.center[2] - b.height / 2.0 + 1.7).abs() < 1e-5, "{b:?}");
        assert!((b.center[2] + b.height / 2.0 + 0.8).abs() < 1e-5, "{b:?}");
    }

    #[test]
    fn the_prior_sets_are_the_datasets_class_means() {
        let car = |set| size_prior("car", set).unwrap();
        assert_eq!(car(SizePriors::Kitti).length, 3.88);
        assert_eq!(car(SizePriors::Nuscenes).length, 4.63);
        assert!((car(SizePriors::Mean).length - 4.255).abs() < 1e-5);
        // What one dataset lacks comes from the other.
        for set in [SizePriors::Kitti, SizePriors::Nuscenes, SizePriors::Mean] {
            assert_eq!(size_prior("bus", set).unwrap().length, 11.19);
            assert_eq!(size_prior("train", set).unwrap().length, 16.17);
            assert!(size_prior("person", set).unwrap().compact);
            assert_eq!(size_prior("chair", set), None);
        }
    }

    #[test]
    fn a_rear_view_grows_to_the_prior_away_from_the_sensor() {
        // Only the rear face of a car straight ahead, 1.5 m wide (the prior's 1.63 m less
        // what the outermost rings miss) at x = 20 m.
        let pts: Vec<[f32; 3]> = (0..=15)
            .flat_map(|i| {
                [
                    [20.0, i as f32 * 0.1 - 0.75, -1.0],
                    [20.0, i as f32 * 0.1 - 0.75, -0.6],
                ]
            })
            .collect();
        let prior = size_prior("car", SizePriors::Kitti).unwrap();
        let b = fit_lshape(&pts, Some(prior), None);
        // Heading along the viewing ray, length grown behind the seen face.
        assert!(angle_diff_half_pi(b.yaw, 0.0) < 1e-3, "{b:?}");
        assert!((b.length - prior.length).abs() < 1e-4, "{b:?}");
        assert!(
            (b.center[0] - (20.0 + prior.length / 2.0)).abs() < 1e-3,
            "{b:?}"
        );
        assert!((b.width - prior.width).abs() < 1e-4, "{b:?}");
        assert!(b.center[1].abs() < 1e-3, "{b:?}");
    }

    #[test]
    fn the_rectangle_holds_every_point_of_a_scattered_cloud() {
        // A deterministic scatter (a linear congruential sequence), not a neat outline.
        let mut x = 12345u64;
        let mut next = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 33) as f64 / (1u64 << 31) as f64
        };
        let pts: Vec<[f64; 2]> = (0..500)
            .map(|_| [10.0 + 4.0 * next(), 5.0 + 1.5 * next() + next()])
            .collect();
        let hull = convex_hull(&pts);
        let (c, l, w, yaw) = min_area_rect(&pts);
        let (s, co) = yaw.sin_cos();
        for p in &pts {
            let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
            assert!((dx * co + dy * s).abs() <= l / 2.0 + 1e-9);
            assert!((-dx * s + dy * co).abs() <= w / 2.0 + 1e-9);
        }
        // Every point is on the inner side of every hull edge.
        for i in 0..hull.len() {
            let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
            assert!(pts.iter().all(|p| cross(a, b, *p) >= -1e-9));
        }
    }
}
