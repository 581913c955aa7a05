//! Ground: a global plane found by RANSAC over the points in view, refined locally by a
//! bird's-eye-view grid of the lowest near-plane points. Ground points never take an
//! object label, and a box's bottom sits on the local ground under it.
//!
//! A single plane is wrong wherever the road bends, rises or meets a kerb; the grid follows
//! those changes at the scale of one object, and the plane stays the reference where the
//! grid has no ground returns (under large objects, far away).

use crate::num::floor_i32;

/// SplitMix64: tiny and well known, enough for a reproducible RANSAC.
pub(crate) struct SplitMix64(pub u64);

impl SplitMix64 {
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    pub(crate) fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
}

/// How the ground is found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundParams {
    /// RANSAC inlier band, m.
    pub plane_tolerance: f32,
    /// Largest tilt of the ground plane from the LiDAR's xy plane, degrees.
    pub max_tilt_deg: f32,
    pub iterations: usize,
    /// Points used by RANSAC (a stride sample of the points in view).
    pub sample: usize,
    /// Side of a grid cell, m.
    pub cell: f32,
    /// Points within this height of the plane are ground candidates for the grid, m.
    pub band: f32,
    /// A grid cell whose points span more height than this holds an object, m.
    pub flat: f32,
    pub seed: u64,
}

impl Default for GroundParams {
    fn default() -> Self {
        GroundParams {
            plane_tolerance: 0.15,
            max_tilt_deg: 15.0,
            iterations: 80,
            sample: 3000,
            cell: 1.0,
            band: 0.4,
            flat: 0.25,
            seed: 0x6a09_e667,
        }
    }
}

/// The ground of one sweep, in the LiDAR frame.
#[derive(Debug, Clone)]
pub struct Ground {
    /// Unit normal (n_z > 0) and offset: the height above the plane is `n · p + d`.
    pub normal: [f32; 3],
    pub d: f32,
    cell: f32,
    origin: [i32; 2],
    dims: [usize; 2],
    /// Per cell: the local ground as a height above the plane (0 = the plane itself).
    local: Vec<f32>,
}

fn plane_through(a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> Option<([f32; 3], f32)> {
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let mut n = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if len.is_nan() || len <= 1e-6 {
        return None;
    }
    if n[2] < 0.0 {
        n = n.map(|x| -x);
    }
    let n = n.map(|x| x / len);
    Some((n, -(n[0] * a[0] + n[1] * a[1] + n[2] * a[2])))
}

/// Least-squares plane z = a x + b y + c through points, as a unit normal and offset.
fn refine(points: &[[f32; 3]]) -> Option<([f32; 3], f32)> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as f64;
    let mean = points.iter().fold([0f64; 3], |m, p| {
        [m[0] + p[0] as f64, m[1] + p[1] as f64, m[2] + p[2] as f64]
    });
    let mean = mean.map(|v| v / n);
    let (mut sxx, mut sxy, mut syy, mut sxz, mut syz) = (0f64, 0f64, 0f64, 0f64, 0f64);
    for p in points {
        let (x, y, z) = (
            p[0] as f64 - mean[0],
            p[1] as f64 - mean[1],
            p[2] as f64 - mean[2],
        );
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
        sxz += x * z;
        syz += y * z;
    }
    let det = sxx * syy - sxy * sxy;
    if det.is_nan() || det.abs() <= 1e-9 {
        return None;
    }
    let a = (sxz * syy - syz * sxy) / det;
    let b = (syz * sxx - sxz * sxy) / det;
    // z − a x − b y − c = 0  →  n ∝ (−a, −b, 1).
    let len = (a * a + b * b + 1.0).sqrt();
    let nrm = [-a / len, -b / len, 1.0 / len];
    let d = -(nrm[0] * mean[0] + nrm[1] * mean[1] + nrm[2] * mean[2]);
    Some((nrm.map(|v| v as f32), d as f32))
}

