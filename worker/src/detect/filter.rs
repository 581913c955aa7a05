//! The paper's large-box filter, on a camera's detections before fusion: what it drops is
//! recorded as the box's fate.

use crate::calib::rectify::Rectifier;
use crate::detect::candidates::Reject;
use crate::detect::Detection;

/// The paper's large-box filter: drops boxes covering more than `max_area_fraction` of the
/// image and, on a rectified view, boxes with more than `max_border_fraction` of their
/// pixels on its black border (a detector sees objects in the border's straight edges).
pub fn large_box_filter(
    dets: &mut Vec<Detection>,
    width: u32,
    height: u32,
    max_area_fraction: Option<f32>,
    border: Option<(&Rectifier, f32)>,
) -> Vec<(Detection, Reject)> {
    let area = width as f32 * height as f32;
    let mut removed = Vec::new();
    dets.retain(|d| {
        let a = (d.bbox[2] - d.bbox[0]) * (d.bbox[3] - d.bbox[1]);
        let why = if max_area_fraction.is_some_and(|f| a > f * area) {
            Some(Reject::LargeBox)
        } else {
            border
                .filter(|(r, f)| r.border_fraction(&d.bbox) > *f)
                .map(|_| Reject::RectificationBorder)
        };
        match why {
            Some(why) => {
                removed.push((d.clone(), why));
                false
            }
            None => true,
        }
    });
    removed
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::CameraModel;
    use crate::input::image::RgbImage;

    #[test]
    fn the_large_box_filter_drops_big_boxes_and_boxes_on_the_border() {
        // A synthetic 200x100 camera whose left quarter has no source: a rectification that
        // shifts the principal point by 50 px (P differs from K).
        let k = [100.0, 0.0, 100.0, 0.0, 100.0, 50.0, 0.0, 0.0, 1.0];
        let p = [
            100.0, 0.0, 150.0, 0.0, 0.0, 100.0, 50.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        let raw = CameraModel::new(200, 100, k, &[0.0; 5], "plumb_bob", [0.0; 9], p).unwrap();
        let r = Rectifier::new(&raw).unwrap();
        assert_eq!(r.border_pixels(), 50 * 100);
        let img = RgbImage {
            width: 200,
            height: 100,
            data: vec![200; 200 * 100 * 3],
        };
        let out = r.apply(&img);
        assert_eq!(&out.data[..3], &[0, 0, 0], "the border is black");
        assert_eq!(&out.data[(50 + 10 * 200) * 3..][..3], &[200, 200, 200]);
        let det = |bbox: [f32; 4]| Detection {
            class_id: 2,
            score: 0.9,
            bbox,
        };
        let mut dets = vec![
            det([0.0, 0.0, 40.0, 100.0]),   // all border
            det([30.0, 10.0, 70.0, 30.0]),  // half border (20 of 40 columns)
            det([20.0, 10.0, 70.0, 30.0]),  // 60 % border
            det([60.0, 10.0, 120.0, 40.0]), // no border
            det([50.0, 0.0, 200.0, 100.0]), // 75 % of the image
        ];
        let removed = large_box_filter(&mut dets, 200, 100, Some(0.5), Some((&r, 0.5)));
        let why: Vec<([f32; 4], Reject)> = removed.iter().map(|(d, r)| (d.bbox, *r)).collect();
        assert_eq!(
            why,
            vec![
                ([0.0, 0.0, 40.0, 100.0], Reject::RectificationBorder),
                ([20.0, 10.0, 70.0, 30.0], Reject::RectificationBorder),
                ([50.0, 0.0, 200.0, 100.0], Reject::LargeBox),
            ]
        );
        let kept: Vec<[f32; 4]> = dets.iter().map(|d| d.bbox).collect();
        assert_eq!(
            kept,
            vec![[30.0, 10.0, 70.0, 30.0], [60.0, 10.0, 120.0, 40.0]]
        );
        // Without a border the area rule alone applies.
        let mut dets = vec![det([0.0, 0.0, 40.0, 100.0]), det([0.0, 0.0, 200.0, 100.0])];
        large_box_filter(&mut dets, 200, 100, Some(0.5), None);
        assert_eq!(dets.len(), 1);
    }
}
