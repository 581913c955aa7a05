//! Ego motion between consecutive sweeps, from the sweeps themselves: a point-to-point ICP on
//! their static structure (ground removed, voxel-thinned), for bags whose TF has no
//! `odom`/`map` frame above the LiDAR. A registration that does not converge onto shared
//! structure is a scene cut: tracks end there (the shared KITTI object bags are unrelated
//! frames played at 10 Hz, and must label exactly as sweeps labelled alone).
//!
//! The ground is left out because it is the same plane under every pose along the road: it
//! pins height, roll and pitch but lets ICP slide forward freely, and it is most of a sweep.

use rustc_hash::FxHashMap;

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::fusion::ground::{Ground, GroundParams};
use crate::num::{floor_f64_i32, floor_i32};

/// How sweeps are registered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoParams {
    /// Points farther than this from the sensor are left out, m: far returns are sparse, and
    /// a small heading error moves them the most.
    pub max_range: f32,
    /// Points lower than this above the ground are left out, m.
    pub min_height: f32,
    /// Side of the voxels the static points are thinned to, m.
    pub voxel: f32,
    /// Correspondence distance of the first iterations, m: above the largest motion between
    /// two sweeps at 10 Hz (30 m/s is 3 m; with a constant-velocity initial guess much less).
    pub start_distance: f32,
    /// Correspondence distance the search shrinks to, m.
    pub end_distance: f32,
    pub max_iterations: usize,
    /// The fraction of the current sweep's voxels within `end_distance` of the previous
    /// sweep's after convergence below which the two show different scenes.
    pub min_overlap: f32,
    /// Fewer static voxels than this in either sweep is no basis for a registration.
    pub min_points: usize,
    /// The iterations pair at most this many of the current sweep's points (evenly spread
    /// over the sweep); the overlap on a larger sample. Six unknowns need far fewer,
    /// and the pairing is the registration's whole cost.
    pub max_source_points: usize,
}

impl Default for EgoParams {
    fn default() -> Self {
        EgoParams {
            max_range: 40.0,
            min_height: 0.3,
            voxel: 0.3,
            start_distance: 2.0,
            end_distance: 0.3,
            max_iterations: 150,
            min_overlap: 0.5,
            min_points: 200,
            max_source_points: 800,
        }
    }
}

/// A rigid motion: `p_prev = motion * p_cur` takes a point of the current sweep into the
/// previous sweep's LiDAR frame (the current sensor pose in the previous one). Its yaw is
/// `rotation.euler_angles().2`.
pub type Motion = Isometry3<f64>;

/// A motion's heading about +z, rad.
pub(crate) fn yaw_of(m: &Motion) -> f64 {
    m.rotation.euler_angles().2
}

/// `a` in (-π, π].
pub(crate) fn wrap_pi(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let a = a.rem_euclid(t);
    if a > std::f64::consts::PI {
        a - t
    } else {
        a
    }
}

/// What registering two sweeps found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EgoMotion {
    Moved {
        motion: Motion,
        /// Fraction of the current sweep's static voxels matched within `end_distance`.
        overlap: f32,
        /// RMS distance of those matches, m.
        rmse: f32,
        iterations: usize,
    },
    /// The sweeps share too little static structure to be one scene.
    SceneCut {
        overlap: f32,
        /// Static points of the previous and the current sweep.
        points: (usize, usize),
    },
}

