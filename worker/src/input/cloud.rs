//! PointCloud2 → a flat cloud of xyz + intensity, for any field layout.

use crate::input::msgs::{datatype, PointCloud2, PointField};

/// One LiDAR sweep. Points keep the row order of the message: index `i` here is the
/// contract's `point` column. Points with a non-finite coordinate stay in place (they are
/// written unlabelled) and are never projected.
#[derive(Debug, Clone, Default)]
pub struct Cloud {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub xyz: Vec<[f32; 3]>,
    pub intensity: Vec<f32>,
}

impl Cloud {
    pub fn len(&self) -> usize {
        self.xyz.len()
    }
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CloudError {
    #[error("PointCloud2 has no '{0}' field (fields: {1})")]
    MissingField(&'static str, String),
    #[error("PointCloud2 field '{name}' has datatype {datatype}; {expected}")]
    FieldType {
        name: String,
        datatype: u8,
        expected: &'static str,
    },
    #[error(
        "PointCloud2 field '{name}' at offset {offset} does not fit in point_step {point_step}"
    )]
    FieldOutsideStep {
        name: String,
        offset: u32,
        point_step: u32,
    },
    #[error("PointCloud2 layout is inconsistent: {0}")]
    Layout(String),
}

#[derive(Clone, Copy)]
struct FieldReader {
    offset: usize,
    datatype: u8,
}

impl FieldReader {
    #[inline]
    fn read(&self, p: &[u8], big: bool) -> f64 {
        let o = self.offset;
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let b: [u8; $n] = p[o..o + $n].try_into().unwrap();
                (if big {
                    <$t>::from_be_bytes(b)
                } else {
                    <$t>::from_le_bytes(b)
                }) as f64
            }};
        }
        match self.datatype {
            datatype::INT8 => p[o] as i8 as f64,
            datatype::UINT8 => p[o] as f64,
            datatype::INT16 => rd!(i16, 2),
            datatype::UINT16 => rd!(u16, 2),
            datatype::INT32 => rd!(i32, 4),
            datatype::UINT32 => rd!(u32, 4),
            datatype::FLOAT32 => rd!(f32, 4),
            _ => rd!(f64, 8),
        }
    }
}

fn field(
    msg: &PointCloud2,
    name: &str,
    float_only: bool,
) -> Result<Option<FieldReader>, CloudError> {
    let Some(f) = msg.fields.iter().find(|f| f.name == name) else {
        return Ok(None);
    };
    let size = datatype::size(f.datatype).ok_or_else(|| CloudError::FieldType {
        name: f.name.clone(),
        datatype: f.datatype,
        expected: "not a PointField datatype (1..8)",
    })?;
    if float_only && f.datatype != datatype::FLOAT32 && f.datatype != datatype::FLOAT64 {
        return Err(CloudError::FieldType {
            name: f.name.clone(),
            datatype: f.datatype,
            expected: "x, y and z must be FLOAT32 (7) or FLOAT64 (8)",
        });
    }
    if (f.offset as u64 + size as u64) > msg.point_step as u64 {
        return Err(CloudError::FieldOutsideStep {
            name: f.name.clone(),
            offset: f.offset,
            point_step: msg.point_step,
        });
    }
    Ok(Some(FieldReader {
        offset: f.offset as usize,
        datatype: f.datatype,
    }))
}

