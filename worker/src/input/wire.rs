//! A bounded serde deserializer for the two ROS wire formats.
//!
//! * [`Wire::Cdr`]: ROS 2 CDR — a 4-byte encapsulation header (`00 00` big-endian or `00 01`
//!   little-endian, two option bytes), then the body with every primitive aligned to its size
//!   (at most 8) relative to the end of the header; strings are a u32 length that counts a
//!   trailing NUL, sequences a u32 element count.
//! * [`Wire::Ros1`]: ROS 1 serialization — little-endian, no alignment, u32 length prefixes,
//!   strings without NUL, bool as one byte.
//!
//! Bounds: nothing is allocated from a declared length before it is checked against the bytes
//! left. A string or byte blob must fit in what is left; a sequence of `n` elements must have
//! `n` bytes left when it starts and, once its first element reads its first primitive of
//! `k` bytes, `n × k` (every element of a sequence has the same type, so its first primitive
//! is a lower bound of each element's size). Strings and blobs are borrowed, never copied
//! here; serde's own `Vec` preallocation is capped, so memory stays proportional to the
//! payload and the loop count to its length.
//!
//! ROS 1's `std_msgs/Header` starts with a `uint32 seq` that ROS 2 dropped. The message
//! structs are the ROS 2 layouts, so in ROS 1 mode the deserializer skips four bytes when it is
//! asked for a struct named `Header` (serde passes the Rust struct name): `msgs::Header` and
//! any other struct called `Header` then read a ROS 1 header as a ROS 2 one. A struct that
//! must keep `seq` has to be named otherwise.

use serde::de::{self, DeserializeSeed, IntoDeserializer, SeqAccess, Visitor};
use serde::Deserialize;

/// The serialization of a message payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Wire {
    /// ROS 2 CDR with its encapsulation header.
    Cdr,
    /// ROS 1 serialization (rosbag 2.0 message data).
    Ros1,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    #[error("the payload ends early: {needed} bytes needed at offset {at}, {left} left")]
    Truncated {
        at: usize,
        needed: usize,
        left: usize,
    },
    #[error(
        "declared length {declared} × {elem} bytes at offset {at} exceeds the {left} bytes left"
    )]
    LengthTooLarge {
        at: usize,
        declared: u64,
        elem: usize,
        left: usize,
    },
    #[error("unsupported CDR encapsulation {0:#06x} (expected CDR_BE 0x0000 or CDR_LE 0x0001)")]
    Encapsulation(u16),
    #[error("string at offset {at} is not UTF-8")]
    Utf8 { at: usize },
    #[error("invalid bool {value} at offset {at}")]
    Bool { at: usize, value: u8 },
    #[error("{0}")]
    Message(String),
    #[error("the format is not self-describing: cannot deserialize {0}")]
    Unsupported(&'static str),
}

impl de::Error for WireError {
    fn custom<T: std::fmt::Display>(msg: T) -> Self {
        WireError::Message(msg.to_string())
    }
}

/// Decodes one message of `wire` format from `bytes`. Trailing bytes are allowed, so a struct
/// may declare only the leading fields it needs.
pub fn from_bytes<'de, T: Deserialize<'de>>(wire: Wire, bytes: &'de [u8]) -> Result<T, WireError> {
    let mut d = Deserializer::new(wire, bytes)?;
    T::deserialize(&mut d)
}

/// The deserializer state: the body after any encapsulation header and a cursor into it.
pub struct Deserializer<'de> {
    body: &'de [u8],
    pos: usize,
    /// Bytes before `body` in the message (4 for CDR), for error offsets.
    base: usize,
    big_endian: bool,
    align: bool,
    ros1: bool,
    /// Element count of a sequence whose first element has not read anything yet.
    pending_seq: Option<u64>,
}

impl<'de> Deserializer<'de> {
    pub fn new(wire: Wire, bytes: &'de [u8]) -> Result<Self, WireError> {
        match wire {
            Wire::Cdr => {
                if bytes.len() < 4 {
                    return Err(WireError::Truncated {
                        at: 0,
                        needed: 4,
                        left: bytes.len(),
                    });
                }
                let kind = u16::from_be_bytes([bytes[0], bytes[1]]);
                let big_endian = match kind {
                    0x0000 => true,
                    0x0001 => false,
                    other => return Err(WireError::Encapsulation(other)),
                };
                Ok(Deserializer {
                    body: &bytes[4..],
                    pos: 0,
                    base: 4,
                    big_endian,
                    align: true,
                    ros1: false,
                    pending_seq: None,
                })
            }
            Wire::Ros1 => Ok(Deserializer {
                body: bytes,
                pos: 0,
                base: 0,
                big_endian: false,
                align: false,
                ros1: true,
                pending_seq: None,
            }),
        }
    }

