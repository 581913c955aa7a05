//! OpenPCDet's custom dataset layout: `points/NNNNNN.npy` (N × 4 float32: x y z intensity),
//! `labels/NNNNNN.txt` (`x y z dx dy dz heading class`, LiDAR frame, box centre),
//! `ImageSets/{train,val}.txt`, and a dataset config snippet to start from.

use std::collections::BTreeSet;
use std::fmt::Write as _;

use super::{image_sets, mapped_boxes, ExportError, FrameReader, Request, Sink, Stats, Subset};

/// A `.npy` (format 1.0) of an N × 4 little-endian float32 array.
pub fn npy_f32_n4(points: &[[f32; 4]]) -> Vec<u8> {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, 4), }}",
        points.len()
    );
    // Magic (6) + version (2) + header length (2) + header, padded with spaces to a multiple
    // of 64 and ended by a newline, as the format asks.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + points.len() * 16);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for p in points {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

pub fn export(req: &Request, sink: &mut dyn Sink) -> Result<Stats, ExportError> {
    let mut stats = Stats::default();
    let mut sets = Vec::new();
    let mut classes = BTreeSet::new();
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    let mut next_id = 0u64;
    for job in &req.jobs {
        let mut reader = FrameReader::open(job, req.min_quality)?;
        while let Some(fd) = reader.next_frame()? {
            let id = next_id + fd.frame as u64;
            let pts: Vec<[f32; 4]> = fd
                .xyzi
                .iter()
                .copied()
                .filter(|p| p.iter().all(|v| v.is_finite()))
                .collect();
            for p in &pts {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
            sink.put(&format!("points/{id:06}.npy"), &npy_f32_n4(&pts))?;
            let mut labels = String::new();
            for (kind, b) in mapped_boxes(&req.classes, &fd.boxes) {
                let _ = writeln!(
                    labels,
                    "{:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {kind}",
                    b.xyz[0], b.xyz[1], b.xyz[2], b.lwh[0], b.lwh[1], b.lwh[2], b.yaw
                );
                classes.insert(kind);
                stats.objects += 1;
            }
            sink.put(&format!("labels/{id:06}.txt"), labels.as_bytes())?;
            sets.push((
                id,
                job.subsets
                    .get(fd.frame as usize)
                    .copied()
                    .unwrap_or(Subset::Train),
            ));
            stats.frames += 1;
            stats.files += 2;
        }
        next_id += job.frames as u64;
    }
    let (train, val) = image_sets(&sets);
    sink.put("ImageSets/train.txt", train.as_bytes())?;
    sink.put("ImageSets/val.txt", val.as_bytes())?;
    // The point-cloud range, rounded out to the 0.05 m voxel grid OpenPCDet's configs use.
    let r = |v: f32, up: bool| {
        if up {
            (v / 0.05).ceil() * 0.05
        } else {
            (v / 0.05).floor() * 0.05
        }
    };
    let range = if lo[0].is_finite() {
        format!(
            "[{:.2}, {:.2}, {:.2}, {:.2}, {:.2}, {:.2}]",
            r(lo[0], false),
            r(lo[1], false),
            r(lo[2], false),
            r(hi[0], true),
            r(hi[1], true),
            r(hi[2], true)
        )
    } else {
        "[0, 0, 0, 0, 0, 0]".into()
    };
    let names = classes
        .iter()
        .map(|c| format!("'{c}'"))
        .collect::<Vec<_>>()
        .join(", ");
    let cfg = format!(
        "# OpenPCDet custom dataset config for this export (edit to taste).\n\
         DATASET: 'CustomDataset'\nDATA_PATH: '../data/custom'\n\
         POINT_CLOUD_RANGE: {range}\nCLASS_NAMES: [{names}]\n\
         MAP_CLASS_TO_KITTI: {{{}}}\n\
         DATA_SPLIT: {{'train': train, 'test': val}}\n\
         INFO_PATH: {{'train': [custom_infos_train.pkl], 'test': [custom_infos_val.pkl]}}\n\
         POINT_FEATURE_ENCODING: {{encoding_type: absolute_coordinates_encoding, used_feature_list: ['x', 'y', 'z', 'intensity'], src_feature_list: ['x', 'y', 'z', 'intensity']}}\n",
        classes.iter().map(|c| format!("'{c}': '{c}'")).collect::<Vec<_>>().join(", ")
    );
    sink.put("custom_dataset.yaml", cfg.as_bytes())?;
    stats.files += 4;
    Ok(stats)
}
