//! PointCloud2 → a flat cloud of xyz + intensity, for any field layout.

use crate::msgs::{datatype, PointCloud2, PointField};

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
    if n > 0 {
        if ps == 0 {
            return Err(CloudError::Layout("point_step is 0".into()));
        }
        if rs < w.saturating_mul(ps) {
            return Err(CloudError::Layout(format!(
                "row_step {rs} is less than width {w} × point_step {ps}"
            )));
        }
        let needed = (h - 1)
            .saturating_mul(rs)
            .saturating_add(w.saturating_mul(ps));
        if (msg.data.len() as u64) < needed {
            return Err(CloudError::Layout(format!(
                "data has {} bytes, {h} rows of row_step {rs} need {needed}",
                msg.data.len()
            )));
        }
    }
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