    fn left(&self) -> usize {
        self.body.len() - self.pos
    }

    fn take(&mut self, n: usize) -> Result<&'de [u8], WireError> {
        if n > self.left() {
            return Err(WireError::Truncated {
                at: self.base + self.pos,
                needed: n,
                left: self.left(),
            });
        }
        let s = &self.body[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    /// Aligns for a primitive of `size` bytes and settles a pending sequence bound.
    fn prim(&mut self, size: usize) -> Result<&'de [u8], WireError> {
        if self.align {
            let pad = (size - self.pos % size) % size;
            self.take(pad)?;
        }
        if let Some(n) = self.pending_seq.take() {
            let need = n.saturating_mul(size as u64);
            if need > self.left() as u64 {
                return Err(WireError::LengthTooLarge {
                    at: self.base + self.pos,
                    declared: n,
                    elem: size,
                    left: self.left(),
                });
            }
        }
        self.take(size)
    }

    fn arr<const N: usize>(&mut self) -> Result<[u8; N], WireError> {
        let s = self.prim(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        if self.big_endian {
            a.reverse();
        }
        // Little-endian from here on.
        Ok(a)
    }

    fn u32(&mut self) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.arr::<4>()?))
    }

    /// A u32 length of elements of `elem` bytes, checked against what is left.
    fn len(&mut self, elem: usize) -> Result<usize, WireError> {
        let n = self.u32()?;
        let need = (n as u64).saturating_mul(elem as u64);
        if need > self.left() as u64 {
            return Err(WireError::LengthTooLarge {
                at: self.base + self.pos - 4,
                declared: n as u64,
                elem,
                left: self.left(),
            });
        }
        Ok(n as usize)
    }

    fn bytes(&mut self) -> Result<&'de [u8], WireError> {
        let n = self.len(1)?;
        self.take(n)
    }

    fn str(&mut self) -> Result<&'de str, WireError> {
        let at = self.base + self.pos;
        let mut b = self.bytes()?;
        if !self.ros1 {
            // CDR counts the terminating NUL; tolerate writers that omit it.
            if let Some((&0, rest)) = b.split_last() {
                b = rest;
            }
        }
        std::str::from_utf8(b).map_err(|_| WireError::Utf8 { at })
    }
}

macro_rules! prim {
    ($name:ident, $visit:ident, $t:ty, $n:literal) => {
        fn $name<V: Visitor<'de>>(self, v: V) -> Result<V::Value, WireError> {
            v.$visit(<$t>::from_le_bytes(self.arr::<$n>()?))
        }
    };
}

