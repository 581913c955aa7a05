//! Denoising of a box's frustum points: which of the points behind a 2D box are the object.

use crate::config::{DenoiseConfig, DenoiseMethod};
use crate::detect::candidates::Reject;
use crate::fusion::boxfit::{convex_hull, min_area_rect, Box3d, SizePrior, PRIOR_SLACK};
use crate::fusion::cluster::{euclidean, Radius};

use crate::fusion::ground::SplitMix64;

impl SplitMix64 {
    /// Uniform in [0, 1).
    fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn d2(a: &[f32; 3], b: &[f64; 3]) -> f64 {
    let dx = a[0] as f64 - b[0];
    let dy = a[1] as f64 - b[1];
    let dz = a[2] as f64 - b[2];
    dx * dx + dy * dy + dz * dz
}

/// k-means on 3D points with k-means++ seeding from a fixed seed. Returns each point's cluster.
pub fn kmeans(points: &[[f32; 3]], k: usize, seed: u64, max_iterations: usize) -> Vec<usize> {
    let n = points.len();
    if n == 0 {
        return Vec::new();
    }
    let k = k.min(n).max(1);
    let mut rng = SplitMix64(seed);
    let to64 = |p: &[f32; 3]| [p[0] as f64, p[1] as f64, p[2] as f64];
    let mut centres: Vec<[f64; 3]> = vec![to64(&points[(rng.next_u64() % n as u64) as usize])];
    let mut dist: Vec<f64> = points.iter().map(|p| d2(p, &centres[0])).collect();
    while centres.len() < k {
        let total: f64 = dist.iter().sum();
        let next = if total <= 0.0 {
            (rng.next_u64() % n as u64) as usize
        } else {
            let mut target = rng.next_f64() * total;
            let mut idx = n - 1;
            for (i, d) in dist.iter().enumerate() {
                if target < *d {
                    idx = i;
                    break;
                }
                target -= d;
            }
            idx
        };
        let c = to64(&points[next]);
        for (d, p) in dist.iter_mut().zip(points) {
            *d = d.min(d2(p, &c));
        }
        centres.push(c);
    }
    let mut assign = vec![usize::MAX; n];
    for _ in 0..max_iterations {
        let mut changed = false;
        for (a, p) in assign.iter_mut().zip(points) {
            let best = (0..k)
                .min_by(|&i, &j| d2(p, &centres[i]).total_cmp(&d2(p, &centres[j])))
                .unwrap_or(0);
            if *a != best {
                *a = best;
                changed = true;
            }
        }
        if !changed {
            break;
        }
        let mut sums = vec![[0f64; 4]; k];
        for (a, p) in assign.iter().zip(points) {
            let s = &mut sums[*a];
            s[0] += p[0] as f64;
            s[1] += p[1] as f64;
            s[2] += p[2] as f64;
            s[3] += 1.0;
        }
        for (c, s) in centres.iter_mut().zip(&sums) {
            if s[3] > 0.0 {
                *c = [s[0] / s[3], s[1] / s[3], s[2] / s[3]];
            }
        }
    }
    assign
}

/// Indices (into `points`) of the frustum points kept as the object, for the methods that
/// look at one frustum alone (`none`, `kmeans`); the others need the scene (see
/// [`crate::fusion`]) and keep every point here.
pub fn denoise(points: &[[f32; 3]], cfg: &DenoiseConfig) -> Vec<usize> {
    match cfg.method {
        DenoiseMethod::None
        | DenoiseMethod::Ground
        | DenoiseMethod::Cluster
        | DenoiseMethod::Geometric => (0..points.len()).collect(),
        DenoiseMethod::Kmeans => {
            let assign = kmeans(points, cfg.k, cfg.seed, cfg.max_iterations);
            let k = cfg.k.min(points.len()).max(1);
            let mut counts = vec![0usize; k];
            for a in &assign {
                counts[*a] += 1;
            }
            // Most populated cluster; ties go to the lower cluster index, which is deterministic.
            let best = (0..k)
                .max_by(|&a, &b| counts[a].cmp(&counts[b]).then(b.cmp(&a)))
                .unwrap_or(0);
            assign
                .iter()
                .enumerate()
                .filter(|(_, a)| **a == best)
                .map(|(i, _)| i)
                .collect()
        }
    }
}

/// What a group of points (a cluster, or an object already labelled) looks like from the
/// camera of a 2D box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Explanation {
    /// Points inside the box.
    pub inside: usize,
    /// All points of the group (inside the box, in the margin, or for a labelled object
    /// anywhere).
    pub total: usize,
    /// Pixel extents of the points inside the box.
    pub u: [f32; 2],
    pub v: [f32; 2],
    /// Sum of the camera depths of the points inside the box.
    pub depth_sum: f32,
}

