//! Objects cut by the image border: the camera sees part of a car, the LiDAR all of it. The
//! object found in the 2D box is grown into the points the camera does not see, as long as
//! they touch it and the whole still fits the class, so that its box is fitted to the whole
//! car rather than to the slice inside the image.

use std::collections::HashMap;

use crate::boxfit::{convex_hull, min_area_rect, SizePrior};
use crate::cluster::Radius;
use crate::ground::Ground;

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
/// size `prior` grown by `slack` (as the fragments of [`crate::denoise::object_points`]
/// are). When the connected points would make the object too large, the ones nearest the
/// object's points inside the image are kept.
pub fn grow_out_of_view(pool: &Pool<'_>, object: &[u32], prior: SizePrior, slack: f32) -> Vec<u32> {
    if object.is_empty() {
        return Vec::new();
    }
    let xyz = pool.xyz;
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for &i in object {
        let p = xyz[i as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let reach = prior.length * slack;
    let candidates: Vec<u32> = (0..xyz.len() as u32)
        .filter(|&i| {
            let k = i as usize;
            let p = xyz[k];
            !pool.in_image[k]
                && pool.instance[k] == 0
                && p[0] >= lo[0] - reach
                && p[0] <= hi[0] + reach
                && p[1] >= lo[1] - reach
                && p[1] <= hi[1] + reach
                && p[2] >= lo[2] - 0.5
                && p[2] <= hi[2] + 0.5
                && pool
                    .ground
                    .is_none_or(|g| g.height(&p) >= pool.ground_threshold)
        })
        .collect();
    if candidates.is_empty() {
        return Vec::new();
    }
    let range = |p: &[f32; 3]| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
    // One grid as coarse as the largest radius in play: the region is a few metres across.
    let cell = candidates
        .iter()
        .chain(object)
        .map(|&i| pool.radius.at(range(&xyz[i as usize])))
        .fold(pool.radius.min, f32::max)
        .max(1e-3);
    let key = |p: &[f32; 3]| {
        [
            (p[0] / cell).floor() as i32,
            (p[1] / cell).floor() as i32,
            (p[2] / cell).floor() as i32,
        ]
    };
    let mut grid: HashMap<[i32; 3], Vec<u32>> = HashMap::new();
    for (j, &i) in candidates.iter().enumerate() {
        grid.entry(key(&xyz[i as usize]))
            .or_default()
            .push(j as u32);
    }
    let mut taken = vec![false; candidates.len()];
    let mut frontier: Vec<[f32; 3]> = object.iter().map(|&i| xyz[i as usize]).collect();
    let mut grown: Vec<u32> = Vec::new();
    while let Some(p) = frontier.pop() {
        let k = key(&p);
        let rp = range(&p);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(v) = grid.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) else {
                        continue;
                    };
                    for &j in v {
                        if taken[j as usize] {
                            continue;
                        }
                        let q = xyz[candidates[j as usize] as usize];
                        // A pair is judged by its farther point's radius, as in clustering.
                        let r = pool.radius.at(rp.max(range(&q)));
                        let d2 =
                            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                        if d2 <= r * r {
                            taken[j as usize] = true;
                            grown.push(j);
                            frontier.push(q);
                        }
                    }
                }
            }
        }
    }
    if grown.is_empty() {
        return Vec::new();
    }
    // Nearest to the object's own points first, then as many as keep it within the prior.
    let n = object.len() as f32;
    let c = object.iter().fold([0f32; 2], |m, &i| {
        let p = xyz[i as usize];
        [m[0] + p[0] / n, m[1] + p[1] / n]
    });
    let d2c = |j: u32| {
        let q = xyz[candidates[j as usize] as usize];
        (q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2)
    };
    grown.sort_by(|&a, &b| d2c(a).total_cmp(&d2c(b)));
    let xy = |i: u32| {
        let p = xyz[i as usize];
        [p[0] as f64, p[1] as f64]
    };
    let base: Vec<[f64; 2]> = convex_hull(&object.iter().map(|&i| xy(i)).collect::<Vec<_>>());
    let fits = |k: usize| {
        let mut pts = base.clone();
        pts.extend(grown[..k].iter().map(|&j| xy(candidates[j as usize])));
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
    let mut out: Vec<u32> = grown[..ok]
        .iter()
        .map(|&j| candidates[j as usize])
        .collect();
    out.sort_unstable();
    out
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