/// The static points of a sweep, thinned to one per voxel.
pub fn static_points(xyz: &[[f32; 3]], prm: &EgoParams) -> Vec<[f32; 3]> {
    let r2 = prm.max_range * prm.max_range;
    let near: Vec<u32> = (0..xyz.len() as u32)
        .filter(|&i| {
            let p = &xyz[i as usize];
            p[0] * p[0] + p[1] * p[1] < r2
        })
        .collect();
    let ground = Ground::fit(xyz, &near, &GroundParams::default());
    // Where RANSAC finds no plane (one sweep of kitti_raw_seq20), a level floor at the 2nd
    // percentile of z: keeping the ground instead doubles the sweep's voxels, and pairs of
    // ground voxels say nothing of the motion along the road.
    let floor = {
        let mut z: Vec<f32> = near.iter().map(|&i| xyz[i as usize][2]).collect();
        let k = z.len() / 50;
        if z.is_empty() {
            0.0
        } else {
            *z.select_nth_unstable_by(k, f32::total_cmp).1
        }
    };
    let height = |p: &[f32; 3]| match &ground {
        Some(g) => g.height(p),
        None => p[2] - floor,
    };
    // One real return per voxel, not the voxel's centroid: centroids of two sweeps sit on the
    // same grid, and below a voxel's length of motion ICP then locks onto the grid (on
    // kitti_raw_seq20 some pairs came out at 0.10 m between pairs at 0.25 m).
    let mut voxels: FxHashMap<[i32; 3], u32> =
        FxHashMap::with_capacity_and_hasher(near.len() / 8, Default::default());
    for &i in &near {
        let p = &xyz[i as usize];
        if height(p) < prm.min_height {
            continue;
        }
        voxels
            .entry(p.map(|v| floor_i32(v / prm.voxel)))
            .or_insert(i);
    }
    let mut kept: Vec<u32> = voxels.into_values().collect();
    // HashMap order is random per process; the registration must repeat exactly.
    kept.sort_unstable();
    kept.into_iter().map(|i| xyz[i as usize]).collect()
}

fn apply(m: &Motion, p: &[f32; 3]) -> Vector3<f64> {
    (m * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)).coords
}

/// The side of the neighbour grid's cells, m: a query looks at its own cell and the 26 around
/// it first, which holds its nearest neighbour whenever that is nearer than a cell.
const CELL: f32 = 0.5;

/// How many of the current sweep's points the overlap is measured on.
const OVERLAP_SAMPLE: usize = 2000;

fn cell_key(k: [i32; 3]) -> u64 {
    let m = |v: i32| (v as u64) & 0x1F_FFFF;
    (m(k[0]) << 42) | (m(k[1]) << 21) | m(k[2])
}

/// A grid over the previous sweep's points for nearest-neighbour queries: each cell's points
/// a range of one index array (no allocation per cell), cells found through an Fx hash (the
/// standard hasher's SipHash was most of a query's time).
struct Grid<'a> {
    points: &'a [[f32; 3]],
    cells: FxHashMap<u64, (u32, u32)>,
    order: Vec<u32>,
}

impl<'a> Grid<'a> {
    fn new(points: &'a [[f32; 3]]) -> Grid<'a> {
        let mut keyed: Vec<(u64, u32)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (cell_key(p.map(|v| floor_i32(v / CELL))), i as u32))
            .collect();
        keyed.sort_unstable();
        let mut cells = FxHashMap::default();
        let mut start = 0;
        while start < keyed.len() {
            let mut end = start + 1;
            while end < keyed.len() && keyed[end].0 == keyed[start].0 {
                end += 1;
            }
            cells.insert(keyed[start].0, (start as u32, end as u32));
            start = end;
        }
        Grid {
            points,
            cells,
            order: keyed.into_iter().map(|k| k.1).collect(),
        }
    }

    /// The nearest point within `max` of `q`, and its squared distance: the cells ring by
    /// ring outwards, until a ring cannot hold anything nearer than what was found. A cell
    /// (or a whole slab of them) farther from `q` than `max` or than the best so far is not
    /// looked up: at the end distance that is most of the 27 cells around `q`.
    fn nearest(&self, q: &Vector3<f64>, max: f64) -> Option<(u32, f64)> {
        self.search::<true>(q, max)
    }

    /// [`Grid::nearest`] with every cell of every ring looked up, as it was before it skipped
    /// far cells: the test oracle.
    #[cfg(test)]
    fn nearest_every_cell(&self, q: &Vector3<f64>, max: f64) -> Option<(u32, f64)> {
        self.search::<false>(q, max)
    }

