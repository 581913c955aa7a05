//! Oriented 3D boxes from an instance's points: the minimum-area rectangle in the ground
//! plane and the z extent, gravity-aligned.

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
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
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

#[cfg(test)]
mod tests {
    use super::*;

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