impl Explanation {
    pub fn empty() -> Self {
        Explanation {
            inside: 0,
            total: 0,
            u: [f32::INFINITY, f32::NEG_INFINITY],
            v: [f32::INFINITY, f32::NEG_INFINITY],
            depth_sum: 0.0,
        }
    }

    pub fn add(&mut self, in_box: bool, uv: [f32; 2], depth: f32) {
        self.total += 1;
        if in_box {
            self.inside += 1;
            self.u = [self.u[0].min(uv[0]), self.u[1].max(uv[0])];
            self.v = [self.v[0].min(uv[1]), self.v[1].max(uv[1])];
            self.depth_sum += depth;
        }
    }

    pub fn depth(&self) -> f32 {
        self.depth_sum / self.inside.max(1) as f32
    }

    /// How well the group explains the box: its projection covers the box (width × height
    /// of the pixel extent of its points inside, relative to the box), few of its points fall
    /// outside the box (the background runs on past the box, the object does not), and it is
    /// not much farther than `expected_depth`, the depth at which the class's typical height
    /// fills the box (occlusion and truncation only shrink a box, so an object may be nearer
    /// than that, but hardly much farther).
    pub fn score(&self, bbox: &[f32; 4], expected_depth: Option<f32>) -> f32 {
        if self.inside == 0 {
            return 0.0;
        }
        let (bw, bh) = ((bbox[2] - bbox[0]).max(1.0), (bbox[3] - bbox[1]).max(1.0));
        let cover =
            ((self.u[1] - self.u[0]) / bw).min(1.0) * ((self.v[1] - self.v[0]) / bh).min(1.0);
        let frac = self.inside as f32 / self.total.max(1) as f32;
        cover * frac * self.plausible(expected_depth)
    }

    /// 1 up to 1.4 × `expected_depth`, falling to 0 at twice it.
    pub fn plausible(&self, expected_depth: Option<f32>) -> f32 {
        expected_depth.map_or(1.0, |e| ((2.0 - self.depth() / e) / 0.6).clamp(0.0, 1.0))
    }
}

/// The cluster that best explains a 2D box ([`Explanation::score`]), among the clusters of
/// the context points (the points in the box and in a margin around it) as the camera sees
/// them, but those `oversize` marks. Of two clusters that explain it equally, the nearer
/// wins: the object is in front of what it hides. Returns the cluster and its score; `None`
/// when no cluster has `min_points` inside the box and a positive score.
pub fn best_cluster(
    groups: &[Explanation],
    oversize: &[bool],
    bbox: &[f32; 4],
    min_points: usize,
    expected_depth: Option<f32>,
) -> Option<(u32, f32)> {
    let mut best: Option<(f32, f32, u32)> = None;
    for (c, g) in groups.iter().enumerate() {
        if g.inside < min_points.max(1) || oversize.get(c).copied().unwrap_or(false) {
            continue;
        }
        let score = g.score(bbox, expected_depth);
        let d = g.depth();
        let better = match best {
            None => true,
            Some((s, r, _)) => score > s * 1.0001 || (score >= s * 0.9999 && d < r),
        };
        if better && score > 0.0 {
            best = Some((score, d, c as u32));
        }
    }
    best.map(|b| (b.2, b.0))
}

/// A box's context points: everything whose pixel is in the 2D box or the margin around it.
pub struct ContextPoints<'a> {
    pub xyz: &'a [[f32; 3]],
    pub uv: &'a [[f32; 2]],
    pub in_box: &'a [bool],
    /// Height above the local ground (`f32::INFINITY` without a ground model).
    pub height: &'a [f32],
    /// Depth in the camera, m.
    pub depth: &'a [f32],
    /// Where the class's typical height would fill the box: `f_y · height / box height`.
    pub expected_depth: Option<f32>,
}

/// An object already labelled (by a box in front) that shows in this box.
pub struct Seed {
    /// The caller's name for the object.
    pub object: usize,
    /// How it explains this box (its total = all its points).
    pub explanation: Explanation,
    /// All its points.
    pub points: Vec<[f32; 3]>,
}

/// What [`object_points`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct Found {
    /// Context points (indices, all inside the 2D box) of the object.
    pub points: Vec<usize>,
    /// When the box is a second detection of a labelled object: that object
    /// ([`Seed::object`]). `points` are then what the box adds to it.
    pub extends: Option<usize>,
}