impl<'de> de::Deserializer<'de> for &mut Deserializer<'de> {
    type Error = WireError;

    fn deserialize_any<V: Visitor<'de>>(self, _v: V) -> Result<V::Value, WireError> {
        Err(WireError::Unsupported("any"))
    }

    fn deserialize_bool<V: Visitor<'de>>(self, v: V) -> Result<V::Value, WireError> {
        let at = self.base + self.pos;
        match self.prim(1)?[0] {
            0 => v.visit_bool(false),
            1 => v.visit_bool(true),
            value => Err(WireError::Bool { at, value }),
        }
    }

    prim!(deserialize_i8, visit_i8, i8, 1);
    prim!(deserialize_u8, visit_u8, u8, 1);
    prim!(deserialize_i16, visit_i16, i16, 2);
    prim!(deserialize_u16, visit_u16, u16, 2);
    prim!(deserialize_i32, visit_i32, i32, 4);
    prim!(deserialize_u32, visit_u32, u32, 4);
    prim!(deserialize_i64, visit_i64, i64, 8);
    prim!(deserialize_u64, visit_u64, u64, 8);
    prim!(deserialize_f32, visit_f32, f32, 4);
    prim!(deserialize_f64, visit_f64, f64, 8);

    fn deserialize_char<V: Visitor<'de>>(self, v: V) -> Result<V::Value, WireError> {
        // ROS `char` is one byte.
        v.visit_char(self.prim(1)?[0] as char)
    }

    fn deserialize_str<V: Visitor<'de>>(self, v: V) -> Result<V::Value, WireError> {
        v.visit_borrowed_str(self.str()?)
    }

    fn deserialize_string<V: Visitor<'de>>(self, v: V) -> Result<V::Value, WireError> {
        self.deserialize_str(v)
    }

    fn deserialize_bytes<V: Visitor<'de>>(self, v: V) -> Result<V::Value, WireError> {
        v.visit_borrowed_bytes(self.bytes()?)
    }

    fn deserialize_byte_buf<V: Visitor<'de>>(self, v: V) -> Result<V::Value, WireError> {
        self.deserialize_bytes(v)
    }

    fn deserialize_option<V: Visitor<'de>>(self, _v: V) -> Result<V::Value, WireError> {
        Err(WireError::Unsupported("an option"))
    }

    fn deserialize_unit<V: Visitor<'de>>(self, v: V) -> Result<V::Value, WireError> {
        v.visit_unit()
    }

    fn deserialize_unit_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        v: V,
    ) -> Result<V::Value, WireError> {
        v.visit_unit()
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        v: V,
    ) -> Result<V::Value, WireError> {
        v.visit_newtype_struct(self)
    }

    fn deserialize_seq<V: Visitor<'de>>(self, v: V) -> Result<V::Value, WireError> {
        // Every element takes at least one byte; its first primitive refines the bound.
        let n = self.len(1)?;
        self.pending_seq = (n > 0).then_some(n as u64);
        let r = v.visit_seq(Elements { de: self, left: n });
        self.pending_seq = None;
        r
    }

    fn deserialize_tuple<V: Visitor<'de>>(self, len: usize, v: V) -> Result<V::Value, WireError> {
        // Fixed-size arrays: no length prefix.
        v.visit_seq(Elements {
            de: self,
            left: len,
        })
    }

    fn deserialize_tuple_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        len: usize,
        v: V,
    ) -> Result<V::Value, WireError> {
        self.deserialize_tuple(len, v)
    }

    fn deserialize_map<V: Visitor<'de>>(self, _v: V) -> Result<V::Value, WireError> {
        Err(WireError::Unsupported("a map"))
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        fields: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, WireError> {
        if self.ros1 && name == "Header" {
            // ROS 1 `uint32 seq` (see the module documentation).
            self.prim(4)?;
        }
        self.deserialize_tuple(fields.len(), v)
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _variants: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, WireError> {
        // A u32 discriminant, as the cdr crate writes unit variants.
        let i = self.u32()?;
        v.visit_enum(i.into_deserializer())
    }

    fn deserialize_identifier<V: Visitor<'de>>(self, _v: V) -> Result<V::Value, WireError> {
        Err(WireError::Unsupported("an identifier"))
    }

    fn deserialize_ignored_any<V: Visitor<'de>>(self, _v: V) -> Result<V::Value, WireError> {
        Err(WireError::Unsupported("an ignored value"))
    }

    fn is_human_readable(&self) -> bool {
        false
    }
}

struct Elements<'a, 'de> {
    de: &'a mut Deserializer<'de>,
    left: usize,
}

impl<'de> SeqAccess<'de> for Elements<'_, 'de> {
    type Error = WireError;

    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, WireError> {
        if self.left == 0 {
            return Ok(None);
        }
        self.left -= 1;
        seed.deserialize(&mut *self.de).map(Some)
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.left)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::msgs::*;

    fn cdr_le<T: serde::Serialize>(m: &T) -> Vec<u8> {
        cdr::serialize::<_, _, cdr::CdrLe>(m, cdr::Infinite).unwrap()
    }
    fn cdr_be<T: serde::Serialize>(m: &T) -> Vec<u8> {
        cdr::serialize::<_, _, cdr::CdrBe>(m, cdr::Infinite).unwrap()
    }

    fn header() -> Header {
        Header {
            stamp: Time {
                sec: 1_317_042_000,
                nanosec: 104_000_123,
            },
            frame_id: "velo_link".into(),
        }
    }

    fn cloud() -> PointCloud2 {
        PointCloud2 {
            header: header(),
            height: 1,
            width: 2,
            fields: vec![
                PointField {
                    name: "x".into(),
                    offset: 0,
                    datatype: datatype::FLOAT32,
                    count: 1,
                },
                PointField {
                    name: "intensity".into(),
                    offset: 4,
                    datatype: datatype::FLOAT32,
                    count: 1,
                },
            ],
            is_bigendian: false,
            point_step: 8,
            row_step: 16,
            data: (0u8..16).collect(),
            is_dense: true,
        }
    }