fn field_names(fields: &[PointField]) -> String {
    fields
        .iter()
        .map(|f| f.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Decodes a PointCloud2: x/y/z as FLOAT32 or FLOAT64, optional intensity of any numeric
/// type, organised or not, either endianness, any point_step/row_step padding.
pub fn decode_cloud(msg: &PointCloud2) -> Result<Cloud, CloudError> {
    let need = |n: &'static str| -> Result<FieldReader, CloudError> {
        field(msg, n, true)?.ok_or_else(|| CloudError::MissingField(n, field_names(&msg.fields)))
    };
    let (fx, fy, fz) = (need("x")?, need("y")?, need("z")?);
    let fi = match field(msg, "intensity", false)? {
        Some(f) => Some(f),
        None => field(msg, "reflectivity", false)?,
    };
    let (w, h) = (msg.width as u64, msg.height as u64);
    let (ps, rs) = (msg.point_step as u64, msg.row_step as u64);
    let n = w
        .checked_mul(h)
        .ok_or_else(|| CloudError::Layout("width × height overflows".into()))?;
    if n == 0 {
        // Nothing to read: the row loop below would otherwise index rows of an empty buffer.
        return Ok(Cloud {
            stamp_ns: msg.header.stamp.to_ns(),
            frame_id: msg.header.frame_id.clone(),
            ..Cloud::default()
        });
    }
    if ps == 0 {
        return Err(CloudError::Layout("point_step is 0".into()));
    }
    // u32 × u32 cannot overflow u64: a product that wraps a 32-bit decoder's arithmetic is
    // refused below, as larger than any u32 row_step.
    let row_bytes = w * ps;
    if rs < row_bytes {
        return Err(CloudError::Layout(format!(
            "row_step {rs} is less than width {w} × point_step {ps}"
        )));
    }
    // Every row but the last needs row_step bytes, the last only its points.
    let needed = (h - 1)
        .checked_mul(rs)
        .and_then(|b| b.checked_add(row_bytes))
        .ok_or_else(|| {
            CloudError::Layout(format!(
                "{h} rows of row_step {rs} overflow the addressable size"
            ))
        })?;
    if (msg.data.len() as u64) < needed {
        return Err(CloudError::Layout(format!(
            "data has {} bytes, {h} rows of row_step {rs} need {needed}",
            msg.data.len()
        )));
    }
    // From here every offset is below data.len(), so the casts to usize cannot truncate and
    // the buffers below are at most 4 × data.len() (a point is at least the 4 bytes of x).
    let big = msg.is_bigendian;
    let mut xyz = Vec::with_capacity(n as usize);
    let mut intensity = Vec::with_capacity(n as usize);
    let fast = !big
        && fx.datatype == datatype::FLOAT32
        && fy.datatype == datatype::FLOAT32
        && fz.datatype == datatype::FLOAT32;
    for r in 0..h as usize {
        let row = &msg.data[r * rs as usize..];
        for c in 0..w as usize {
            let p = &row[c * ps as usize..(c + 1) * ps as usize];
            let v = if fast {
                let g = |o: usize| f32::from_le_bytes(p[o..o + 4].try_into().unwrap());
                [g(fx.offset), g(fy.offset), g(fz.offset)]
            } else {
                [
                    fx.read(p, big) as f32,
                    fy.read(p, big) as f32,
                    fz.read(p, big) as f32,
                ]
            };
            xyz.push(v);
            intensity.push(fi.map_or(0.0, |f| f.read(p, big) as f32));
        }
    }
    Ok(Cloud {
        stamp_ns: msg.header.stamp.to_ns(),
        frame_id: msg.header.frame_id.clone(),
        xyz,
        intensity,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::msgs::Header;

    fn xyz_fields() -> Vec<PointField> {
        ["x", "y", "z"]
            .iter()
            .enumerate()
            .map(|(i, n)| PointField {
                name: n.to_string(),
                offset: 4 * i as u32,
                datatype: datatype::FLOAT32,
                count: 1,
            })
            .collect()
    }

    fn cloud(
        width: u32,
        height: u32,
        point_step: u32,
        row_step: u32,
        data: Vec<u8>,
    ) -> PointCloud2 {
        PointCloud2 {
            header: Header::default(),
            height,
            width,
            fields: xyz_fields(),
            is_bigendian: false,
            point_step,
            row_step,
            data,
            is_dense: true,
        }
    }

    fn layout_error(msg: &PointCloud2) -> String {
        match decode_cloud(msg) {
            Err(e @ CloudError::Layout(_)) => e.to_string(),
            other => panic!("expected a layout error, got {other:?}"),
        }
    }

    #[test]
    fn padded_rows_decode_in_row_order() {
        // 2 × 2 points of 12 bytes, rows padded to 28 bytes.
        let mut data = Vec::new();
        for r in 0..2 {
            for c in 0..2 {
                for v in [r as f32, c as f32, 7.0] {
                    data.extend_from_slice(&v.to_le_bytes());
                }
            }
            data.extend_from_slice(&[0xee; 4]);
        }
        let c = decode_cloud(&cloud(2, 2, 12, 28, data)).unwrap();
        assert_eq!(
            c.xyz,
            vec![
                [0.0, 0.0, 7.0],
                [0.0, 1.0, 7.0],
                [1.0, 0.0, 7.0],
                [1.0, 1.0, 7.0]
            ]
        );
    }

    #[test]
    fn point_step_times_width_overflow_is_refused() {
        let e = layout_error(&cloud(u32::MAX, 1, u32::MAX, u32::MAX, vec![0; 64]));
        assert!(e.contains("row_step 4294967295 is less than width"), "{e}");
        // Rows × row_step past u64 would wrap without checked arithmetic.
        let e = layout_error(&cloud(1, u32::MAX, 16, u32::MAX, vec![0; 64]));
        assert!(e.contains("need 18446744060824649746"), "{e}");
    }

    #[test]
    fn short_data_and_bad_steps_are_refused() {
        let e = layout_error(&cloud(4, 1, 12, 48, vec![0; 47]));
        assert!(
            e.contains("data has 47 bytes") && e.contains("need 48"),
            "{e}"
        );
        let e = layout_error(&cloud(4, 2, 12, 40, vec![0; 96]));
        assert!(
            e.contains("row_step 40 is less than width 4 × point_step 12"),
            "{e}"
        );
        // A point_step of 0 cannot hold x: refused before any stride arithmetic.
        let e = decode_cloud(&cloud(4, 1, 0, 0, vec![0; 96]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("'x' at offset 0 does not fit in point_step 0"),
            "{e}"
        );
        let mut m = cloud(1, 1, 8, 8, vec![0; 8]);
        let e = decode_cloud(&m).unwrap_err().to_string();
        assert!(
            e.contains("'z' at offset 8 does not fit in point_step 8"),
            "{e}"
        );
        m.fields[2].datatype = 9;
        let e = decode_cloud(&m).unwrap_err().to_string();
        assert!(e.contains("datatype 9"), "{e}");
    }

    #[test]
    fn empty_clouds_with_huge_steps_are_empty() {
        // No points: row_step and height are never used to index the (empty) data.
        let c = decode_cloud(&cloud(0, 5, 12, 1 << 30, vec![])).unwrap();
        assert!(c.is_empty());
        let c = decode_cloud(&cloud(3, 0, 12, 36, vec![])).unwrap();
        assert!(c.is_empty());
    }
}