/// The object's points among a box's context points, for `cluster` and `geometric`:
///
/// 1. the points at least `ground_threshold` above the local ground are clustered
///    ([`euclidean`], range-adaptive radius);
/// 2. the cluster that best explains the box is the object ([`best_cluster`]), unless an
///    object already labelled (`seeds`) explains it at least as well: then the box is a
///    second detection of that one, which grows instead;
/// 3. other clusters join the object, nearest first, while they are mostly inside the box,
///    within `merge_gap` of it, and the whole still fits the class size prior (grown by a
///    quarter): a LiDAR sees a car as bands of rings with gaps where glass and dark paint
///    return nothing, and a fixed radius that bridged those gaps would also bridge the car
///    to what stands behind it.
///
/// When nothing explains the box, the reason (the caller knows whether the box holds any
/// point, or any point still free).
pub fn object_points(
    ctx: &ContextPoints<'_>,
    bbox: &[f32; 4],
    prior: Option<SizePrior>,
    cfg: &DenoiseConfig,
    seeds: &[Seed],
) -> Result<Found, Reject> {
    let above: Vec<usize> = (0..ctx.xyz.len())
        .filter(|&i| ctx.height[i] >= cfg.ground_threshold)
        .collect();
    let mut pts: Vec<[f32; 3]> = above.iter().map(|&i| ctx.xyz[i]).collect();
    let uv: Vec<[f32; 2]> = above.iter().map(|&i| ctx.uv[i]).collect();
    let mut inb: Vec<bool> = above.iter().map(|&i| ctx.in_box[i]).collect();
    let depth: Vec<f32> = above.iter().map(|&i| ctx.depth[i]).collect();
    let radius = Radius {
        min: cfg.cluster_radius,
        per_m: cfg.cluster_radius_per_m,
        max: cfg.cluster_radius.max(2.0),
    };
    let (mut cl, mut nc) = euclidean(&pts, &radius);
    let mut groups = vec![Explanation::empty(); nc];
    for (i, &c) in cl.iter().enumerate() {
        groups[c as usize].add(inb[i], uv[i], depth[i]);
    }
    let oversize = oversize_clusters(&pts, &cl, &groups, cfg.min_points, prior);
    let best = best_cluster(&groups, &oversize, bbox, cfg.min_points, ctx.expected_depth);
    let best_seed = seeds
        .iter()
        .enumerate()
        .map(|(k, s)| (k, s.explanation.score(bbox, ctx.expected_depth)))
        .filter(|s| s.1 > 0.0)
        .max_by(|a, b| a.1.total_cmp(&b.1));
    let free_points = pts.len();
    let (best, seed) = match (best, best_seed) {
        (None, None) => {
            return Err(why_nothing(
                &groups,
                &oversize,
                &inb,
                cfg.min_points,
                ctx.expected_depth,
            ))
        }
        (Some((b, s)), Some((_, t))) if t < s => (b, None),
        (Some((b, _)), None) => (b, None),
        (_, Some((k, _))) => {
            // The seed becomes one more cluster, the object to grow; its points are
            // outside the box for the merge rules and never returned.
            pts.extend_from_slice(&seeds[k].points);
            inb.resize(pts.len(), false);
            cl.resize(pts.len(), nc as u32);
            nc += 1;
            (nc as u32 - 1, Some(seeds[k].object))
        }
    };
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); nc];
    for (j, &c) in cl.iter().enumerate() {
        members[c as usize].push(j);
    }
    let bounds: Vec<Aabb> = members.iter().map(|m| Aabb::of(&pts, m)).collect();
    let gap = cfg.merge_gap;
    // Candidates: mostly inside the box. `dist[c]` is the squared distance from cluster c to
    // the object so far (∞ beyond the gap), kept up to date as clusters join.
    let candidate: Vec<bool> = members
        .iter()
        .enumerate()
        .map(|(c, m)| {
            let inside = m.iter().filter(|&&j| inb[j]).count();
            c != best as usize
                && !m.is_empty()
                && inside as f32 >= cfg.merge_inside * m.len() as f32
        })
        .collect();
    // The best cluster may hold thousands of points: sorted by x, each candidate compares
    // with the slice of it that its x extent reaches.
    let mut by_x: Vec<usize> = members[best as usize].clone();
    by_x.sort_unstable_by(|&a, &b| pts[a][0].total_cmp(&pts[b][0]));
    let xs: Vec<f32> = by_x.iter().map(|&j| pts[j][0]).collect();
    let mut dist: Vec<f32> = (0..nc)
        .map(|c| {
            if !(candidate[c] && gap > 0.0) {
                return f32::INFINITY;
            }
            let b = &bounds[c];
            let from = xs.partition_point(|&x| x < b.lo[0] - gap);
            let to = xs.partition_point(|&x| x <= b.hi[0] + gap);
            gap2_between(
                &pts,
                &members[c],
                b,
                &by_x[from..to],
                &bounds[best as usize],
                gap,
            )
        })
        .collect();
    let mut object: Vec<usize> = members[best as usize].clone();
    let mut object_bounds = bounds[best as usize];
    // The object's ground-plane hull, kept up to date, so that the prior test of a candidate
    // looks at the hull and the candidate, not at every point again.
    let xy = |j: usize| [pts[j][0] as f64, pts[j][1] as f64];
    let mut hull: Vec<[f64; 2]> = convex_hull(&object.iter().map(|&j| xy(j)).collect::<Vec<_>>());
    let mut done = vec![false; nc];
    done[best as usize] = true;
    // The nearest candidate within the gap, until none is left.
    while let Some(c) = (0..nc)
        .filter(|&c| candidate[c] && !done[c] && dist[c].is_finite())
        .min_by(|&a, &b| dist[a].total_cmp(&dist[b]))
    {
        done[c] = true;
        let mut bounds_with = object_bounds;
        bounds_with.extend(&bounds[c]);
        let union: Vec<[f64; 2]> = hull
            .iter()
            .copied()
            .chain(members[c].iter().map(|&j| xy(j)))
            .collect();
        let union = convex_hull(&union);
        if let Some(p) = prior {
            let (_, l, w, _) = min_area_rect(&union);
            if l as f32 > PRIOR_SLACK * p.length || w as f32 > PRIOR_SLACK * p.width {
                continue;
            }
        }
        hull = union;
        object.extend_from_slice(&members[c]);
        object_bounds = bounds_with;
        for o in 0..nc {
            if candidate[o] && !done[o] {
                let d = gap2_between(&pts, &members[o], &bounds[o], &members[c], &bounds[c], gap);
                dist[o] = dist[o].min(d);
            }
        }
    }
    let mut points: Vec<usize> = object
        .into_iter()
        .filter(|&j| j < free_points && inb[j])
        .map(|j| above[j])
        .collect();
    points.sort_unstable();
    Ok(Found {
        points,
        extends: seed,
    })
}