impl Ground {
    /// Fits the ground to the points `idx` of `xyz` (the points in view). `None` when no
    /// plane within the tilt limit holds enough of them.
    pub fn fit(xyz: &[[f32; 3]], idx: &[u32], prm: &GroundParams) -> Option<Ground> {
        let stride = (idx.len() / prm.sample.max(1)).max(1);
        let sample: Vec<[f32; 3]> = idx
            .iter()
            .step_by(stride)
            .map(|&i| xyz[i as usize])
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .collect();
        if sample.len() < 10 {
            return None;
        }
        let min_nz = prm.max_tilt_deg.to_radians().cos();
        let mut rng = SplitMix64(prm.seed);
        let tol = prm.plane_tolerance;
        let mut best: Option<(i64, [f32; 3], f32)> = None;
        for _ in 0..prm.iterations {
            let (a, b, c) = (
                sample[rng.below(sample.len())],
                sample[rng.below(sample.len())],
                sample[rng.below(sample.len())],
            );
            let Some((n, d)) = plane_through(a, b, c) else {
                continue;
            };
            if n[2] < min_nz {
                continue;
            }
            // Inliers count for a plane, points clearly below it against: the real ground
            // has almost nothing under it, a roof or a bonnet has the road.
            let mut score = 0i64;
            for p in &sample {
                let h = n[0] * p[0] + n[1] * p[1] + n[2] * p[2] + d;
                if h.abs() <= tol {
                    score += 1;
                } else if h < -2.0 * tol {
                    score -= 2;
                }
            }
            if best.is_none_or(|b| score > b.0) {
                best = Some((score, n, d));
            }
        }
        let (score, mut n, mut d) = best?;
        if score < 10 {
            return None;
        }
        for _ in 0..2 {
            let inliers: Vec<[f32; 3]> = sample
                .iter()
                .copied()
                .filter(|p| (n[0] * p[0] + n[1] * p[1] + n[2] * p[2] + d).abs() <= tol)
                .collect();
            match refine(&inliers) {
                Some((rn, rd)) if rn[2] >= min_nz => {
                    n = rn;
                    d = rd;
                }
                _ => break,
            }
        }

        // The grid. A cell is ground-only when its points span little height (the lowest
        // is within `band` of the plane, the highest within `flat` of the lowest); a cell
        // with an object in it spans more, and its lowest point may be the object's
        // underside, so it tells nothing about the ground. The local ground of a cell is the
        // lowest ground-only cell of its 3×3 neighbourhood, so an object's cells take the
        // road beside it.
        let cell = prm.cell.max(0.1);
        let (mut lo, mut hi) = ([i32::MAX; 2], [i32::MIN; 2]);
        let key = |p: &[f32; 3]| [floor_i32(p[0] / cell), floor_i32(p[1] / cell)];
        let pts: Vec<([i32; 2], f32)> = idx
            .iter()
            .map(|&i| xyz[i as usize])
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .filter_map(|p| {
                let h = n[0] * p[0] + n[1] * p[1] + n[2] * p[2] + d;
                (h >= -prm.band && h <= 4.0).then(|| (key(&p), h))
            })
            .collect();
        for (k, _) in &pts {
            for a in 0..2 {
                lo[a] = lo[a].min(k[a] - 1);
                hi[a] = hi[a].max(k[a] + 1);
            }
        }
        if pts.is_empty() {
            return Some(Ground {
                normal: n,
                d,
                cell,
                origin: [0, 0],
                dims: [0, 0],
                local: Vec::new(),
            });
        }
        // Bound the grid: a sweep's points in view span at most a few hundred metres.
        let dims = [
            ((hi[0] - lo[0] + 1) as usize).min(2048),
            ((hi[1] - lo[1] + 1) as usize).min(2048),
        ];
        let mut minh = vec![f32::INFINITY; dims[0] * dims[1]];
        let mut maxh = vec![f32::NEG_INFINITY; dims[0] * dims[1]];
        for (k, h) in &pts {
            let (x, y) = ((k[0] - lo[0]) as usize, (k[1] - lo[1]) as usize);
            if x < dims[0] && y < dims[1] {
                minh[x * dims[1] + y] = minh[x * dims[1] + y].min(*h);
                maxh[x * dims[1] + y] = maxh[x * dims[1] + y].max(*h);
            }
        }
        for (m, x) in minh.iter_mut().zip(&maxh) {
            if *m > prm.band || *x - *m > prm.flat {
                *m = f32::INFINITY;
            }
        }
        let mut local = vec![0f32; dims[0] * dims[1]];
        for x in 0..dims[0] {
            for y in 0..dims[1] {
                let mut m = f32::INFINITY;
                for dx in x.saturating_sub(1)..=(x + 1).min(dims[0] - 1) {
                    for dy in y.saturating_sub(1)..=(y + 1).min(dims[1] - 1) {
                        m = m.min(minh[dx * dims[1] + dy]);
                    }
                }
                local[x * dims[1] + y] = if m.is_finite() { m } else { 0.0 };
            }
        }
        Some(Ground {
            normal: n,
            d,
            cell,
            origin: lo,
            dims,
            local,
        })
    }