    fn camera_info() -> CameraInfo {
        CameraInfo {
            header: header(),
            height: 375,
            width: 1242,
            distortion_model: "plumb_bob".into(),
            d: vec![-0.3, 0.1, 0.001, -0.002, 0.0],
            k: [721.5, 0.0, 609.5, 0.0, 721.5, 172.8, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                721.5, 0.0, 609.5, 44.8, 0.0, 721.5, 172.8, 0.2, 0.0, 0.0, 1.0, 0.003,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest {
                x_offset: 1,
                y_offset: 2,
                height: 3,
                width: 4,
                do_rectify: true,
            },
        }
    }

    fn tf() -> TFMessage {
        TFMessage {
            transforms: vec![
                TransformStamped {
                    header: header(),
                    child_frame_id: "cam2".into(),
                    transform: Transform {
                        translation: Vector3 {
                            x: 0.27,
                            y: -0.06,
                            z: -0.08,
                        },
                        rotation: Quaternion {
                            x: 0.5,
                            y: -0.5,
                            z: 0.5,
                            w: -0.5,
                        },
                    },
                },
                TransformStamped {
                    header: Header {
                        stamp: Time::from_ns(5),
                        frame_id: String::new(),
                    },
                    child_frame_id: "b".into(),
                    transform: Transform {
                        translation: Vector3 {
                            x: 1.0,
                            y: 2.0,
                            z: 3.0,
                        },
                        rotation: Quaternion {
                            x: 0.0,
                            y: 0.0,
                            z: 0.0,
                            w: 1.0,
                        },
                    },
                },
            ],
        }
    }

    fn image() -> Image {
        Image {
            header: header(),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: (0u8..18).collect(),
        }
    }

    fn compressed() -> CompressedImage {
        CompressedImage {
            header: header(),
            format: "jpeg".into(),
            data: vec![0xff, 0xd8, 0xff, 0xe0, 1, 2, 3],
        }
    }

    #[test]
    fn cdr_round_trips_every_message_type_le_and_be() {
        for enc in [cdr_le::<PointCloud2> as fn(&PointCloud2) -> Vec<u8>, cdr_be] {
            let b = enc(&cloud());
            let c: PointCloud2 = from_bytes(Wire::Cdr, &b).unwrap();
            assert_eq!(
                (c.header, c.fields, c.data, c.row_step, c.is_dense),
                (header(), cloud().fields, cloud().data, 16, true)
            );
        }
        for b in [cdr_le(&camera_info()), cdr_be(&camera_info())] {
            assert_eq!(
                from_bytes::<CameraInfo>(Wire::Cdr, &b).unwrap(),
                camera_info()
            );
            let h: HeaderOnly = from_bytes(Wire::Cdr, &b).unwrap();
            assert_eq!(h.header, header());
        }
        for b in [cdr_le(&tf()), cdr_be(&tf())] {
            assert_eq!(from_bytes::<TFMessage>(Wire::Cdr, &b).unwrap(), tf());
        }
        for b in [cdr_le(&image()), cdr_be(&image())] {
            let i: Image = from_bytes(Wire::Cdr, &b).unwrap();
            assert_eq!(
                (i.header, i.height, i.width, i.encoding, i.step, i.data),
                (header(), 2, 3, "rgb8".to_string(), 9, image().data)
            );
        }
        for b in [cdr_le(&compressed()), cdr_be(&compressed())] {
            let i: CompressedImage = from_bytes(Wire::Cdr, &b).unwrap();
            assert_eq!(
                (i.header, i.format, i.data),
                (header(), "jpeg".to_string(), compressed().data)
            );
        }
        // Big-endian really is big-endian: the header's second byte says so.
        assert_eq!(&cdr_be(&image())[..2], &[0, 0]);
    }

    /// ROS 1 serialization written out by hand: no alignment, seq in the header, no NULs.
    fn ros1_header(out: &mut Vec<u8>, seq: u32, h: &Header) {
        out.extend(seq.to_le_bytes());
        out.extend((h.stamp.sec as u32).to_le_bytes());
        out.extend(h.stamp.nanosec.to_le_bytes());
        ros1_str(out, &h.frame_id);
    }
    fn ros1_str(out: &mut Vec<u8>, s: &str) {
        out.extend((s.len() as u32).to_le_bytes());
        out.extend(s.as_bytes());
    }

    #[test]
    fn ros1_camera_info_and_image_decode_with_the_seq_skipped() {
        let ci = camera_info();
        let mut b = Vec::new();
        ros1_header(&mut b, 7, &ci.header);
        b.extend(ci.height.to_le_bytes());
        b.extend(ci.width.to_le_bytes());
        ros1_str(&mut b, &ci.distortion_model);
        b.extend((ci.d.len() as u32).to_le_bytes());
        for v in ci.d.iter().chain(&ci.k).chain(&ci.r).chain(&ci.p) {
            b.extend(v.to_le_bytes());
        }
        for v in [0u32, 0, 1, 2, 3, 4] {
            b.extend(v.to_le_bytes());
        }
        b.push(1);
        assert_eq!(from_bytes::<CameraInfo>(Wire::Ros1, &b).unwrap(), ci);
        // One byte short fails as truncation, not a panic.
        let e = from_bytes::<CameraInfo>(Wire::Ros1, &b[..b.len() - 1]).unwrap_err();
        assert!(matches!(e, WireError::Truncated { .. }), "{e}");

        let im = image();
        let mut b = Vec::new();
        ros1_header(&mut b, 0, &im.header);
        b.extend(2u32.to_le_bytes());
        b.extend(3u32.to_le_bytes());
        ros1_str(&mut b, "rgb8");
        b.push(0);
        b.extend(9u32.to_le_bytes());
        b.extend((18u32).to_le_bytes());
        b.extend(0u8..18);
        let i: Image = from_bytes(Wire::Ros1, &b).unwrap();
        assert_eq!((i.header, i.data, i.step), (header(), im.data, 9));
    }

    #[test]
    fn huge_declared_lengths_are_refused_before_allocating() {
        // A 20-byte CDR message whose frame_id claims 4 GiB.
        let mut b = vec![0, 1, 0, 0];
        b.extend(1i32.to_le_bytes());
        b.extend(2u32.to_le_bytes());
        b.extend(u32::MAX.to_le_bytes());
        b.extend([b'a'; 4]);
        assert_eq!(b.len(), 20);
        let e = from_bytes::<HeaderOnly>(Wire::Cdr, &b).unwrap_err();
        assert!(
            matches!(e, WireError::LengthTooLarge { declared, .. } if declared == u32::MAX as u64),
            "{e}"
        );
        // A sequence of f64 claiming more elements than 8-byte slots left, though fewer than
        // bytes left: the element size bound catches it.
        let ci = camera_info();
        let mut good = cdr_le(&ci);
        // d's length: encapsulation 4, stamp 8, frame_id 4 + "velo_link\0" + 2 padding,
        // height and width 8, distortion_model 4 + "plumb_bob\0" + 2 padding.
        let pos = 4 + 8 + 16 + 8 + 16;
        assert_eq!(good[pos..pos + 4], 5u32.to_le_bytes());
        let rest = (good.len() - pos - 4) as u32;
        good[pos..pos + 4].copy_from_slice(&(rest / 2).to_le_bytes());
        let e = from_bytes::<CameraInfo>(Wire::Cdr, &good).unwrap_err();
        assert!(
            matches!(e, WireError::LengthTooLarge { elem: 8, .. }),
            "{e}"
        );
        // A TF message claiming a billion transforms.
        let mut b = vec![0, 1, 0, 0];
        b.extend(1_000_000_000u32.to_le_bytes());
        b.extend([0u8; 16]);
        let e = from_bytes::<TFMessage>(Wire::Cdr, &b).unwrap_err();
        assert!(matches!(e, WireError::LengthTooLarge { .. }), "{e}");
        let e = from_bytes::<TFMessage>(Wire::Ros1, &b[4..]).unwrap_err();
        assert!(matches!(e, WireError::LengthTooLarge { .. }), "{e}");
    }

    #[test]
    fn truncation_anywhere_is_an_error() {
        let b = cdr_le(&tf());
        for n in 0..b.len() {
            assert!(from_bytes::<TFMessage>(Wire::Cdr, &b[..n]).is_err(), "{n}");
        }
        let b = cdr_be(&cloud());
        for n in 0..b.len() {
            assert!(
                from_bytes::<PointCloud2>(Wire::Cdr, &b[..n]).is_err(),
                "{n}"
            );
        }
    }

    #[test]
    fn bad_encapsulation_and_bool_are_errors() {
        let mut b = cdr_le(&cloud());
        b[1] = 3;
        assert_eq!(
            from_bytes::<PointCloud2>(Wire::Cdr, &b).unwrap_err(),
            WireError::Encapsulation(3)
        );
        let mut b = cdr_le(&cloud());
        let last = b.len() - 1;
        b[last] = 7;
        assert!(matches!(
            from_bytes::<PointCloud2>(Wire::Cdr, &b).unwrap_err(),
            WireError::Bool { value: 7, .. }
        ));
    }
}