/// No object of a class is twice the class's typical length or width: a cluster that is
/// (a hedge or a wall behind a far car) is background, or
/// the object joined to it, and not the object.
pub const OVERSIZE: f32 = 2.0;

/// Per cluster, whether its ground-plane footprint (minimum-area rectangle) exceeds
/// [`OVERSIZE`] × the class prior; only clusters with `min_points` inside the box are
/// measured, and nothing is without a prior.
fn oversize_clusters(
    pts: &[[f32; 3]],
    cl: &[u32],
    groups: &[Explanation],
    min_points: usize,
    prior: Option<SizePrior>,
) -> Vec<bool> {
    let mut out = vec![false; groups.len()];
    let Some(p) = prior else {
        return out;
    };
    let mut xy: Vec<Vec<[f64; 2]>> = vec![Vec::new(); groups.len()];
    for (j, &c) in cl.iter().enumerate() {
        if groups[c as usize].inside >= min_points.max(1) {
            xy[c as usize].push([pts[j][0] as f64, pts[j][1] as f64]);
        }
    }
    // No side of a rectangle fitted to the points is longer than the diagonal of their
    // axis-aligned box: a cluster whose diagonal is well below the limit needs no hull. (The
    // 1 % leaves room for the rounding of the rectangle's rotation and of the f32 casts,
    // some 1e-16 of the coordinates.)
    let limit = OVERSIZE * p.length.min(p.width);
    for (c, v) in xy.iter().enumerate() {
        if v.len() < 3 {
            continue;
        }
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        let mut finite = true;
        for q in v {
            finite &= q[0].is_finite() && q[1].is_finite();
            for a in 0..2 {
                lo[a] = lo[a].min(q[a]);
                hi[a] = hi[a].max(q[a]);
            }
        }
        if finite && ((hi[0] - lo[0]).hypot(hi[1] - lo[1]) as f32) < 0.99 * limit {
            continue;
        }
        let (_, l, w, _) = min_area_rect(&convex_hull(v));
        out[c] = l as f32 > OVERSIZE * p.length || w as f32 > OVERSIZE * p.width;
    }
    out
}

