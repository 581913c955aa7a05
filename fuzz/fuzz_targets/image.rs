//! Camera images. First byte even: a CompressedImage (JPEG/PNG) of the remaining bytes.
//! Odd: a raw Image with width, height, step (u32 LE each) and an encoding chosen by one
//! byte, then the pixel data.
#![no_main]

use libfuzzer_sys::fuzz_target;
use lidarlabel_worker::{
    decode_compressed, decode_raw,
    msgs::{CompressedImage, Image},
};

const ENCODINGS: &[&str] = &[
    "rgb8",
    "bgr8",
    "mono8",
    "rgba8",
    "bgra8",
    "8UC1",
    "8UC3",
    "8UC4",
    "mono16",
    "16UC1",
    "32FC1",
    "bayer_rggb8",
    "yuv422",
    "",
    "rgb16",
];

fn u32_at(d: &[u8], i: usize) -> u32 {
    u32::from_le_bytes(d[i..i + 4].try_into().unwrap())
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if mode % 2 == 0 {
        let msg = CompressedImage {
            header: Default::default(),
            format: if mode % 4 == 0 { "png" } else { "jpeg" }.into(),
            data: rest.to_vec(),
        };
        if let Ok(img) = decode_compressed(&msg) {
            assert_eq!(img.data.len(), img.width as usize * img.height as usize * 3);
        }
        return;
    }
    if rest.len() < 13 {
        return;
    }
    let msg = Image {
        header: Default::default(),
        width: u32_at(rest, 0),
        height: u32_at(rest, 4),
        step: u32_at(rest, 8),
        encoding: ENCODINGS[rest[12] as usize % ENCODINGS.len()].into(),
        is_bigendian: 0,
        data: rest[13..].to_vec(),
    };
    if let Ok(img) = decode_raw(&msg) {
        assert_eq!(img.data.len(), img.width as usize * img.height as usize * 3);
    }
});
