//! Rectification of raw images before detection (a camera's `mode = "rectified"`), as
//! `cv::initUndistortRectifyMap` + `cv::remap` with bilinear interpolation, and the paper's
//! large-box filter for the black borders a rectified view has.
//!
//! The remap table is computed once per camera: for every pixel of the rectified image, the
//! raw-image position it samples. Rectified pixel (u, v) → ray `(P₃ₓ₃ · R)⁻¹ · (u, v, 1)` in
//! the raw optical frame → distortion → K → raw pixel.

use nalgebra::{Matrix3, Vector3};

use crate::calib::{CameraModel, Distortion};
use crate::input::image::RgbImage;

/// The remap table of one camera and the mask of the rectified pixels that have no source
/// (the black border).
#[derive(Debug, Clone)]
pub struct Rectifier {
    pub width: u32,
    pub height: u32,
    /// Raw-image position (x, y) of each rectified pixel, row-major; NaN where there is none.
    map: Vec<[f32; 2]>,
    /// Summed-area table of the border pixels, (width + 1) × (height + 1).
    border_sums: Vec<u32>,
    /// The table maps every pixel onto itself (no distortion, R = I, P = K): no remap needed.
    identity: bool,
}

impl Rectifier {
    /// The table for a raw camera model (K, D, R, P). `None` when the model cannot be
    /// inverted (a degenerate P · R), which `CameraModel::new` already refuses.
    pub fn new(raw: &CameraModel) -> Option<Rectifier> {
        let (w, h) = (raw.width, raw.height);
        let p = &raw.p;
        let p3 = Matrix3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
        let r = Matrix3::from_row_slice(&raw.r);
        let inv = (p3 * r).try_inverse()?;
        let k = &raw.k;
        let identity = raw.distortion == Distortion::None
            && raw.r == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
            && [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]] == *k;
        let mut map = Vec::with_capacity(w as usize * h as usize);
        for v in 0..h {
            for u in 0..w {
                let ray = inv * Vector3::new(u as f64, v as f64, 1.0);
                let src = if ray.z <= 0.0 {
                    None
                } else {
                    let (x, y) = (ray.x / ray.z, ray.y / ray.z);
                    if raw.distortion != Distortion::None && !raw.trusted(x, y) {
                        None
                    } else {
                        raw.distortion
                            .apply(x, y)
                            .map(|(xd, yd)| raw.pixel_of_normalised(xd, yd))
                    }
                };
                map.push(match src {
                    Some([x, y])
                        if x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64 =>
                    {
                        [x as f32, y as f32]
                    }
                    _ => [f32::NAN; 2],
                });
            }
        }
        let stride = w as usize + 1;
        let mut border_sums = vec![0u32; stride * (h as usize + 1)];
        for y in 0..h as usize {
            let mut row = 0u32;
            for x in 0..w as usize {
                row += map[y * w as usize + x][0].is_nan() as u32;
                border_sums[(y + 1) * stride + x + 1] = border_sums[y * stride + x + 1] + row;
            }
        }
        Some(Rectifier {
            width: w,
            height: h,
            map,
            border_sums,
            identity,
        })
    }

    /// The raw-image position a rectified pixel samples, interpolated bilinearly in the
    /// table between pixel centres; `None` on the border.
    pub fn raw_of(&self, u: f64, v: f64) -> Option<[f64; 2]> {
        let (w, h) = (self.width as usize, self.height as usize);
        if !(u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64) {
            return None;
        }
        let (x0, y0) = (u.floor() as usize, v.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (u - x0 as f64, v - y0 as f64);
        let at = |x: usize, y: usize| self.map[y * w + x];
        let mut out = [0.0; 2];
        for (c, o) in out.iter_mut().enumerate() {
            let a = at(x0, y0)[c] as f64;
            let b = at(x1, y0)[c] as f64;
            let cc = at(x0, y1)[c] as f64;
            let d = at(x1, y1)[c] as f64;
            *o = (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (cc * (1.0 - fx) + d * fx) * fy;
        }
        out.iter().all(|v| v.is_finite()).then_some(out)
    }

    /// The rectified image: every pixel sampled bilinearly from the raw one, black where
    /// it has no source.
    pub fn apply(&self, raw: &RgbImage) -> RgbImage {
        if self.identity {
            return raw.clone();
        }
        let (w, h) = (raw.width as usize, raw.height as usize);
        let src = &raw.data;
        let mut data = vec![0u8; w * h * 3];
        for (i, m) in self.map.iter().enumerate() {
            let [x, y] = *m;
            if x.is_nan() {
                continue;
            }
            let (x0, y0) = (x as usize, y as usize);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            let (a, b, c, d) = (
                (y0 * w + x0) * 3,
                (y0 * w + x1) * 3,
                (y1 * w + x0) * 3,
                (y1 * w + x1) * 3,
            );
            for ch in 0..3 {
                let top = src[a + ch] as f32 * (1.0 - fx) + src[b + ch] as f32 * fx;
                let bot = src[c + ch] as f32 * (1.0 - fx) + src[d + ch] as f32 * fx;
                data[i * 3 + ch] = (top * (1.0 - fy) + bot * fy).round() as u8;
            }
        }
        RgbImage {
            width: raw.width,
            height: raw.height,
            data,
        }
    }

    /// Share of a box's pixels on the black border.
    pub fn border_fraction(&self, bbox: &[f32; 4]) -> f32 {
        let (w, h) = (self.width as f32, self.height as f32);
        let x1 = bbox[0].clamp(0.0, w).floor() as usize;
        let y1 = bbox[1].clamp(0.0, h).floor() as usize;
        let x2 = bbox[2].clamp(0.0, w).ceil() as usize;
        let y2 = bbox[3].clamp(0.0, h).ceil() as usize;
        let area = (x2.saturating_sub(x1) * y2.saturating_sub(y1)) as f32;
        if area == 0.0 {
            return 0.0;
        }
        let s = self.width as usize + 1;
        let at = |x: usize, y: usize| self.border_sums[y * s + x] as i64;
        let n = at(x2, y2) - at(x1, y2) - at(x2, y1) + at(x1, y1);
        n as f32 / area
    }

    /// Rectified pixels with no source.
    pub fn border_pixels(&self) -> u64 {
        *self.border_sums.last().unwrap_or(&0) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pjlab() -> CameraModel {
        let k = [2109.75, 0.0, 949.828, 0.0, 2071.72, 576.237, 0.0, 0.0, 1.0];
        let d = [-0.108145, 0.138668, -0.00379757, -0.00484127, 0.0];
        CameraModel::new(1920, 1200, k, &d, "plumb_bob", [0.0; 9], [0.0; 12]).unwrap()
    }

    #[test]
    fn the_table_inverts_the_projection() {
        let raw = pjlab();
        let rect = raw.rectified();
        let r = Rectifier::new(&raw).unwrap();
        for p in [[1.0, -0.5, 10.0], [-3.0, 2.0, 8.0], [0.2, 0.1, 30.0]] {
            let a = raw.project(p).unwrap();
            let b = rect.project(p).unwrap();
            let back = r.raw_of(b[0], b[1]).unwrap();
            assert!(
                (back[0] - a[0]).hypot(back[1] - a[1]) < 0.05,
                "{p:?}: raw {a:?}, rectified {b:?} maps to {back:?}"
            );
        }
        // Barrel distortion: the rectified corners sample inside the raw image, so with
        // P = K the rectified view has no black border (the raw image's rim is cut instead).
        assert!(r.raw_of(0.0, 0.0).is_some_and(|[x, y]| x > 0.0 && y > 0.0));
    }

    #[test]
    fn an_ideal_lens_rectifies_to_itself() {
        let k = [721.5, 0.0, 609.6, 0.0, 721.5, 172.9, 0.0, 0.0, 1.0];
        let m = CameraModel::new(64, 32, k, &[0.0; 5], "plumb_bob", [0.0; 9], [0.0; 12]).unwrap();
        let r = Rectifier::new(&m).unwrap();
        let img = RgbImage {
            width: 64,
            height: 32,
            data: (0..64 * 32 * 3).map(|i| (i % 251) as u8).collect(),
        };
        assert_eq!(r.apply(&img).data, img.data);
        assert_eq!(r.border_pixels(), 0);
    }
}