/// Why no cluster explains a box ([`best_cluster`] found none).
fn why_nothing(
    groups: &[Explanation],
    oversize: &[bool],
    in_box: &[bool],
    min_points: usize,
    expected_depth: Option<f32>,
) -> Reject {
    if !in_box.iter().any(|&b| b) {
        return Reject::OnlyGround;
    }
    let enough: Vec<(usize, &Explanation)> = groups
        .iter()
        .enumerate()
        .filter(|(_, g)| g.inside >= min_points.max(1))
        .collect();
    if enough.is_empty() {
        Reject::TooFewPoints
    } else if enough.iter().all(|(c, _)| oversize[*c]) {
        Reject::TooLarge
    } else if enough
        .iter()
        .all(|(c, g)| oversize[*c] || g.plausible(expected_depth) == 0.0)
    {
        Reject::TooFar
    } else {
        Reject::NoCluster
    }
}

/// An axis-aligned bounding box.
#[derive(Debug, Clone, Copy)]
struct Aabb {
    lo: [f32; 3],
    hi: [f32; 3],
}

impl Aabb {
    fn of(pts: &[[f32; 3]], members: &[usize]) -> Aabb {
        let mut b = Aabb {
            lo: [f32::INFINITY; 3],
            hi: [f32::NEG_INFINITY; 3],
        };
        for &j in members {
            b.extend(&Aabb {
                lo: pts[j],
                hi: pts[j],
            });
        }
        b
    }
    fn extend(&mut self, o: &Aabb) {
        for a in 0..3 {
            self.lo[a] = self.lo[a].min(o.lo[a]);
            self.hi[a] = self.hi[a].max(o.hi[a]);
        }
    }
    /// Whether two boxes come within `gap` of each other on every axis.
    fn near_box(&self, o: &Aabb, gap: f32) -> bool {
        (0..3).all(|a| o.lo[a] <= self.hi[a] + gap && o.hi[a] >= self.lo[a] - gap)
    }
    /// Whether `p` is within `gap` of the box on every axis.
    fn near(&self, p: &[f32; 3], gap: f32) -> bool {
        (0..3).all(|a| p[a] >= self.lo[a] - gap && p[a] <= self.hi[a] + gap)
    }
}

/// The smallest squared distance between two clusters, or ∞ when it exceeds `gap` (then only
/// the points of each within `gap` of the other's bounding box are compared, often none).
fn gap2_between(pts: &[[f32; 3]], a: &[usize], ba: &Aabb, b: &[usize], bb: &Aabb, gap: f32) -> f32 {
    if !ba.near_box(bb, gap) {
        return f32::INFINITY;
    }
    let na: Vec<&[f32; 3]> = a
        .iter()
        .map(|&j| &pts[j])
        .filter(|p| bb.near(p, gap))
        .collect();
    if na.is_empty() {
        return f32::INFINITY;
    }
    // b's points near a, by coordinate and in whole runs of `LANES` (the rest +∞, never
    // nearer), so that the inner loop is one vector of distances and a vector minimum.
    const LANES: usize = 8;
    let mut q: [Vec<f32>; 3] = Default::default();
    for p in b.iter().map(|&j| &pts[j]).filter(|p| ba.near(p, gap)) {
        for (v, &c) in q.iter_mut().zip(p) {
            v.push(c);
        }
    }
    let padded = q[0].len().div_ceil(LANES) * LANES;
    for v in &mut q {
        v.resize(padded, f32::INFINITY);
    }
    // The nearest pair, NaN never taken: the minimum is the same in any order.
    let mut lane = [f32::INFINITY; LANES];
    for p in &na {
        let runs = q[0]
            .chunks_exact(LANES)
            .zip(q[1].chunks_exact(LANES))
            .zip(q[2].chunks_exact(LANES));
        for ((x, y), z) in runs {
            for k in 0..LANES {
                let d2 = (p[0] - x[k]).powi(2) + (p[1] - y[k]).powi(2) + (p[2] - z[k]).powi(2);
                lane[k] = if d2 < lane[k] { d2 } else { lane[k] };
            }
        }
    }
    let best = lane
        .iter()
        .fold(f32::INFINITY, |m, &d| if d < m { d } else { m });
    if best <= gap * gap {
        best
    } else {
        f32::INFINITY
    }
}

/// Inside the box: in its footprint and within its height.
pub fn in_box(b: &Box3d, p: &[f32; 3]) -> bool {
    in_footprint(b, p) && (p[2] - b.center[2]).abs() <= b.height / 2.0
}