    fn search<const SKIP_FAR: bool>(&self, q: &Vector3<f64>, max: f64) -> Option<(u32, f64)> {
        let c = CELL as f64;
        let reach = (max / c).ceil() as i32;
        let k = [q.x, q.y, q.z].map(|v| floor_f64_i32(v / c));
        let mut best: Option<(u32, f64)> = None;
        let max2 = max * max;
        // The squared gap along one axis between `v` and the cells `k + d` (whose bounds
        // are exact: CELL is a power of two). Summed in the order of a point's squared
        // distance, so that the sum is never above that of a point in the cell, rounding
        // included (every rounded operation is monotone).
        let gap2 = |v: f64, k: i32| -> f64 {
            let (lo, hi) = (k as f64 * c, (k + 1) as f64 * c);
            if v < lo {
                (lo - v).powi(2)
            } else if v > hi {
                (v - hi).powi(2)
            } else {
                0.0
            }
        };
        // Nothing in a cell this far can be taken: beyond `max`, or not nearer than the best.
        let too_far = |gap: f64, best: Option<(u32, f64)>| {
            SKIP_FAR && gap > best.map_or(max2, |(_, b)| b.min(max2))
        };
        for r in 0..=reach {
            for dx in -r..=r {
                let gx = gap2(q.x, k[0] + dx);
                if too_far(gx, best) {
                    continue;
                }
                for dy in -r..=r {
                    let gxy = gx + gap2(q.y, k[1] + dy);
                    if too_far(gxy, best) {
                        continue;
                    }
                    // Only the shell of ring r: its faces in z, every z on its sides.
                    let side = dx.abs() == r || dy.abs() == r;
                    let mut dz = -r;
                    while dz <= r {
                        let step = if side || dz == r { 1 } else { 2 * r };
                        if too_far(gxy + gap2(q.z, k[2] + dz), best) {
                            dz += step;
                            continue;
                        }
                        if let Some(&(a, b)) =
                            self.cells.get(&cell_key([k[0] + dx, k[1] + dy, k[2] + dz]))
                        {
                            for &j in &self.order[a as usize..b as usize] {
                                let p = &self.points[j as usize];
                                let d2 = (p[0] as f64 - q.x).powi(2)
                                    + (p[1] as f64 - q.y).powi(2)
                                    + (p[2] as f64 - q.z).powi(2);
                                if d2 <= max2 && best.is_none_or(|(_, b)| d2 < b) {
                                    best = Some((j, d2));
                                }
                            }
                        }
                        dz += step;
                    }
                }
            }
            // Every point of the rings beyond is at least r cells away.
            if best.is_some_and(|(_, d2)| d2 <= (r as f64 * c).powi(2)) {
                break;
            }
        }
        best
    }
}

