//! Euclidean clustering with a range-adaptive radius: two points are neighbours when they
//! are closer than `max(min_radius, radius_per_m · range)`. LiDAR rings spread with distance
//! (a 64-beam sensor's rings are ~0.4° apart: 7 cm at 10 m, 28 cm at 40 m), so a fixed radius
//! either cuts far objects into rings or merges near ones with what stands behind them.

use std::collections::HashMap;

use crate::num::floor_i32;

/// Neighbourhood radius at a given range from the sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Radius {
    pub min: f32,
    pub per_m: f32,
    /// Upper bound, so that one grid cell never spans a whole scene.
    pub max: f32,
}

impl Radius {
    pub fn at(&self, range: f32) -> f32 {
        (self.per_m * range).clamp(self.min, self.max.max(self.min))
    }
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let p = parent[i as usize];
        parent[i as usize] = parent[p as usize];
        i = p;
    }
    i
}

/// A multiplicative hash for packed cell keys: SipHash (the std default) costs more than the
/// distance tests it guards.
#[derive(Default)]
pub(crate) struct CellHasher(u64);

impl std::hash::Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (v ^ (v >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

type CellMap = HashMap<u64, (u32, u32), std::hash::BuildHasherDefault<CellHasher>>;

/// A cell of the grid, packed into one key (21 bits per axis: ±1 million cells).
fn pack(k: [i32; 3]) -> u64 {
    let f = |v: i32| (v as i64 & 0x1F_FFFF) as u64;
    (f(k[0]) << 42) | (f(k[1]) << 21) | f(k[2])
}

/// The points of one range band, in a grid of cells as large as the band's largest radius.
struct Band {
    cell: f32,
    /// Upper range of the band (∞ for the last).
    max_range: f32,
    /// Point indices sorted by cell; each cell a run of it.
    order: Vec<u32>,
    cells: CellMap,
}

impl Band {
    fn key(&self, p: &[f32; 3]) -> [i32; 3] {
        [0, 1, 2].map(|a| floor_i32(p[a] / self.cell))
    }
}

/// Clusters `points` (positions in the sensor frame, so that |p| is the range). Returns
/// each point's cluster, numbered 0.. in order of first appearance, and the cluster count.
///
/// A single grid would need cells as large as the largest radius, and near the sensor,
/// where points are dense and the radius small, every point would then test hundreds of
/// others. So the points fall into range bands in which the radius at most doubles, each
/// with its own grid; a pair is tested by its farther point (the larger radius decides),
/// in its own band's grid and, near a band's lower edge, in the grids of the bands below.
pub fn euclidean(points: &[[f32; 3]], radius: &Radius) -> (Vec<u32>, usize) {
    let n = points.len();
    if n == 0 {
        return (Vec::new(), 0);
    }
    let range: Vec<f32> = points
        .iter()
        .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
        .collect();
    let eps: Vec<f32> = range.iter().map(|r| radius.at(*r)).collect();
    let min = radius.min.max(1e-3);
    // Band 0: the flat radius; band k ≥ 1: radius in [min·2^(k−1), min·2^k).
    let band_of = |e: f32| -> usize {
        if e <= min {
            0
        } else {
            ((e / min).log2().floor() as usize + 1).min(16)
        }
    };
    let band: Vec<usize> = eps.iter().map(|&e| band_of(e)).collect();
    let nb = band.iter().copied().max().unwrap_or(0) + 1;
    // Band 0's cells are small enough that any two points in one are neighbours (diagonal
    // below the radius); the other bands' cells are as large as their largest radius.
    let cell0 = min / 3f32.sqrt() * 0.999;
    let mut bands: Vec<Band> = (0..nb)
        .map(|k| Band {
            cell: if k == 0 {
                cell0
            } else {
                min * (1u32 << k) as f32
            },
            max_range: f32::INFINITY,
            order: Vec::new(),
            cells: CellMap::default(),
        })
        .collect();
    for (i, &k) in band.iter().enumerate() {
        bands[k].order.push(i as u32);
    }
    if radius.per_m > 0.0 {
        for (k, b) in bands.iter_mut().enumerate() {
            b.max_range = min * (1u32 << k) as f32 / radius.per_m;
        }
    }
    for b in &mut bands {
        let keys: Vec<u64> = b
            .order
            .iter()
            .map(|&i| pack(b.key(&points[i as usize])))
            .collect();
        let mut idx: Vec<usize> = (0..b.order.len()).collect();
        idx.sort_unstable_by_key(|&t| keys[t]);
        let order: Vec<u32> = idx.iter().map(|&t| b.order[t]).collect();
        let mut start = 0;
        while start < idx.len() {
            let k = keys[idx[start]];
            let mut end = start + 1;
            while end < idx.len() && keys[idx[end]] == k {
                end += 1;
            }
            b.cells.insert(k, (start as u32, end as u32));
            start = end;
        }
        b.order = order;
    }
    let mut parent: Vec<u32> = (0..n as u32).collect();
    // Band 0, cell by cell: a cell's points are one component; two cells join when any of
    // their pairs is within the radius (one is enough, so the search stops there). Dense
    // surfaces near the sensor cost a few tests per cell instead of hundreds per point.
    let b0 = &bands[0];
    let reach0 = (min / cell0).ceil() as i32;
    let mut occupied: Vec<([i32; 3], u32, u32)> = b0
        .cells
        .values()
        .map(|&(a, z)| (b0.key(&points[b0.order[a as usize] as usize]), a, z))
        .collect();
    occupied.sort_unstable_by_key(|c| (c.1, c.2));
    for &(_, a, z) in &occupied {
        let first = b0.order[a as usize];
        for &j in &b0.order[a as usize + 1..z as usize] {
            let (ra, rb) = (find(&mut parent, first), find(&mut parent, j));
            if ra != rb {
                parent[ra.max(rb) as usize] = ra.min(rb);
            }
        }
    }
    let min2 = min * min;
    // Joins the components of two band-0 cells when any of their pairs is within the radius.
    let join = |mine: &[u32], theirs: &[u32], parent: &mut [u32]| {
        if find(parent, mine[0]) == find(parent, theirs[0]) {
            return;
        }
        for &i in mine {
            let p = &points[i as usize];
            for &j in theirs {
                let q = &points[j as usize];
                let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                if d2 <= min2 {
                    let (ra, rb) = (find(parent, i), find(parent, j));
                    parent[ra.max(rb) as usize] = ra.min(rb);
                    return;
                }
            }
        }
    };
    // The neighbour offsets, each unordered pair of cells once. The components come out the
    // same in any order of the pairs.
    let offsets: Vec<[i32; 3]> = (-reach0..=reach0)
        .flat_map(|dx| {
            (-reach0..=reach0).flat_map(move |dy| (-reach0..=reach0).map(move |dz| [dx, dy, dz]))
        })
        .filter(|d| (d[0], d[1], d[2]) > (0, 0, 0))
        .collect();
    // Most neighbour cells are empty, and a hash lookup costs more than the tests it saves:
    // over the band's bounding box a dense table answers instead, when it is not too large.
    // The table has `reach0` empty cells around that box, so that every neighbour of an
    // occupied cell is a fixed step away in it, with no test of the bounds.
    let (mut lo, mut hi) = ([i32::MAX; 3], [i32::MIN; 3]);
    for (k, _, _) in &occupied {
        for a in 0..3 {
            lo[a] = lo[a].min(k[a]);
            hi[a] = hi[a].max(k[a]);
        }
    }
    let pad = reach0 as i64;
    let dims = [0, 1, 2].map(|a| (hi[a] as i64 - lo[a] as i64 + 1 + 2 * pad).max(0) as usize);
    let at = |k: &[i32; 3]| {
        let [x, y, z] = [0, 1, 2].map(|a| (k[a] as i64 - lo[a] as i64 + pad) as usize);
        (x * dims[1] + y) * dims[2] + z
    };
    // (Checked: sweeps with garbage coordinates span more cells than a usize counts.)
    let cells = dims.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    if !occupied.is_empty() && cells.is_some_and(|n| n <= 1 << 18) {
        let mut t = vec![u32::MAX; dims[0] * dims[1] * dims[2]];
        for (o, (k, _, _)) in occupied.iter().enumerate() {
            t[at(k)] = o as u32;
        }
        let steps: Vec<isize> = offsets
            .iter()
            .map(|d| {
                (d[0] as isize * dims[1] as isize + d[1] as isize) * dims[2] as isize
                    + d[2] as isize
            })
            .collect();
        for (k, a, z) in &occupied {
            let mine = &b0.order[*a as usize..*z as usize];
            let base = at(k) as isize;
            for &step in &steps {
                let o = t[(base + step) as usize];
                if o != u32::MAX {
                    let (_, c, d) = occupied[o as usize];
                    join(mine, &b0.order[c as usize..d as usize], &mut parent);
                }
            }
        }
    } else {
        for (k, a, z) in &occupied {
            let mine = &b0.order[*a as usize..*z as usize];
            for d in &offsets {
                if let Some(&(c, e)) = b0.cells.get(&pack([k[0] + d[0], k[1] + d[1], k[2] + d[2]]))
                {
                    join(mine, &b0.order[c as usize..e as usize], &mut parent);
                }
            }
        }
    }
    // The other bands point by point. A pair is tested by the point with the larger (band,
    // radius, index), in its own band's grid and in those of the bands below.
    let rank = |i: usize| (band[i], eps[i], i);
    for (i, p) in points.iter().enumerate() {
        if band[i] == 0 {
            continue;
        }
        let e = eps[i];
        for (kb, b) in bands.iter().enumerate().take(band[i] + 1) {
            // A band below is reachable only from near its upper edge.
            if kb < band[i] && range[i] - e > b.max_range {
                continue;
            }
            let k = b.key(p);
            let reach = (e / b.cell).ceil().max(1.0) as i32;
            for dx in -reach..=reach {
                for dy in -reach..=reach {
                    for dz in -reach..=reach {
                        let Some(&(a, z)) = b.cells.get(&pack([k[0] + dx, k[1] + dy, k[2] + dz]))
                        else {
                            continue;
                        };
                        for &j in &b.order[a as usize..z as usize] {
                            let j = j as usize;
                            if j == i
                                || rank(j).partial_cmp(&rank(i)) != Some(std::cmp::Ordering::Less)
                            {
                                continue;
                            }
                            let q = &points[j];
                            let d2 = (p[0] - q[0]).powi(2)
                                + (p[1] - q[1]).powi(2)
                                + (p[2] - q[2]).powi(2);
                            if d2 <= e * e {
                                let (ra, rb) =
                                    (find(&mut parent, i as u32), find(&mut parent, j as u32));
                                if ra != rb {
                                    parent[ra.max(rb) as usize] = ra.min(rb);
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    let mut label = vec![u32::MAX; n];
    let mut next = 0u32;
    let mut out = vec![0u32; n];
    for (i, o) in out.iter_mut().enumerate() {
        let r = find(&mut parent, i as u32) as usize;
        if label[r] == u32::MAX {
            label[r] = next;
            next += 1;
        }
        *o = label[r];
    }
    (out, next as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every pair tested, with the same rule.
    fn brute_force(pts: &[[f32; 3]], r: &Radius) -> (Vec<u32>, usize) {
        let n = pts.len();
        let range = |p: &[f32; 3]| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        let mut parent: Vec<u32> = (0..n as u32).collect();
        for i in 0..n {
            for j in i + 1..n {
                let e = r.at(range(&pts[i])).max(r.at(range(&pts[j])));
                let (p, q) = (&pts[i], &pts[j]);
                let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                if d2 <= e * e {
                    let (a, b) = (find(&mut parent, i as u32), find(&mut parent, j as u32));
                    if a != b {
                        parent[a.max(b) as usize] = a.min(b);
                    }
                }
            }
        }
        let mut label = vec![u32::MAX; n];
        let mut next = 0;
        let out = (0..n)
            .map(|i| {
                let r = find(&mut parent, i as u32) as usize;
                if label[r] == u32::MAX {
                    label[r] = next;
                    next += 1;
                }
                label[r]
            })
            .collect();
        (out, next as usize)
    }

    #[test]
    fn the_banded_grid_finds_every_pair_a_full_search_finds() {
        // A deterministic scatter from 2 m to 100 m, dense enough to chain across bands.
        let mut x = 99u64;
        let mut next = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 33) as f32 / (1u64 << 31) as f32
        };
        let mut pts: Vec<[f32; 3]> = (0..1500)
            .map(|_| {
                let r = 2.0 + 98.0 * next();
                [r, (next() - 0.5) * 0.2 * r, (next() - 0.5) * 3.0]
            })
            .collect();
        // And dense surfaces near the sensor, with gaps about the radius wide.
        for _ in 0..1500 {
            let (y, z) = (next() * 4.0, next() * 1.5);
            if (y % 1.0) < 0.7 {
                pts.push([8.0 + 0.02 * next(), y, z]);
            }
        }
        for per_m in [0.0, 0.015, 0.05] {
            let r = Radius {
                min: 0.3,
                per_m,
                max: 2.0,
            };
            assert_eq!(euclidean(&pts, &r), brute_force(&pts, &r), "per_m {per_m}");
        }
    }

    #[test]
    fn near_blobs_split_and_far_rings_join() {
        let r = Radius {
            min: 0.3,
            per_m: 0.02,
            max: 2.0,
        };
        // Near (10 m): two blobs 0.5 m apart stay apart (radius 0.3 m).
        let mut pts = Vec::new();
        for i in 0..5 {
            pts.push([10.0, i as f32 * 0.1, 0.0]);
            pts.push([10.0, 0.9 + i as f32 * 0.1, 0.0]);
        }
        // Far (50 m): rings 0.8 m apart join (radius 1 m).
        for ring in 0..3 {
            for i in 0..5 {
                pts.push([50.0, 10.0 + i as f32 * 0.1, ring as f32 * 0.8]);
            }
        }
        let (c, n) = euclidean(&pts, &r);
        assert_eq!(n, 3);
        assert_eq!((c.clone(), n), brute_force(&pts, &r));
        assert_ne!(c[0], c[1]);
        assert!(c[10..].iter().all(|&x| x == c[10]));
    }
}