/// Whether a point lies in a box's ground-plane footprint.
pub fn in_footprint(b: &Box3d, p: &[f32; 3]) -> bool {
    let (s, c) = b.yaw.sin_cos();
    let (dx, dy) = (p[0] - b.center[0], p[1] - b.center[1]);
    (dx * c + dy * s).abs() <= b.length / 2.0 && (-dx * s + dy * c).abs() <= b.width / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera at the LiDAR origin looking along +x (pixel u = 500 − 500 y/x, v = 300 −
    /// 500 z/x): enough to place points in a 2D box.
    fn pixel(p: &[f32; 3]) -> [f32; 2] {
        [500.0 - 500.0 * p[1] / p[0], 300.0 - 500.0 * p[2] / p[0]]
    }

    /// [`object_points`] for `pts` seen through [`pixel`], the ground at `ground_z`, and a
    /// car's height filling a 40 px box at about 20 m.
    fn explain(
        pts: &[[f32; 3]],
        bbox: &[f32; 4],
        ground_z: f32,
        prior: Option<SizePrior>,
    ) -> Result<Found, Reject> {
        let uv: Vec<[f32; 2]> = pts.iter().map(pixel).collect();
        let in_box: Vec<bool> = uv
            .iter()
            .map(|p| p[0] >= bbox[0] && p[0] <= bbox[2] && p[1] >= bbox[1] && p[1] <= bbox[3])
            .collect();
        let height: Vec<f32> = pts.iter().map(|p| p[2] - ground_z).collect();
        let depth: Vec<f32> = pts.iter().map(|p| p[0]).collect();
        let ctx = ContextPoints {
            xyz: pts,
            uv: &uv,
            in_box: &in_box,
            height: &height,
            depth: &depth,
            expected_depth: Some(500.0 * 1.63 / 40.0),
        };
        object_points(&ctx, bbox, prior, &DenoiseConfig::default(), &[])
    }

    fn car_prior() -> Option<SizePrior> {
        crate::fusion::boxfit::size_prior("car", crate::config::SizePriors::Kitti)
    }

    #[test]
    fn the_object_is_the_cluster_that_explains_the_box_with_its_fragments() {
        let mut pts: Vec<[f32; 3]> = Vec::new();
        // A car's rear at 20 m, 1.6 m wide, in two bands of rings 0.5 m apart in height
        // (a rear window returns nothing): two clusters at the clustering radius.
        for i in 0..=16 {
            let y = -0.8 + i as f32 * 0.1;
            for z in [-1.2, -1.1, -1.0] {
                pts.push([20.0, y, z]);
            }
            pts.push([20.3, y, -0.5]);
        }
        let car = pts.len();
        // A wall 3 m behind, far wider than the box.
        for i in 0..=80 {
            for z in [-1.0, -0.5, 0.0, 0.5] {
                pts.push([23.0, -4.0 + i as f32 * 0.1, z]);
            }
        }
        let bbox = [480.0, 295.0, 520.0, 335.0];
        let uv: Vec<[f32; 2]> = pts.iter().map(pixel).collect();
        let in_box: Vec<bool> = uv
            .iter()
            .map(|p| p[0] >= bbox[0] && p[0] <= bbox[2] && p[1] >= bbox[1] && p[1] <= bbox[3])
            .collect();
        let height: Vec<f32> = pts.iter().map(|p| p[2] + 1.7).collect();
        let depth: Vec<f32> = pts.iter().map(|p| p[0]).collect();
        let ctx = ContextPoints {
            xyz: &pts,
            uv: &uv,
            in_box: &in_box,
            height: &height,
            depth: &depth,
            expected_depth: Some(500.0 * 1.63 / 40.0),
        };
        let cfg = DenoiseConfig::default();
        let prior = crate::fusion::boxfit::size_prior("car", crate::config::SizePriors::Kitti);
        let found = object_points(&ctx, &bbox, prior, &cfg, &[]).expect("an object");
        let want: Vec<usize> = (0..car).filter(|&i| in_box[i]).collect();
        assert_eq!(found.points, want);
        assert_eq!(found.extends, None);
        // Without merging, only one band.
        let no_merge = DenoiseConfig {
            merge_gap: 0.0,
            ..cfg.clone()
        };
        let found = object_points(&ctx, &bbox, prior, &no_merge, &[]).expect("an object");
        assert!(found.points.len() < want.len() && found.points.iter().all(|&i| i < car));
        // An object already labelled that explains the box better takes it: this box only
        // adds to it.
        let seed = Seed {
            object: 7,
            explanation: Explanation {
                inside: 100,
                total: 100,
                u: [bbox[0], bbox[2]],
                v: [bbox[1], bbox[3]],
                depth_sum: 100.0 * 20.0,
            },
            points: vec![[20.0, 0.0, -1.3]],
        };
        let found = object_points(&ctx, &bbox, prior, &cfg, &[seed]).expect("an object");
        assert_eq!(found.extends, Some(7));
    }

    #[test]
    fn a_box_nothing_explains_says_why() {
        let bbox = [480.0, 295.0, 520.0, 335.0];
        let prior = car_prior();
        let why = |pts: &[[f32; 3]], ground_z: f32| {
            assert!(
                pts.iter().map(pixel).all(|p| p[0] >= bbox[0]
                    && p[0] <= bbox[2]
                    && p[1] >= bbox[1]
                    && p[1] <= bbox[3]),
                "the test's points are in the box"
            );
            explain(pts, &bbox, ground_z, prior).err()
        };
        // n points 0.2 m apart across, 0.1 m apart up, from height z.
        let patch = |x: f32, z: f32, n: usize| -> Vec<[f32; 3]> {
            (0..n)
                .map(|i| [x, -0.4 + 0.2 * (i % 5) as f32, z + 0.1 * (i / 5) as f32])
                .collect()
        };
        // Points on the ground only (the ground at their highest).
        assert_eq!(why(&patch(20.0, -1.2, 20), -0.9), Some(Reject::OnlyGround));
        // Two points above the ground: fewer than min_points (3).
        assert_eq!(why(&patch(20.0, -0.8, 2), -1.7), Some(Reject::TooFewPoints));
        // A wall at 45 m, more than twice as far as a car that fills the box.
        assert_eq!(why(&patch(45.0, -0.8, 20), -1.7), Some(Reject::TooFar));
        // The same points at 20 m are the object.
        assert_eq!(why(&patch(20.0, -0.8, 20), -1.7), None);
        // A hedge straight ahead, 20-30 m: 10 m deep, over twice a car's length.
        let hedge: Vec<[f32; 3]> = (0..=40)
            .flat_map(|i| [-0.8, -0.6].map(|z| [20.0 + 0.25 * i as f32, 0.0, z]))
            .collect();
        assert_eq!(why(&hedge, -1.7), Some(Reject::TooLarge));
    }

    #[test]
    fn a_cluster_larger_than_the_class_is_not_the_object() {
        // A car's rear at 20 m (a few rings) in front of a hedge 22-32 m deep that covers
        // more of the box: the hedge explains the box better, but no car is 10 m long.
        let bbox = [480.0, 295.0, 520.0, 335.0];
        let car: Vec<[f32; 3]> = (0..10)
            .map(|i| {
                [
                    20.0,
                    -0.4 + 0.2 * (i % 5) as f32,
                    -0.8 + 0.1 * (i / 5) as f32,
                ]
            })
            .collect();
        let hedge: Vec<[f32; 3]> = (0..=40)
            .flat_map(|i| {
                [-1.2, -1.0, -0.8, -0.6, -0.4, -0.2, 0.0, 0.2]
                    .map(|z| [22.0 + 0.25 * i as f32, -0.5 + 0.025 * i as f32, z])
            })
            .collect();
        let pts: Vec<[f32; 3]> = car.iter().chain(&hedge).copied().collect();
        let found =
            explain(&pts, &bbox, -1.7, car_prior()).expect("the car's rear explains the box");
        assert_eq!(found.points, (0..car.len()).collect::<Vec<_>>());
        // Without a prior nothing is too large: the hedge, which covers more, wins.
        let found = explain(&pts, &bbox, -1.7, None).unwrap();
        assert!(found.points.iter().all(|&i| i >= car.len()), "{found:?}");
    }

    #[test]
    fn a_cluster_is_oversize_exactly_when_its_rectangle_is() {
        // Clusters of 3 to 60 points from 0.2 m to 12 m across, some long and thin, tried
        // against a pedestrian's and a car's prior: the shortcut for small clusters must
        // agree with the rectangle every time.
        let mut rng = SplitMix64(3u64);
        let mut next = || rng.next_f64() as f32;
        let mut pts: Vec<[f32; 3]> = Vec::new();
        let mut cl: Vec<u32> = Vec::new();
        for c in 0..300u32 {
            let (n, span, thin) = (3 + (c as usize * 7) % 58, 0.2 + 12.0 * next(), next());
            let (yaw, at) = (next() * 6.3, [next() * 40.0, next() * 40.0]);
            for _ in 0..n {
                let (u, v) = ((next() - 0.5) * span, (next() - 0.5) * span * thin);
                let (s, co) = yaw.sin_cos();
                pts.push([at[0] + u * co - v * s, at[1] + u * s + v * co, next()]);
                cl.push(c);
            }
        }
        let mut groups = vec![Explanation::empty(); 300];
        for &c in &cl {
            groups[c as usize].inside += 1;
        }
        let pedestrian = SizePrior {
            length: 0.8,
            width: 0.6,
            height: 1.76,
            compact: true,
        };
        let (mut skipped, mut oversize) = (0, 0);
        for prior in [pedestrian, car_prior().unwrap()] {
            let got = oversize_clusters(&pts, &cl, &groups, 3, Some(prior));
            for (c, &got) in got.iter().enumerate() {
                let xy: Vec<[f64; 2]> = (0..pts.len())
                    .filter(|&j| cl[j] == c as u32)
                    .map(|j| [pts[j][0] as f64, pts[j][1] as f64])
                    .collect();
                let (_, l, w, _) = min_area_rect(&convex_hull(&xy));
                let want = l as f32 > OVERSIZE * prior.length || w as f32 > OVERSIZE * prior.width;
                assert_eq!(got, want, "cluster {c}");
                oversize += want as usize;
                let (lo, hi) = xy
                    .iter()
                    .fold(([f64::MAX; 2], [f64::MIN; 2]), |(lo, hi), q| {
                        (
                            [lo[0].min(q[0]), lo[1].min(q[1])],
                            [hi[0].max(q[0]), hi[1].max(q[1])],
                        )
                    });
                skipped += (((hi[0] - lo[0]).hypot(hi[1] - lo[1]) as f32)
                    < 0.99 * OVERSIZE * prior.length.min(prior.width))
                    as usize;
            }
        }
        // The clusters lie on both sides of the shortcut's condition and of the answer, so a
        // wrong shortcut would show above.
        assert!(
            skipped > 30 && oversize > 30 && oversize < 570,
            "{skipped} {oversize}"
        );
    }

    #[test]
    fn the_gap_between_clusters_is_their_nearest_pair_within_the_gap() {
        // The all-pairs rule the loop before the vector form implemented: the nearest
        // pair's squared distance, when it is within the gap.
        let reference = |pts: &[[f32; 3]], a: &[usize], b: &[usize], gap: f32| {
            let mut best = f32::INFINITY;
            for &i in a {
                for &j in b {
                    let (p, q) = (pts[i], pts[j]);
                    let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                    if d2 < best {
                        best = d2;
                    }
                }
            }
            if best <= gap * gap {
                best
            } else {
                f32::INFINITY
            }
        };
        let mut rng = SplitMix64(7u64);
        let mut next = || rng.next_f64() as f32;
        let mut pts: Vec<[f32; 3]> = Vec::new();
        for trial in 0..200 {
            let (na, nb) = (1 + trial % 13, 1 + (trial * 7) % 29);
            let shift = next() * 4.0;
            pts.clear();
            pts.extend((0..na).map(|_| [next(), next(), next()]));
            pts.extend((0..nb).map(|_| [next() + shift, next(), next() * 2.0]));
            if trial % 5 == 1 {
                // A point without a place (NaN) is never the nearest.
                pts.push([f32::NAN, next(), next()]);
            }
            if trial == 0 {
                // A pair exactly 1.5 m apart, at a gap of 1.5: within it.
                pts = vec![[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]];
            }
            let n = pts.len();
            let (a, b): (Vec<usize>, Vec<usize>) = if trial == 0 {
                (vec![0], vec![1])
            } else {
                ((0..na).collect(), (na..n).collect())
            };
            let (ba, bb) = (Aabb::of(&pts, &a), Aabb::of(&pts, &b));
            for gap in [0.2f32, 0.7, 1.5, 3.0] {
                let got = gap2_between(&pts, &a, &ba, &b, &bb, gap);
                let want = reference(&pts, &a, &b, gap);
                assert_eq!(got.to_bits(), want.to_bits(), "trial {trial} gap {gap}");
            }
        }
        let one = [[0.0f32, 0.0, 0.0], [1.5, 0.0, 0.0]];
        let (ba, bb) = (Aabb::of(&one, &[0]), Aabb::of(&one, &[1]));
        assert_eq!(gap2_between(&one, &[0], &ba, &[1], &bb, 1.5), 2.25);
        assert_eq!(gap2_between(&one, &[0], &ba, &[1], &bb, 1.4), f32::INFINITY);
    }

    #[test]
    fn kmeans_separates_two_blobs_and_keeps_the_larger() {
        let mut pts = Vec::new();
        for i in 0..30 {
            pts.push([10.0 + (i % 5) as f32 * 0.1, 2.0 + (i / 5) as f32 * 0.1, 0.0]);
        }
        for i in 0..12 {
            pts.push([25.0 + (i % 3) as f32 * 0.1, 2.0, (i / 3) as f32 * 0.1]);
        }
        let cfg = DenoiseConfig {
            method: DenoiseMethod::Kmeans,
            ..DenoiseConfig::default()
        };
        let kept = denoise(&pts, &cfg);
        assert_eq!(kept, (0..30).collect::<Vec<_>>());
        // Same seed, same answer.
        assert_eq!(kmeans(&pts, 2, 7, 100), kmeans(&pts, 2, 7, 100));
    }
}
