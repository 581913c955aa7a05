//! Reading the shared bags: point counts, image sizes, calibration against the KITTI files.

use crate::common;

use std::collections::HashSet;

use common::{bag, kitti_velodyne, KittiCalib};
use lidarlabel_worker::{
    decode_cloud, decode_compressed, decode_raw,
    msgs::{decode, types, CompressedImage, Image, PointCloud2},
    plan, Bag, Cloud, RgbImage,
};

fn clouds(name: &str) -> Vec<Cloud> {
    let b = Bag::open(&bag(name)).unwrap();
    let topics: HashSet<String> = ["/kitti/velo/pointcloud".to_string()].into();
    let mut out = Vec::new();
    b.read(&topics, |m| -> Result<(), lidarlabel_worker::BagError> {
        let msg: PointCloud2 = decode(types::POINT_CLOUD2, m.data).unwrap();
        out.push(decode_cloud(&msg).unwrap());
        Ok(())
    })
    .unwrap();
    out
}

fn images(name: &str) -> Vec<RgbImage> {
    let b = Bag::open(&bag(name)).unwrap();
    let topics: HashSet<String> = b
        .topics()
        .unwrap()
        .into_iter()
        .filter(|t| t.type_name == types::IMAGE || t.type_name == types::COMPRESSED_IMAGE)
        .map(|t| t.name)
        .collect();
    let mut out = Vec::new();
    b.read(&topics, |m| -> Result<(), lidarlabel_worker::BagError> {
        out.push(if m.type_name == types::IMAGE {
            decode_raw(&decode::<Image>(types::IMAGE, m.data).unwrap()).unwrap()
        } else {
            decode_compressed(&decode::<CompressedImage>(types::COMPRESSED_IMAGE, m.data).unwrap())
                .unwrap()
        });
        Ok(())
    })
    .unwrap();
    out
}

const DEV_POINTS: [usize; 3] = [120268, 126891, 113110];
const SEQ20_POINTS: [usize; 20] = [
    114278, 114217, 114048, 113719, 113513, 113459, 113327, 113294, 113549, 113593, 113397, 113082,
    112733, 112477, 112408, 112269, 112056, 111935, 111845, 111732,
];

#[test]
fn every_frame_decodes_to_its_point_count() {
    for name in ["kitti_dev", "kitti_dev_jpeg_zstd"] {
        let c = clouds(name);
        assert_eq!(
            c.iter().map(Cloud::len).collect::<Vec<_>>(),
            DEV_POINTS,
            "{name}"
        );
        assert!(c.iter().all(|c| c.frame_id == "velo_link"));
    }
    let c = clouds("kitti_raw_seq20");
    assert_eq!(c.iter().map(Cloud::len).collect::<Vec<_>>(), SEQ20_POINTS);
    let stamps: Vec<i64> = c.iter().map(|c| c.stamp_ns).collect();
    let want: Vec<i64> = (0..20)
        .map(|i| 1317042000000000000 + i * 100_000_000)
        .collect();
    assert_eq!(stamps, want);
}

#[test]
fn clouds_equal_the_kitti_velodyne_files() {
    for (cloud, id) in clouds("kitti_dev")
        .iter()
        .zip(["000001", "000002", "000003"])
    {
        let bin = kitti_velodyne(id);
        assert_eq!(cloud.len(), bin.len());
        for (i, p) in bin.iter().enumerate() {
            assert_eq!(cloud.xyz[i], [p[0], p[1], p[2]], "{id} point {i}");
            assert_eq!(cloud.intensity[i], p[3]);
        }
    }
}

#[test]
fn images_decode_to_their_sizes() {
    for (name, n) in [
        ("kitti_dev", 3),
        ("kitti_dev_jpeg_zstd", 3),
        ("kitti_raw_seq20", 20),
    ] {
        let imgs = images(name);
        assert_eq!(imgs.len(), n, "{name}");
        for i in &imgs {
            assert_eq!(
                (i.width, i.height, i.data.len()),
                (1242, 375, 1242 * 375 * 3),
                "{name}"
            );
        }
    }
    // The raw images are the KITTI PNGs, pixel for pixel.
    let png = lidarlabel_worker::load_image(
        &common::shared().join("data/kitti/training/image_2/000003.png"),
    )
    .unwrap();
    assert_eq!(images("kitti_dev")[2], png);
}

