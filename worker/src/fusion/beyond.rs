//! Objects cut by the image border: the camera sees part of a car, the LiDAR all of it. The
//! object found in the 2D box is grown into the points the camera does not see, as long as
//! they touch it and the whole still fits the class, so that its box is fitted to the whole
//! car rather than to the slice inside the image.

use std::collections::HashMap;
use std::hash::BuildHasherDefault;

use crate::fusion::boxfit::{convex_hull, min_area_rect, SizePrior};
use crate::fusion::cluster::{euclidean, CellHasher, Radius};
use crate::fusion::ground::Ground;
use crate::num::floor_i64;

/// Whether a 2D box reaches the edge of its `width` × `height` image (within `margin` px):
/// the object may go on past it.
pub fn at_border(bbox: &[f32; 4], width: u32, height: u32, margin: f32) -> bool {
    bbox[0] <= margin
        || bbox[1] <= margin
        || bbox[2] >= width as f32 - margin
        || bbox[3] >= height as f32 - margin
}

/// What [`grow_out_of_view`] may take.
pub struct Pool<'a> {
    pub xyz: &'a [[f32; 3]],
    /// Per point: whether it projects into the camera's image (those are the box's business).
    pub in_image: &'a [bool],
    /// Per point: its instance so far (0 = free).
    pub instance: &'a [u32],
    pub ground: Option<&'a Ground>,
    /// Points lower than this above the local ground are ground, m.
    pub ground_threshold: f32,
    pub radius: Radius,
}