/// The rotation and translation that best map `src` onto `dst` in the least-squares sense
/// (Kabsch, through the SVD of the cross-covariance; a reflection is turned back).
fn kabsch(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Motion> {
    let n = src.len() as f64;
    if src.len() < 3 {
        return None;
    }
    let cs = src.iter().sum::<Vector3<f64>>() / n;
    let cd = dst.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        h += (s - cs) * (d - cd).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut r = v_t.transpose() * u.transpose();
    if r.determinant() < 0.0 {
        let mut v = v_t.transpose();
        v.column_mut(2).neg_mut();
        r = v * u.transpose();
    }
    Some(Isometry3::from_parts(
        Translation3::from(cd - r * cs),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    ))
}

/// Registers the current sweep's static points onto the previous sweep's (both from
/// [`static_points`]), starting from `initial` (identity, or the last motion under constant
/// velocity).
pub fn register(
    prev: &[[f32; 3]],
    cur: &[[f32; 3]],
    initial: Motion,
    prm: &EgoParams,
) -> EgoMotion {
    if prev.len() < prm.min_points || cur.len() < prm.min_points {
        return EgoMotion::SceneCut {
            overlap: 0.0,
            points: (prev.len(), cur.len()),
        };
    }
    let grid = Grid::new(prev);
    let mut motion = initial;
    let mut distance = prm.start_distance as f64;
    let end = prm.end_distance as f64;
    // Fewer points while the search is wide: the first iterations only bring the sweeps
    // roughly together, and a point with no partner near looks through the most cells.
    let sample = |n: usize| -> Vec<[f32; 3]> {
        let stride = cur.len().div_ceil(n.max(1)).max(1);
        cur.iter().step_by(stride).copied().collect()
    };
    let (coarse, fine) = (
        sample(prm.max_source_points / 4),
        sample(prm.max_source_points),
    );
    let mut iterations = 0;
    let mut at_level = 0;
    let (mut src, mut dst) = (
        Vec::with_capacity(fine.len()),
        Vec::with_capacity(fine.len()),
    );
    while iterations < prm.max_iterations {
        iterations += 1;
        at_level += 1;
        src.clear();
        dst.clear();
        let pts = if distance > end { &coarse } else { &fine };
        for p in pts {
            let q = apply(&motion, p);
            if let Some((j, _)) = grid.nearest(&q, distance) {
                let t = &prev[j as usize];
                src.push(q);
                dst.push(Vector3::new(t[0] as f64, t[1] as f64, t[2] as f64));
            }
        }
        let Some(step) = kabsch(&src, &dst) else {
            break;
        };
        motion = step * motion;
        let (t, a) = (step.translation.vector.norm(), step.rotation.angle());
        if distance <= end {
            // The last distance runs to convergence: along a road point-to-point ICP slides
            // in small steps, and stopping early leaves the motion short.
            if t < 1e-4 && a < 1e-5 {
                break;
            }
        } else if (t < 1e-3 && a < 2e-4) || at_level >= 10 {
            // Converged at this distance (or near enough for a wider one): tighten it, so
            // that fewer wrong pairs pull.
            distance = (distance * 0.5).max(end);
            at_level = 0;
        }
    }
    // The overlap on an even sample of the sweep: a fraction, known to a percent from a few
    // thousand points, where all of them took a fifth of the registration.
    let check = sample(OVERLAP_SAMPLE);
    let (mut matched, mut sum2) = (0usize, 0.0f64);
    for p in &check {
        if let Some((_, d2)) = grid.nearest(&apply(&motion, p), end) {
            matched += 1;
            sum2 += d2;
        }
    }
    let overlap = matched as f32 / check.len() as f32;
    if overlap < prm.min_overlap {
        return EgoMotion::SceneCut {
            overlap,
            points: (prev.len(), cur.len()),
        };
    }
    EgoMotion::Moved {
        motion,
        overlap,
        rmse: (sum2 / matched.max(1) as f64).sqrt() as f32,
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skipping_far_cells_finds_exactly_the_nearest_point_every_cell_finds() {
        // Random points over a 30 m square, queried at and between them at the
        // registration's distances, and points on cell bounds and in line for the ties.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut pts: Vec<[f32; 3]> = (0..4000)
            .map(|_| {
                [
                    (next() * 30.0 - 15.0) as f32,
                    (next() * 30.0 - 15.0) as f32,
                    (next() * 4.0 - 1.0) as f32,
                ]
            })
            .collect();
        // Points on cell bounds and twins at one place: the ties.
        pts.extend((0..200).map(|i| [(i % 20) as f32 * 0.5, (i / 20) as f32 * 0.5, 0.5]));
        pts.extend((0..50).map(|i| [i as f32 * 0.25, 1.0, 1.0]));
        let grid = Grid::new(&pts);
        for t in 0..20_000 {
            let q = if t % 3 == 0 {
                let p = pts[t % pts.len()];
                Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
            } else {
                Vector3::new(
                    next() * 34.0 - 17.0,
                    next() * 34.0 - 17.0,
                    next() * 6.0 - 2.0,
                )
            };
            for max in [0.3, 0.6, 1.0, 2.0] {
                assert_eq!(
                    grid.nearest(&q, max),
                    grid.nearest_every_cell(&q, max),
                    "query {q:?} within {max}"
                );
            }
        }
    }

    #[test]
    fn kabsch_recovers_a_known_motion_exactly() {
        let rot = Rotation3::from_euler_angles(0.01, -0.02, 0.3);
        let t = Vector3::new(1.5, -0.4, 0.1);
        let src: Vec<Vector3<f64>> = (0..50)
            .map(|i| {
                let f = i as f64;
                Vector3::new(f.sin() * 10.0, (f * 0.7).cos() * 8.0, (f * 0.3).sin() * 2.0)
            })
            .collect();
        let dst: Vec<Vector3<f64>> = src.iter().map(|s| rot * s + t).collect();
        let m = kabsch(&src, &dst).unwrap();
        assert!((m.rotation.to_rotation_matrix().matrix() - rot.matrix()).norm() < 1e-9);
        assert!((m.translation.vector - t).norm() < 1e-9);
        assert!((m.rotation.euler_angles().2 - 0.3).abs() < 0.05);
    }

    #[test]
    fn too_few_static_points_are_a_scene_cut() {
        let few = vec![[1.0f32, 2.0, 3.0]; 10];
        assert!(matches!(
            register(&few, &few, Motion::identity(), &EgoParams::default()),
            EgoMotion::SceneCut { .. }
        ));
    }
}