#[test]
fn raw_and_jpeg_zstd_bags_have_the_same_clouds_and_calibration() {
    let (a, b) = (clouds("kitti_dev"), clouds("kitti_dev_jpeg_zstd"));
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.xyz, y.xyz);
        assert_eq!(x.intensity, y.intensity);
        assert_eq!(x.stamp_ns, y.stamp_ns);
    }
    let cfg = common::config();
    let pa = plan(&Bag::open(&bag("kitti_dev")).unwrap(), &cfg).unwrap();
    let pb = plan(&Bag::open(&bag("kitti_dev_jpeg_zstd")).unwrap(), &cfg).unwrap();
    assert_eq!(pa.cameras.len(), 1);
    assert_eq!(pa.cameras[0].model, pb.cameras[0].model);
    assert_eq!(pa.cameras[0].name, "camera_color_left");
    assert!(pb.cameras[0].compressed && !pa.cameras[0].compressed);
    let (ca, cb) = (
        pa.calibs_at(pa.frames[0].stamp_ns).unwrap(),
        pb.calibs_at(pb.frames[0].stamp_ns).unwrap(),
    );
    assert_eq!(ca[0].cam_from_lidar, cb[0].cam_from_lidar);
    // Sync: each sweep pairs with its own image, 4.6–5.9 ms later.
    for f in &pa.frames {
        assert_eq!(f.images, vec![Some(f.frame as usize)]);
    }
}

#[test]
fn bag_calibration_projects_like_the_kitti_calib_file() {
    let cfg = common::config();
    let p = plan(&Bag::open(&bag("kitti_dev")).unwrap(), &cfg).unwrap();
    let calib = &p.calibs_at(p.frames[0].stamp_ns).unwrap()[0];
    let kitti = KittiCalib::load("000001");
    let (mut n, mut worst) = (0, 0f64);
    for q in kitti_velodyne("000001") {
        let pt = [q[0] as f64, q[1] as f64, q[2] as f64];
        let [u, v, w] = kitti.project(pt);
        if w <= 0.1 {
            continue;
        }
        let (u, v) = (u / w, v / w);
        if !(0.0..1242.0).contains(&u) || !(0.0..375.0).contains(&v) {
            continue;
        }
        let (uv, _) = calib
            .project_lidar_point(pt, 0.0)
            .expect("in front of the camera");
        worst = worst.max((uv[0] - u).abs()).max((uv[1] - v).abs());
        n += 1;
    }
    println!("{n} points in the image, worst difference {worst:.2e} px");
    // The pipeline's own (f32, folded-matrix) projection agrees as well.
    let xyz: Vec<[f32; 3]> = kitti_velodyne("000001")
        .iter()
        .map(|q| [q[0], q[1], q[2]])
        .collect();
    let projected = lidarlabel_worker::project(&xyz, calib, 0.1);
    assert!(
        (n as i64 - projected.len() as i64).abs() <= 2,
        "{n} vs {}",
        projected.len()
    );
    let mut worst32 = 0f64;
    for p in &projected {
        let q = xyz[p.index as usize];
        let [u, v, w] = kitti.project([q[0] as f64, q[1] as f64, q[2] as f64]);
        worst32 = worst32
            .max((p.u as f64 - u / w).abs())
            .max((p.v as f64 - v / w).abs());
    }
    println!(
        "pipeline projection: {} points, worst difference {worst32:.2e} px",
        projected.len()
    );
    assert!(worst32 < 0.01, "{worst32}");
    // shared/README.md: 18630 points of 000001 are in the image.
    assert!((18600..=18630).contains(&n), "{n}");
    assert!(worst < 0.01, "{worst}");
}
