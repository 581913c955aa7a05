//! Camera images from `sensor_msgs/Image` and `sensor_msgs/CompressedImage` → packed RGB8.

use image::ImageDecoder;

use crate::input::msgs::{CompressedImage, Image};

/// A packed 8-bit RGB image, row-major, `width * height * 3` bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl RgbImage {
    #[inline]
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("image encoding '{0}' is not supported: 16-bit and float images cannot go to an 8-bit detector; publish rgb8, bgr8 or mono8, or a JPEG/PNG CompressedImage")]
    UnsupportedEncoding(String),
    #[error("image encoding '{0}' is unknown (supported: rgb8, bgr8, mono8, rgba8, bgra8)")]
    UnknownEncoding(String),
    #[error("image {width}x{height} {encoding} with step {step} needs {needed} bytes, message has {got}")]
    Size {
        width: u32,
        height: u32,
        encoding: String,
        step: u32,
        needed: u64,
        got: usize,
    },
    #[error(
        "image of {width}x{height} pixels exceeds the limit of {limit} pixels ({MAX_SIDE} a side)"
    )]
    TooLarge { width: u32, height: u32, limit: u64 },
    #[error("image of {width}x{height} pixels is empty")]
    Empty { width: u32, height: u32 },
    #[error("cannot decode compressed image (format '{format}'): {message}")]
    Compressed { format: String, message: String },
}

/// Largest image accepted, in pixels (8k × 8k, 192 MiB as RGB8): a compressed image is
/// checked against it from its header, before anything is decoded, because a few kilobytes
/// of PNG can declare gigabytes of pixels. Real cameras are well below (KITTI 1242 × 375,
/// nuScenes 1600 × 900, an 8K panorama 8192 × 4096).
pub const MAX_PIXELS: u64 = 8192 * 8192;
/// Longest side accepted: the detector's tiling makes one pass per square of the short side
/// along the long one, so a 1-pixel-high strip must not be millions of pixels wide.
pub const MAX_SIDE: u32 = 16384;

/// Refuses a size before anything of that size is allocated.
fn check_size(width: u32, height: u32) -> Result<(), ImageError> {
    if width == 0 || height == 0 {
        return Err(ImageError::Empty { width, height });
    }
    if width > MAX_SIDE || height > MAX_SIDE || width as u64 * height as u64 > MAX_PIXELS {
        return Err(ImageError::TooLarge {
            width,
            height,
            limit: MAX_PIXELS,
        });
    }
    Ok(())
}

