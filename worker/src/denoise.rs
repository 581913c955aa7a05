//! Denoising of a box's frustum points: which of the points behind a 2D box are the object.

use crate::config::{DenoiseConfig, DenoiseMethod};

/// SplitMix64: a tiny, well-known generator, enough for reproducible k-means++ seeding.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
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

/// Indices (into `points`) of the frustum points kept as the object.
pub fn denoise(points: &[[f32; 3]], cfg: &DenoiseConfig) -> Vec<usize> {
    match cfg.method {
        DenoiseMethod::None => (0..points.len()).collect(),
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kmeans_separates_two_blobs_and_keeps_the_larger() {
        let mut pts = Vec::new();
        for i in 0..30 {
            pts.push([10.0 + (i % 5) as f32 * 0.1, 2.0 + (i / 5) as f32 * 0.1, 0.0]);
        }
        for i in 0..12 {
            pts.push([25.0 + (i % 3) as f32 * 0.1, 2.0, (i / 3) as f32 * 0.1]);
        }
        let cfg = DenoiseConfig::default();
        let kept = denoise(&pts, &cfg);
        assert_eq!(kept, (0..30).collect::<Vec<_>>());
        // Same seed, same answer.
        assert_eq!(kmeans(&pts, 2, 7, 100), kmeans(&pts, 2, 7, 100));
    }
}