    /// A flat plane `z = height` with no grid.
    #[cfg(test)]
    pub fn flat(height: f32) -> Ground {
        Ground {
            normal: [0.0, 0.0, 1.0],
            d: -height,
            cell: 1.0,
            origin: [0, 0],
            dims: [0, 0],
            local: Vec::new(),
        }
    }

    fn local_offset(&self, x: f32, y: f32) -> f32 {
        let kx = floor_i32(x / self.cell) - self.origin[0];
        let ky = floor_i32(y / self.cell) - self.origin[1];
        if kx < 0 || ky < 0 || kx as usize >= self.dims[0] || ky as usize >= self.dims[1] {
            return 0.0;
        }
        self.local[kx as usize * self.dims[1] + ky as usize]
    }

    /// Height of a point above the local ground, m.
    pub fn height(&self, p: &[f32; 3]) -> f32 {
        let n = &self.normal;
        n[0] * p[0] + n[1] * p[1] + n[2] * p[2] + self.d - self.local_offset(p[0], p[1])
    }

    /// The z of the local ground at (x, y).
    pub fn z_at(&self, x: f32, y: f32) -> f32 {
        let n = &self.normal;
        (self.local_offset(x, y) - self.d - n[0] * x - n[1] * y) / n[2]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tilted_floor_under_a_box_is_found() {
        // A floor rising 2 % along x at z = −1.7, 0.1 m grid, and a 1 m cube standing on it.
        let mut pts = Vec::new();
        for i in 0..200 {
            for j in -50..50 {
                let (x, y) = (i as f32 * 0.1, j as f32 * 0.1);
                pts.push([x, y, -1.7 + 0.02 * x]);
            }
        }
        let floor = pts.len();
        for i in 0..10 {
            for j in 0..10 {
                for k in 0..10 {
                    let (x, y) = (10.0 + i as f32 * 0.1, j as f32 * 0.1);
                    pts.push([x, y, -1.7 + 0.02 * x + 0.1 + k as f32 * 0.1]);
                }
            }
        }
        let idx: Vec<u32> = (0..pts.len() as u32).collect();
        let g = Ground::fit(&pts, &idx, &GroundParams::default()).unwrap();
        for p in &pts[..floor] {
            assert!(g.height(p).abs() < 0.02, "{p:?} {}", g.height(p));
        }
        for p in &pts[floor..] {
            assert!(g.height(p) > 0.08, "{p:?}");
        }
        assert!((g.z_at(10.5, 0.5) - (-1.7 + 0.21)).abs() < 0.02);
    }
}