/// The free, non-ground points outside the camera's image that are connected to `object`
/// (chains of neighbours within the clustering radius) and keep the object within the class
/// size `prior` grown by `slack` (as the fragments of [`crate::fusion::denoise::object_points`]
/// are). When the connected points would make the object too large, the ones nearest the
/// object's points inside the image are kept.
pub fn grow_out_of_view(pool: &Pool<'_>, object: &[u32], prior: SizePrior, slack: f32) -> Vec<u32> {
    if object.is_empty() {
        return Vec::new();
    }
    let xyz = pool.xyz;
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    // The object's points of least and greatest x and y.
    let mut extreme = [xyz[object[0] as usize]; 4];
    for &i in object {
        let p = xyz[i as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
        for (k, e) in extreme.iter_mut().enumerate() {
            let (a, low) = (k / 2, k % 2 == 0);
            if (low && p[a] < e[a]) || (!low && p[a] > e[a]) {
                *e = p;
            }
        }
    }
    // Any two points of an object that fits the prior are at most its slack diagonal
    // apart (in the ground plane), so a candidate lies within that of each of the object's
    // extreme points.
    let reach = slack * prior.length.hypot(prior.width);
    let candidates: Vec<u32> = (0..xyz.len() as u32)
        .filter(|&i| {
            let k = i as usize;
            let p = xyz[k];
            !pool.in_image[k]
                && pool.instance[k] == 0
                && p[0] >= hi[0] - reach
                && p[0] <= lo[0] + reach
                && p[1] >= hi[1] - reach
                && p[1] <= lo[1] + reach
                && p[2] >= lo[2] - 0.5
                && p[2] <= hi[2] + 0.5
                && extreme
                    .iter()
                    .all(|e| (p[0] - e[0]).powi(2) + (p[1] - e[1]).powi(2) <= reach * reach)
                && pool
                    .ground
                    .is_none_or(|g| g.height(&p) >= pool.ground_threshold)
        })
        .collect();
    if candidates.is_empty() {
        return Vec::new();
    }
    // Connected = one Euclidean cluster with the object (the clustering of the boxes, with
    // its range-adaptive radius). Only the object's points within reach of a candidate can
    // connect one, so only those are clustered with them.
    let (mut clo, mut chi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for &i in &candidates {
        let p = xyz[i as usize];
        for a in 0..3 {
            clo[a] = clo[a].min(p[a]);
            chi[a] = chi[a].max(p[a]);
        }
    }
    let r = pool.radius.max.max(pool.radius.min);
    let near: Vec<[f32; 3]> = object
        .iter()
        .map(|&i| xyz[i as usize])
        .filter(|p| (0..3).all(|a| p[a] >= clo[a] - r && p[a] <= chi[a] + r))
        .collect();
    if near.is_empty() {
        return Vec::new();
    }
    // Near the sensor a car's side holds thousands of points per square metre, far more
    // than connectivity at the clustering radius needs: the points are thinned to one per
    // voxel of half the smallest radius, the thinned points clustered, and every point
    // takes its voxel's cluster.
    let voxel = (pool.radius.min / 2.0).max(1e-3);
    let key = |p: &[f32; 3]| {
        let k = |v: f32| (floor_i64(v / voxel) & 0x1F_FFFF) as u64;
        (k(p[0]) << 42) | (k(p[1]) << 21) | k(p[2])
    };
    let mut rep_of: HashMap<u64, u32, BuildHasherDefault<CellHasher>> =
        HashMap::with_capacity_and_hasher(candidates.len() / 4, Default::default());
    let mut reps: Vec<[f32; 3]> = Vec::new();
    let voxel_of: Vec<u32> = candidates
        .iter()
        .map(|&i| {
            let p = xyz[i as usize];
            *rep_of.entry(key(&p)).or_insert_with(|| {
                reps.push(p);
                reps.len() as u32 - 1
            })
        })
        .collect();
    let n_reps = reps.len();
    let mut seen: std::collections::HashSet<u64, BuildHasherDefault<CellHasher>> =
        Default::default();
    reps.extend(near.iter().filter(|p| seen.insert(key(p))));
    let (cluster, nc) = euclidean(&reps, &pool.radius);
    let mut joined = vec![false; nc];
    for &c in &cluster[n_reps..] {
        joined[c as usize] = true;
    }
    // The voxels (by their points) that joined the object.
    let mut grown: Vec<u32> = (0..n_reps as u32)
        .filter(|&v| joined[cluster[v as usize] as usize])
        .collect();
    if grown.is_empty() {
        return Vec::new();
    }
    // Nearest to the object's own points first, then as many as keep it within the prior
    // (voxel by voxel: the rectangle's extent needs no more detail than that).
    let n = object.len() as f32;
    let c = object.iter().fold([0f32; 2], |m, &i| {
        let p = xyz[i as usize];
        [m[0] + p[0] / n, m[1] + p[1] / n]
    });
    let d2c = |v: u32| {
        let q = reps[v as usize];
        (q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2)
    };
    grown.sort_by(|&a, &b| d2c(a).total_cmp(&d2c(b)));
    let base: Vec<[f64; 2]> = convex_hull(
        &object
            .iter()
            .map(|&i| [xyz[i as usize][0] as f64, xyz[i as usize][1] as f64])
            .collect::<Vec<_>>(),
    );
    let fits = |k: usize| {
        let mut pts = base.clone();
        pts.extend(grown[..k].iter().map(|&v| {
            let q = reps[v as usize];
            [q[0] as f64, q[1] as f64]
        }));
        let (_, l, w, _) = min_area_rect(&pts);
        l as f32 <= prior.length * slack && w as f32 <= prior.width * slack
    };
    // Fitting is monotone in k (more points, a larger rectangle): bisect the largest k.
    let (mut ok, mut bad) = (0usize, grown.len() + 1);
    if fits(grown.len()) {
        ok = grown.len();
    } else {
        while bad - ok > 1 {
            let mid = (ok + bad) / 2;
            if fits(mid) {
                ok = mid;
            } else {
                bad = mid;
            }
        }
    }
    let mut kept = vec![false; n_reps];
    for &v in &grown[..ok] {
        kept[v as usize] = true;
    }
    (0..candidates.len())
        .filter(|&j| kept[voxel_of[j] as usize])
        .map(|j| candidates[j])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 m × 1.8 m × 1.4 m car body sampled every 0.1 m on its outline at heights 0.3–1.5
    /// m above a flat ground at z = 0, centred at (x, y).
    fn car(x: f32, y: f32) -> Vec<[f32; 3]> {
        let mut v = Vec::new();
        for i in 0..=40 {
            for k in 3..=15 {
                let z = k as f32 * 0.1;
                let u = x - 2.0 + i as f32 * 0.1;
                v.push([u, y - 0.9, z]);
                v.push([u, y + 0.9, z]);
            }
        }
        v
    }

    #[test]
    fn a_car_cut_by_the_image_edge_takes_its_points_beyond_it_and_no_more() {
        let mut xyz = car(5.0, 3.0);
        // A second car 1.5 m behind it in line: not connected.
        xyz.extend(car(9.5, 3.0));
        // The ground.
        for i in 0..100 {
            for j in 0..60 {
                xyz.push([i as f32 * 0.2, j as f32 * 0.1, 0.0]);
            }
        }
        // The image ends at x = 5: the camera sees the front half of the first car only.
        let in_image: Vec<bool> = xyz.iter().map(|p| p[0] <= 5.0).collect();
        let instance = vec![0u32; xyz.len()];
        let object: Vec<u32> = (0..xyz.len() as u32)
            .filter(|&i| {
                let p = xyz[i as usize];
                in_image[i as usize] && p[2] > 0.2 && p[0] >= 3.0
            })
            .collect();
        let ground = Ground::flat(0.0);
        let pool = Pool {
            xyz: &xyz,
            in_image: &in_image,
            instance: &instance,
            ground: Some(&ground),
            ground_threshold: 0.2,
            radius: Radius {
                min: 0.3,
                per_m: 0.015,
                max: 2.0,
            },
        };
        let prior = SizePrior {
            length: 4.26,
            width: 1.8,
            height: 1.63,
            compact: false,
        };
        let grown = grow_out_of_view(&pool, &object, prior, 1.25);
        // Every point of the first car past the edge, none of the second, no ground.
        let want: Vec<u32> = (0..xyz.len() as u32)
            .filter(|&i| {
                let p = xyz[i as usize];
                !in_image[i as usize] && p[2] > 0.2 && p[0] <= 7.0
            })
            .collect();
        assert_eq!(grown, want);
        // A tight prior keeps the nearest part only.
        let tight = SizePrior {
            length: 2.8,
            width: 1.9,
            ..prior
        };
        let some = grow_out_of_view(&pool, &object, tight, 1.0);
        assert!(!some.is_empty() && some.len() < want.len());
        assert!(some.iter().all(|&i| xyz[i as usize][0] <= 5.0 + 0.8 + 1e-4));
        // Taken points are not free.
        let mut taken = instance.clone();
        for &i in &want {
            taken[i as usize] = 9;
        }
        let pool = Pool {
            instance: &taken,
            ..pool
        };
        assert!(grow_out_of_view(&pool, &object, prior, 1.25).is_empty());
        assert!(at_border(&[0.0, 10.0, 50.0, 60.0], 100, 100, 2.0));
        assert!(!at_border(&[3.0, 10.0, 50.0, 60.0], 100, 100, 2.0));
    }
}