pub fn decode_raw(msg: &Image) -> Result<RgbImage, ImageError> {
    let (w, h) = (msg.width, msg.height);
    check_size(w, h)?;
    let enc = msg.encoding.as_str();
    let (channels, order): (usize, [usize; 3]) = match enc {
        "rgb8" | "8UC3" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" | "8UC4" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" | "8UC1" => (1, [0, 0, 0]),
        "rgb16" | "bgr16" | "rgba16" | "bgra16" | "mono16" | "16UC1" | "16SC1" | "32FC1"
        | "64FC1" | "16UC3" => return Err(ImageError::UnsupportedEncoding(enc.into())),
        e if e.starts_with("bayer_") || e.contains("16") || e.contains("32") => {
            return Err(ImageError::UnsupportedEncoding(enc.into()))
        }
        _ => return Err(ImageError::UnknownEncoding(enc.into())),
    };
    // u32 × u32 products and one sum of them fit u64; check_size made h ≥ 1.
    let row_bytes = w as u64 * channels as u64;
    let step = msg.step as u64;
    let needed = (h as u64 - 1) * step + row_bytes;
    if step < row_bytes || (msg.data.len() as u64) < needed {
        return Err(ImageError::Size {
            width: w,
            height: h,
            encoding: enc.into(),
            step: msg.step,
            needed,
            got: msg.data.len(),
        });
    }
    let mut data = Vec::with_capacity(w as usize * h as usize * 3);
    for y in 0..h as usize {
        let row = &msg.data[y * step as usize..y * step as usize + row_bytes as usize];
        if channels == 3 && order == [0, 1, 2] {
            data.extend_from_slice(row);
            continue;
        }
        for px in row.chunks_exact(channels) {
            data.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
        }
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

pub fn decode_compressed(msg: &CompressedImage) -> Result<RgbImage, ImageError> {
    let err = |m: String| ImageError::Compressed {
        format: msg.format.clone(),
        message: m,
    };
    let fmt = image::guess_format(&msg.data).map_err(|e| err(e.to_string()))?;
    if !matches!(fmt, image::ImageFormat::Jpeg | image::ImageFormat::Png) {
        return Err(err(format!("{fmt:?} is not supported, only JPEG and PNG")));
    }
    // PNG's size is at a fixed place: checked before the decoder reads on to the first IDAT.
    if fmt == image::ImageFormat::Png && msg.data.len() >= 24 && &msg.data[12..16] == b"IHDR" {
        let be = |i: usize| u32::from_be_bytes(msg.data[i..i + 4].try_into().unwrap());
        check_size(be(16), be(20))?;
    }
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(&msg.data[..]), fmt);
    // No width/height limits here: the decoder reads the header and check_size refuses with
    // the image's own numbers. max_alloc bounds what the decoders buffer meanwhile.
    let mut limits = image::Limits::no_limits();
    limits.max_alloc = Some(MAX_PIXELS * 4);
    reader.limits(limits.clone());
    let mut decoder = reader.into_decoder().map_err(|e| err(e.to_string()))?;
    let (w, h) = decoder.dimensions();
    check_size(w, h)?;
    let color = decoder.color_type();
    if color.bytes_per_pixel() > color.channel_count() {
        return Err(ImageError::UnsupportedEncoding(format!("{color:?}")));
    }
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    decoder.set_limits(limits).map_err(|e| err(e.to_string()))?;
    let img = image::DynamicImage::from_decoder(decoder).map_err(|e| err(e.to_string()))?;
    let rgb = img.into_rgb8();
    Ok(RgbImage {
        width: rgb.width(),
        height: rgb.height(),
        data: rgb.into_raw(),
    })
}

/// Reads a PNG or JPEG file (KITTI `image_2`, nuScenes camera JPEGs) as RGB8.
pub fn load_file(path: &std::path::Path) -> Result<RgbImage, ImageError> {
    let data = std::fs::read(path).map_err(|e| ImageError::Compressed {
        format: path.display().to_string(),
        message: e.to_string(),
    })?;
    decode_compressed(&CompressedImage {
        header: Default::default(),
        format: path.display().to_string(),
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(encoding: &str, w: u32, h: u32, step: u32, data: Vec<u8>) -> Image {
        Image {
            header: Default::default(),
            height: h,
            width: w,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data,
        }
    }

    #[test]
    fn encodings_convert_to_rgb() {
        let bgr = decode_raw(&img("bgr8", 2, 1, 6, vec![1, 2, 3, 4, 5, 6])).unwrap();
        assert_eq!(bgr.data, vec![3, 2, 1, 6, 5, 4]);
        let mono = decode_raw(&img("mono8", 2, 2, 4, vec![9, 8, 0, 0, 7, 6, 0, 0])).unwrap();
        assert_eq!(mono.data, vec![9, 9, 9, 8, 8, 8, 7, 7, 7, 6, 6, 6]);
    }

    #[test]
    fn sixteen_bit_and_short_images_are_refused() {
        let e = decode_raw(&img("mono16", 2, 2, 4, vec![0; 8]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("mono16") && e.contains("16-bit"), "{e}");
        let e = decode_raw(&img("rgb8", 4, 4, 12, vec![0; 40]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs 48 bytes"), "{e}");
        let e = decode_raw(&img("rgb8", 100_000, 100_000, 300_000, vec![]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("exceeds the limit"), "{e}");
        let e = decode_raw(&img("yuv422_weird", 1, 1, 2, vec![0; 2]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown"), "{e}");
        let bad = CompressedImage {
            header: Default::default(),
            format: "jpeg".into(),
            data: vec![0xff, 0xd8, 0xff, 0x00, 1, 2],
        };
        assert!(decode_compressed(&bad).is_err());
    }
}
