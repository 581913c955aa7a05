//! ROS 2 message types the pipeline reads, as serde structs decoded from CDR (or from ROS 1
//! serialization, which has the same field order) by the bounded deserializer of [`crate::input::wire`].
//!
//! Only the fields we need are declared where a message ends in fields we ignore;
//! serde stops reading once the struct is complete, so trailing bytes are fine.

use serde::{Deserialize, Serialize};

use crate::input::wire::{Wire, WireError};

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn to_ns(self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
    pub fn from_ns(ns: i64) -> Self {
        Time {
            sec: ns.div_euclid(1_000_000_000) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// The leading header of any stamped message: enough to index a bag without decoding payloads.
#[derive(Debug, Clone, Deserialize)]
pub struct HeaderOnly {
    pub header: Header,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// `sensor_msgs/msg/PointField` datatype constants.
pub mod datatype {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;

    pub fn size(dt: u8) -> Option<usize> {
        match dt {
            INT8 | UINT8 => Some(1),
            INT16 | UINT16 => Some(2),
            INT32 | UINT32 | FLOAT32 => Some(4),
            FLOAT64 => Some(8),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    pub is_dense: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TFMessage {
    pub transforms: Vec<TransformStamped>,
}

/// Message type names as they appear in bag schemas.
pub mod types {
    pub const POINT_CLOUD2: &str = "sensor_msgs/msg/PointCloud2";
    pub const IMAGE: &str = "sensor_msgs/msg/Image";
    pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
    pub const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
    pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";
}

/// The ROS 2 name of a ROS 1 message type (`sensor_msgs/PointCloud2` →
/// `sensor_msgs/msg/PointCloud2`); names that already have a `msg` part are returned as they are.
pub fn ros2_type_name(ros1: &str) -> String {
    match ros1.split_once('/') {
        Some((pkg, name)) if !name.contains('/') => format!("{pkg}/msg/{name}"),
        _ => ros1.to_string(),
    }
}

/// The ROS 2 (Humble) `ros2msg` definition of the message types the pipeline reads, as MCAP
/// schemas carry them (dependencies after `===` lines), for bags that store none.
pub fn ros2_definition(type_name: &str) -> Option<&'static str> {
    Some(match type_name {
        types::POINT_CLOUD2 => include_str!("msgdefs/PointCloud2.msg"),
        types::IMAGE => include_str!("msgdefs/Image.msg"),
        types::COMPRESSED_IMAGE => include_str!("msgdefs/CompressedImage.msg"),
        types::CAMERA_INFO => include_str!("msgdefs/CameraInfo.msg"),
        types::TF_MESSAGE => include_str!("msgdefs/TFMessage.msg"),
        _ => return None,
    })
}

/// Re-encodes a ROS 1 message of a type the pipeline reads (by its ROS 2 name) as
/// little-endian CDR, so every later stage sees one format; `None` for other types.
pub fn ros1_to_cdr(type_name: &str, bytes: &[u8]) -> Option<Result<Vec<u8>, DecodeError>> {
    fn go<T: serde::de::DeserializeOwned + Serialize>(
        type_name: &'static str,
        bytes: &[u8],
    ) -> Result<Vec<u8>, DecodeError> {
        let m: T = decode_wire(Wire::Ros1, type_name, bytes)?;
        Ok(encode(&m))
    }
    Some(match type_name {
        types::POINT_CLOUD2 => go::<PointCloud2>(types::POINT_CLOUD2, bytes),
        types::IMAGE => go::<Image>(types::IMAGE, bytes),
        types::COMPRESSED_IMAGE => go::<CompressedImage>(types::COMPRESSED_IMAGE, bytes),
        types::CAMERA_INFO => go::<CameraInfo>(types::CAMERA_INFO, bytes),
        types::TF_MESSAGE => go::<TFMessage>(types::TF_MESSAGE, bytes),
        _ => return None,
    })
}

/// Errors decoding a message payload.
#[derive(Debug, thiserror::Error)]
#[error("cannot decode {type_name} message: {source}")]
pub struct DecodeError {
    pub type_name: &'static str,
    #[source]
    pub source: WireError,
}

/// Decodes a CDR-encapsulated ROS 2 message. Every length prefix is checked against the
/// bytes left before anything is allocated (see [`crate::input::wire`]).
pub fn decode<'de, T: Deserialize<'de>>(
    type_name: &'static str,
    bytes: &'de [u8],
) -> Result<T, DecodeError> {
    decode_wire(Wire::Cdr, type_name, bytes)
}

/// As [`decode`], for a payload of either wire format ([`crate::input::bag::MessageRef::wire`]).
/// In ROS 1 mode a struct named `Header` reads the ROS 1 header (its `seq` skipped).
pub fn decode_wire<'de, T: Deserialize<'de>>(
    wire: Wire,
    type_name: &'static str,
    bytes: &'de [u8],
) -> Result<T, DecodeError> {
    crate::input::wire::from_bytes(wire, bytes).map_err(|source| DecodeError { type_name, source })
}

/// Encodes a message as little-endian CDR with its encapsulation header (for tests and exports).
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    cdr::serialize::<_, _, cdr::CdrLe>(msg, cdr::Infinite).expect("CDR encoding into memory")
}
