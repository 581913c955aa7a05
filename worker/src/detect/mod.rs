//! 2D detection through ONNX Runtime: YOLOX, darknet/Ultralytics anchor heads (YOLOv3, YOLOv5)
//! and the anchor-free YOLOv8/YOLO11 layout, each with its own exact letterbox (`shared/models/MODELS.md`),
//! grid decoding, per-class NMS and tiling of wide images.

pub mod candidates;
pub mod external;
pub mod filter;
pub mod kitti;
pub mod models;
pub mod optimized;
pub mod runtime;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::session::builder::{GraphOptimizationLevel, SessionBuilder};
use ort::session::Session;
use ort::value::TensorRef;

use crate::config::{DetectorConfig, DetectorFamily, Tiling};
use crate::input::image::RgbImage;

/// A detection in original-image pixels.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Detection {
    pub class_id: usize,
    pub score: f32,
    /// x1, y1, x2, y2
    pub bbox: [f32; 4],
}

#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error("ONNX Runtime library not found (looked for {looked}). Run `scripts/setup.sh`, which fetches onnxruntime==1.32.0 from PyPI into .ort/, `pip install onnxruntime` (>= 1.22) for the python3 on PATH, or set ORT_DYLIB_PATH to libonnxruntime.so")]
    RuntimeNotFound { looked: String },
    #[error("cannot load ONNX Runtime from {path}: {message}")]
    RuntimeLoad { path: PathBuf, message: String },
    #[error("cannot load model {path}: {message}")]
    Model { path: PathBuf, message: String },
    #[error("model {path}: unsupported layout: {message}")]
    ModelLayout { path: PathBuf, message: String },
    #[error("cannot read class names {path}: {message}")]
    ClassNames { path: PathBuf, message: String },
    #[error("inference failed: {0}")]
    Run(String),
}

/// The 80 COCO class names in model order (YOLOX and darknet order).
pub const COCO_CLASSES: [&str; 80] = [
    "person",
    "bicycle",
    "car",
    "motorcycle",
    "airplane",
    "bus",
    "train",
    "truck",
    "boat",
    "traffic light",
    "fire hydrant",
    "stop sign",
    "parking meter",
    "bench",
    "bird",
    "cat",
    "dog",
    "horse",
    "sheep",
    "cow",
    "elephant",
    "bear",
    "zebra",
    "giraffe",
    "backpack",
    "umbrella",
    "handbag",
    "tie",
    "suitcase",
    "frisbee",
    "skis",
    "snowboard",
    "sports ball",
    "kite",
    "baseball bat",
    "baseball glove",
    "skateboard",
    "surfboard",
    "tennis racket",
    "bottle",
    "wine glass",
    "cup",
    "fork",
    "knife",
    "spoon",
    "bowl",
    "banana",
    "apple",
    "sandwich",
    "orange",
    "broccoli",
    "carrot",
    "hot dog",
    "pizza",
    "donut",
    "cake",
    "chair",
    "couch",
    "potted plant",
    "bed",
    "dining table",
    "toilet",
    "tv",
    "laptop",
    "mouse",
    "remote",
    "keyboard",
    "cell phone",
    "microwave",
    "oven",
    "toaster",
    "sink",
    "refrigerator",
    "book",
    "clock",
    "vase",
    "scissors",
    "teddy bear",
    "hair drier",
    "toothbrush",
];

static RUNTIME: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
static RUNTIME_AT: OnceLock<runtime::Located> = OnceLock::new();

/// Loads ONNX Runtime once per process (found by [`runtime::locate`]). Later calls return the
/// first outcome.
pub fn init_runtime(
    explicit: Option<&Path>,
) -> Result<&'static ort::environment::Environment, DetectError> {
    if let Some(Ok(env)) = RUNTIME.get() {
        return Ok(env);
    }
    let found = runtime::locate(explicit)?;
    let res = RUNTIME.get_or_init(|| {
        let _ = RUNTIME_AT.set(found.clone());
        ort::init_from(&found.path)
            .map_err(|e| e.to_string())?
            .with_name("lidarlabel")
            .build()
            .map_err(|e| e.to_string())
    });
    match res {
        Ok(env) => Ok(env),
        Err(message) => Err(DetectError::RuntimeLoad {
            path: RUNTIME_AT.get().map_or(found.path, |l| l.path.clone()),
            message: message.clone(),
        }),
    }
}

/// The ONNX Runtime this process loaded: where, how it was found, and its build's version
/// (`git-branch=rel-1.32.0, …` as the library reports it).
pub fn loaded_runtime() -> Option<(runtime::Located, String)> {
    match RUNTIME.get() {
        Some(Ok(_)) => RUNTIME_AT
            .get()
            .map(|l| (l.clone(), ort::info().to_string())),
        _ => None,
    }
}

/// [`resize_bilinear_into`] into a buffer of its own.
#[cfg(test)]
fn resize_bilinear(img: &RgbImage, src: [u32; 4], nw: u32, nh: u32) -> Vec<u8> {
    let mut out = vec![0u8; nw as usize * 3 * nh as usize];
    resize_bilinear_into(img, src, nw, nh, &mut out, nw as usize * 3);
    out
}

/// Resizes the `src` region (x, y, w, h) of `img` to `nw × nh` with bilinear interpolation on
/// half-pixel centres and no antialiasing (OpenCV `INTER_LINEAR`), exactly as MODELS.md states,
/// into the rows of `out`, `out_stride` bytes apart (a letterbox canvas's content, with no
/// copy of its own).
fn resize_bilinear_into(
    img: &RgbImage,
    src: [u32; 4],
    nw: u32,
    nh: u32,
    out: &mut [u8],
    out_stride: usize,
) {
    let n = nw as usize;
    let mut rows = out.chunks_mut(out_stride);
    resize_rows(img, src, nw, nh, &mut |_, planes| {
        if let Some(o) = rows.next() {
            let (r, rest) = planes.split_at(n);
            let (g, b) = rest.split_at(n);
            // Whole numbers in [0, 255]: exact as bytes.
            for (((o, &r), &g), &b) in o[..n * 3].chunks_exact_mut(3).zip(r).zip(g).zip(b) {
                o.copy_from_slice(&[r as u8, g as u8, b as u8]);
            }
        }
    });
}

/// The resize of [`resize_bilinear_into`], handing each output row to `emit` with its index,
/// as three planes of `nw` values (R, then G, then B), whole numbers in [0, 255] as `f32`: a
/// tensor copies each plane as it is, and only a canvas interleaves them and makes bytes. The
/// conversion to float runs here, in the AVX2 copy, rather than in the baseline-compiled
/// callback.
fn resize_rows(
    img: &RgbImage,
    src: [u32; 4],
    nw: u32,
    nh: u32,
    emit: &mut dyn FnMut(usize, &[f32]),
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, the only feature the function is compiled for.
        return unsafe { resize_rows_avx2(img, src, nw, nh, emit) };
    }
    resize_rows_body(img, src, nw, nh, emit)
}

/// [`resize_rows_body`] compiled for AVX2: twice as many lanes for the float64 arithmetic,
/// the same operations in the same order (no fused multiply-add), so the same bytes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn resize_rows_avx2(
    img: &RgbImage,
    src: [u32; 4],
    nw: u32,
    nh: u32,
    emit: &mut dyn FnMut(usize, &[f32]),
) {
    resize_rows_body(img, src, nw, nh, emit)
}

/// One source row `r` (RGB) interpolated along x at the taps `xt` (the index of a tap's left
/// pixel's first value in `r`, and its weight) into `buf`, as three planes of `xt.len()`
/// values (R, G, B). `wide` is scratch of `r`'s length + 3, the row as float64 followed by
/// three zeros: a tap's right pixel is always the next three values. Where the rule clamps
/// the right tap to the last pixel, the weight is 0 (the position itself is clamped to that
/// pixel), so `a + (0 - a) * 0` is `a`, as the rule's `a + (a - a) * 0` is. A function, not a
/// closure, so that it inlines into the AVX2 copy of its caller.
#[inline(always)]
fn hrow_into(r: &[u8], wide: &mut [f64], xt: &[(usize, f64)], buf: &mut [f64]) {
    for (d, &v) in wide.iter_mut().zip(r) {
        *d = v as f64;
    }
    let (o0, rest) = buf.split_at_mut(xt.len());
    let (o1, o2) = rest.split_at_mut(xt.len());
    for (((o0, o1), o2), &(i, fx)) in o0.iter_mut().zip(o1).zip(o2).zip(xt) {
        // One fixed-size array: one bounds check per pixel, not one per value.
        let p: [f64; 6] = wide[i..i + 6].try_into().unwrap_or_default();
        *o0 = p[0] + (p[3] - p[0]) * fx;
        *o1 = p[1] + (p[4] - p[1]) * fx;
        *o2 = p[2] + (p[5] - p[2]) * fx;
    }
}

#[inline(always)]
fn resize_rows_body(
    img: &RgbImage,
    src: [u32; 4],
    nw: u32,
    nh: u32,
    emit: &mut dyn FnMut(usize, &[f32]),
) {
    let [ox, oy, w, h] = src;
    let taps = |n_out: u32, n_in: u32| -> Vec<(usize, usize, f64)> {
        (0..n_out)
            .map(|x| {
                let s = ((x as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5)
                    .clamp(0.0, (n_in - 1) as f64);
                let x0 = s.floor() as usize;
                let x1 = (x0 + 1).min(n_in as usize - 1);
                (x0, x1, s - x0 as f64)
            })
            .collect()
    };
    // Right taps are the left ones + 1, but on the last pixel, where the weight is 0
    // (`hrow_into`).
    let xt = taps(nw, w);
    debug_assert!(xt
        .iter()
        .all(|&(x0, x1, fx)| x1 == x0 + 1 || (x1 == x0 && fx == 0.0)));
    let xt: Vec<(usize, f64)> = xt.into_iter().map(|(x0, _, fx)| (x0 * 3, fx)).collect();
    let yt = taps(nh, h);
    let stride = img.width as usize * 3;
    let row_len = nw as usize * 3;
    // Horizontally interpolated source rows, cached: neighbouring output rows share them.
    let mut cache: [(usize, Vec<f64>); 2] = [
        (usize::MAX, vec![0.0; row_len]),
        (usize::MAX, vec![0.0; row_len]),
    ];
    // A source row as float64 (exact), converted once in one vectorised pass rather than at
    // each of its two taps; three zeros after it (`hrow_into`).
    let mut wide = vec![0f64; w as usize * 3 + 3];
    let src_row = |y: usize| {
        let base = (oy as usize + y) * stride + ox as usize * 3;
        &img.data[base..base + w as usize * 3]
    };
    let mut row = vec![0f32; row_len];
    for (y, &(y0, y1, fy)) in yt.iter().enumerate() {
        if cache[0].0 != y0 {
            if cache[1].0 == y0 {
                cache.swap(0, 1);
            } else {
                hrow_into(src_row(y0), &mut wide, &xt, &mut cache[0].1);
                cache[0].0 = y0;
            }
        }
        if cache[1].0 != y1 {
            let [c0, c1] = &mut cache;
            if c0.0 == y1 {
                c1.1.copy_from_slice(&c0.1);
            } else {
                hrow_into(src_row(y1), &mut wide, &xt, &mut c1.1);
            }
            c1.0 = y1;
        }
        let (r0, r1) = (&cache[0].1, &cache[1].1);
        for ((o, a), b) in row.iter_mut().zip(r0).zip(r1) {
            let v = a + (b - a) * fy + 0.5;
            // SAFETY: a and b lie in [0, 255] and fy in [0, 1), so v lies in [0.5, 255.5]
            // (rounding is monotonic: a + (b - a) * fy stays between a and b), and v
            // truncated is floor(v + 0.5) of the rule. A plain `as` cast would saturate and
            // test for NaN one value at a time; this one vectorises.
            *o = unsafe { v.to_int_unchecked::<i32>() } as f32;
        }
        emit(y, &row);
    }
}

/// How a family turns an image into its input tensor (MODELS.md's table).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Preprocess {
    /// Channel planes in BGR order (YOLOX) rather than RGB.
    pub bgr: bool,
    /// Content centred in the canvas (darknet, Ultralytics) rather than at the top left.
    pub centred: bool,
    pub pad: u8,
    /// Values divided by 255 rather than 0..255.
    pub unit: bool,
}

impl Preprocess {
    pub const YOLOX: Preprocess = Preprocess {
        bgr: true,
        centred: false,
        pad: 114,
        unit: false,
    };
    /// Darknet: RGB, centred, pad 128, /255 (MODELS.md's YOLOv3-tiny column).
    pub const DARKNET: Preprocess = Preprocess {
        bgr: false,
        centred: true,
        pad: 128,
        unit: true,
    };
    /// Ultralytics' `LetterBox`: RGB, centred, pad 114, /255.
    pub const ULTRALYTICS: Preprocess = Preprocess {
        bgr: false,
        centred: true,
        pad: 114,
        unit: true,
    };

    pub fn of(family: DetectorFamily) -> Preprocess {
        match family {
            DetectorFamily::Auto | DetectorFamily::Yolox => Preprocess::YOLOX,
            DetectorFamily::Yolov3 => Preprocess::DARKNET,
            DetectorFamily::Yolov5 | DetectorFamily::Yolov8 => Preprocess::ULTRALYTICS,
        }
    }
}

/// A letterbox canvas: RGB bytes `size × size`, the resized content at (`dx`, `dy`), padded;
/// `scale` maps canvas pixels back to source pixels (`src = (canvas - d) / scale`).
pub struct Letterbox {
    pub rgb: Vec<u8>,
    pub scale: f64,
    pub size: u32,
    pub dx: u32,
    pub dy: u32,
}

/// The content size and offset of a `w × h` region in a `size` canvas.
fn placement(w: u32, h: u32, size: u32, pre: &Preprocess) -> (f64, u32, u32, u32, u32) {
    let r = (size as f64 / w as f64).min(size as f64 / h as f64);
    let nw = ((w as f64 * r).floor() as u32).clamp(1, size);
    let nh = ((h as f64 * r).floor() as u32).clamp(1, size);
    let (dx, dy) = if pre.centred {
        ((size - nw) / 2, (size - nh) / 2)
    } else {
        (0, 0)
    };
    (r, nw, nh, dx, dy)
}

/// The YOLOX letterbox (top left, pad 114).
pub fn letterbox(img: &RgbImage, region: [u32; 4], size: u32) -> Letterbox {
    letterbox_with(img, region, size, &Preprocess::YOLOX)
}

pub fn letterbox_with(img: &RgbImage, region: [u32; 4], size: u32, pre: &Preprocess) -> Letterbox {
    letterbox_reusing(img, region, size, pre, Vec::new())
}

/// [`letterbox_with`] into `rgb`'s memory: a detector's canvases are the same size every sweep.
fn letterbox_reusing(
    img: &RgbImage,
    region: [u32; 4],
    size: u32,
    pre: &Preprocess,
    mut rgb: Vec<u8>,
) -> Letterbox {
    let (r, nw, nh, dx, dy) = placement(region[2], region[3], size, pre);
    let stride = size as usize * 3;
    rgb.clear();
    rgb.resize(stride * size as usize, pre.pad);
    let first = dy as usize * stride + dx as usize * 3;
    resize_bilinear_into(img, region, nw, nh, &mut rgb[first..], stride);
    Letterbox {
        rgb,
        scale: r,
        size,
        dx,
        dy,
    }
}

/// Appends a canvas to an NCHW float tensor buffer as `pre` says.
pub fn push_planes(rgb: &[u8], size: u32, pre: &Preprocess, out: &mut Vec<f32>) {
    let n = size as usize * size as usize;
    let pixels = rgb[..n * 3].chunks_exact(3);
    let order = if pre.bgr { [2usize, 1, 0] } else { [0, 1, 2] };
    for c in order {
        if pre.unit {
            // Division, not multiplication by 1/255: the reference inputs are `x / 255`.
            out.extend(pixels.clone().map(|p| p[c] as f32 / 255.0));
        } else {
            out.extend(pixels.clone().map(|p| p[c] as f32));
        }
    }
}

/// The letterbox of `region` straight into the three planes of one tensor image (`planes`,
/// `3 × size × size`): what [`letterbox_with`] and then [`push_planes`] give, with no canvas
/// between them. Returns the placement `(scale, dx, dy)`.
pub fn letterbox_planes(
    img: &RgbImage,
    region: [u32; 4],
    size: u32,
    pre: &Preprocess,
    planes: &mut [f32],
) -> (f64, u32, u32) {
    let (r, nw, nh, dx, dy) = placement(region[2], region[3], size, pre);
    let n = size as usize * size as usize;
    let pad = if pre.unit {
        pre.pad as f32 / 255.0
    } else {
        pre.pad as f32
    };
    let order = if pre.bgr { [2usize, 1, 0] } else { [0, 1, 2] };
    let (size, dx, dy) = (size as usize, dx as usize, dy as usize);
    let (width, height) = (nw as usize, nh as usize);
    // Padding only where no content goes: the content rows are written whole below.
    for k in 0..3 {
        let plane = &mut planes[k * n..(k + 1) * n];
        plane[..dy * size].fill(pad);
        plane[(dy + height) * size..].fill(pad);
    }
    let (p0, rest) = planes.split_at_mut(n);
    let (p1, p2) = rest.split_at_mut(n);
    let mut planes = [p0, p1, &mut p2[..n]];
    resize_rows(img, region, nw, nh, &mut |y, row| {
        let line = (dy + y) * size;
        for (k, p) in planes.iter_mut().enumerate() {
            let line = &mut p[line..line + size];
            line[..dx].fill(pad);
            line[dx + width..].fill(pad);
            let content = &mut line[dx..dx + width];
            let values = &row[order[k] * width..(order[k] + 1) * width];
            // The same arithmetic as `push_planes` (a byte as f32 is the same whole number), so
            // the same floats.
            if pre.unit {
                for (d, &v) in content.iter_mut().zip(values) {
                    *d = v / 255.0;
                }
            } else {
                content.copy_from_slice(values);
            }
        }
    });
    (r, dx as u32, dy as u32)
}

/// A candidate in canvas pixels, before NMS.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    pub class_id: usize,
    pub score: f32,
    pub bbox: [f32; 4],
}

fn centre_box(cx: f32, cy: f32, w: f32, h: f32) -> [f32; 4] {
    [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0]
}

fn argmax(v: impl Iterator<Item = f32>) -> (usize, f32) {
    let (mut best_c, mut best) = (0usize, f32::NEG_INFINITY);
    for (c, p) in v.enumerate() {
        if p > best {
            best = p;
            best_c = c;
        }
    }
    (best_c, best)
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Decodes one image's YOLOX output `[rows, 5 + classes]` (objectness and class scores already
/// sigmoid-ed in the graph) into candidates with score strictly above `threshold`.
pub fn decode_yolox(out: &[f32], size: u32, classes: usize, threshold: f32) -> Vec<Candidate> {
    let cols = 5 + classes;
    let mut cands = Vec::new();
    let mut row = 0usize;
    for stride in [8u32, 16, 32] {
        let n = size / stride;
        for gy in 0..n {
            for gx in 0..n {
                let r = &out[row * cols..(row + 1) * cols];
                row += 1;
                let obj = r[4];
                if obj <= threshold {
                    continue; // score = obj * cls <= obj
                }
                let (mut best, mut best_c) = (0f32, 0usize);
                for (c, &p) in r[5..].iter().enumerate() {
                    if p > best {
                        best = p;
                        best_c = c;
                    }
                }
                let score = obj * best;
                if score <= threshold {
                    continue;
                }
                let s = stride as f32;
                let cx = (r[0] + gx as f32) * s;
                let cy = (r[1] + gy as f32) * s;
                let w = r[2].exp() * s;
                let h = r[3].exp() * s;
                cands.push(Candidate {
                    class_id: best_c,
                    score,
                    bbox: centre_box(cx, cy, w, h),
                });
            }
        }
    }
    cands
}

/// Decodes Ultralytics' exported YOLOv5 output `[rows, 5 + classes]`: boxes already decoded
/// (centre and size in input pixels), objectness and class scores already sigmoid-ed.
pub fn decode_yolov5_exported(out: &[f32], classes: usize, threshold: f32) -> Vec<Candidate> {
    let mut cands = Vec::new();
    for r in out.chunks_exact(5 + classes) {
        if r[4] <= threshold {
            continue;
        }
        let (c, best) = argmax(r[5..].iter().copied());
        let score = r[4] * best;
        if score > threshold {
            cands.push(Candidate {
                class_id: c,
                score,
                bbox: centre_box(r[0], r[1], r[2], r[3]),
            });
        }
    }
    cands
}

/// Decodes the Ultralytics YOLOv8 / YOLO11 layout `[4 + classes, n]` (channel-major): centre
/// and size in input pixels, then the class scores (sigmoid-ed in the graph), no objectness.
pub fn decode_yolov8(out: &[f32], classes: usize, n: usize, threshold: f32) -> Vec<Candidate> {
    let mut cands = Vec::new();
    if out.len() != (4 + classes) * n {
        return cands;
    }
    let at = |k: usize, i: usize| out[k * n + i];
    for i in 0..n {
        let (c, score) = argmax((0..classes).map(|k| at(4 + k, i)));
        if score > threshold {
            cands.push(Candidate {
                class_id: c,
                score,
                bbox: centre_box(at(0, i), at(1, i), at(2, i), at(3, i)),
            });
        }
    }
    cands
}

/// One output of an anchor-based model: a grid of cells, each predicting one box per anchor.
#[derive(Debug, Clone, PartialEq)]
pub struct AnchorHead {
    pub stride: u32,
    /// Rows and columns of the grid.
    pub grid: (usize, usize),
    /// (w, h) in input pixels.
    pub anchors: Vec<[f32; 2]>,
    /// `[1, anchors, H, W, 5 + classes]` (Ultralytics) rather than darknet's
    /// `[1, anchors × (5 + classes), H, W]`.
    pub channels_last: bool,
}

/// Decodes the raw logits of anchor heads (one slice per head): darknet's
/// `(σ(t) + g) · stride`, `exp(t) · anchor`, or with `yolov5` Ultralytics'
/// `(2σ(t) − 0.5 + g) · stride`, `(2σ(t))² · anchor`; score = σ(obj) · σ(cls).
pub fn decode_anchor_heads(
    outs: &[&[f32]],
    heads: &[AnchorHead],
    classes: usize,
    yolov5: bool,
    threshold: f32,
) -> Vec<Candidate> {
    let per = 5 + classes;
    let mut cands = Vec::new();
    for (out, h) in outs.iter().zip(heads) {
        let (gh, gw) = h.grid;
        let n = gh * gw;
        if out.len() != h.anchors.len() * per * n {
            continue;
        }
        let at = |a: usize, k: usize, cell: usize| {
            if h.channels_last {
                out[(a * n + cell) * per + k]
            } else {
                out[(a * per + k) * n + cell]
            }
        };
        let s = h.stride as f32;
        for (a, anchor) in h.anchors.iter().enumerate() {
            for cell in 0..n {
                let obj = sigmoid(at(a, 4, cell));
                if obj <= threshold {
                    continue;
                }
                // σ is monotonic: the best logit is the best probability.
                let (c, logit) = argmax((0..classes).map(|k| at(a, 5 + k, cell)));
                let score = obj * sigmoid(logit);
                if score <= threshold {
                    continue;
                }
                let (gx, gy) = ((cell % gw) as f32, (cell / gw) as f32);
                let (tx, ty, tw, th) = (
                    at(a, 0, cell),
                    at(a, 1, cell),
                    at(a, 2, cell),
                    at(a, 3, cell),
                );
                let (cx, cy, w, hh) = if yolov5 {
                    (
                        (sigmoid(tx) * 2.0 - 0.5 + gx) * s,
                        (sigmoid(ty) * 2.0 - 0.5 + gy) * s,
                        (sigmoid(tw) * 2.0).powi(2) * anchor[0],
                        (sigmoid(th) * 2.0).powi(2) * anchor[1],
                    )
                } else {
                    (
                        (sigmoid(tx) + gx) * s,
                        (sigmoid(ty) + gy) * s,
                        tw.exp() * anchor[0],
                        th.exp() * anchor[1],
                    )
                };
                cands.push(Candidate {
                    class_id: c,
                    score,
                    bbox: centre_box(cx, cy, w, hh),
                });
            }
        }
    }
    cands
}

/// What a model's outputs are, resolved from its family and output shapes.
#[derive(Debug, Clone, PartialEq)]
pub enum Head {
    Yolox {
        classes: usize,
    },
    /// Ultralytics' exported YOLOv5 (boxes decoded in the graph).
    Yolov5Exported {
        classes: usize,
    },
    Yolov8 {
        classes: usize,
        boxes: usize,
    },
    /// Raw anchor heads, one per output, in output order.
    Anchors {
        yolov5: bool,
        classes: usize,
        heads: Vec<AnchorHead>,
    },
}

impl Head {
    pub fn family(&self) -> DetectorFamily {
        match self {
            Head::Yolox { .. } => DetectorFamily::Yolox,
            Head::Yolov5Exported { .. } => DetectorFamily::Yolov5,
            Head::Yolov8 { .. } => DetectorFamily::Yolov8,
            Head::Anchors { yolov5: true, .. } => DetectorFamily::Yolov5,
            Head::Anchors { yolov5: false, .. } => DetectorFamily::Yolov3,
        }
    }

    pub fn classes(&self) -> usize {
        match self {
            Head::Yolox { classes }
            | Head::Yolov5Exported { classes }
            | Head::Yolov8 { classes, .. }
            | Head::Anchors { classes, .. } => *classes,
        }
    }

    /// Candidates of one canvas (its outputs in model order) above `threshold`.
    pub fn decode(&self, outs: &[&[f32]], size: u32, threshold: f32) -> Vec<Candidate> {
        match self {
            Head::Yolox { classes } => {
                let rows = grid_cells(size) as usize;
                if outs[0].len() != rows * (5 + classes) {
                    return Vec::new();
                }
                decode_yolox(outs[0], size, *classes, threshold)
            }
            Head::Yolov5Exported { classes } => {
                decode_yolov5_exported(outs[0], *classes, threshold)
            }
            Head::Yolov8 { classes, boxes } => decode_yolov8(outs[0], *classes, *boxes, threshold),
            Head::Anchors {
                yolov5,
                classes,
                heads,
            } => decode_anchor_heads(outs, heads, *classes, *yolov5, threshold),
        }
    }
}

/// Cells of the stride 8, 16 and 32 grids of a `size` input (3549 for 416).
pub fn grid_cells(size: u32) -> i64 {
    [8i64, 16, 32]
        .iter()
        .map(|s| (size as i64 / s).pow(2))
        .sum()
}

/// The darknet / Ultralytics default anchors of a head, by the number of heads and stride:
/// YOLOv3-tiny's two heads as MODELS.md gives them (anchors 1, 2, 3 at stride 16), and the
/// three-head anchors that YOLOv3 and YOLOv5 share.
pub fn default_anchors(heads: usize, stride: u32) -> Option<Vec<[f32; 2]>> {
    let a: &[[f32; 2]] = match (heads, stride) {
        (2, 32) => &[[81.0, 82.0], [135.0, 169.0], [344.0, 319.0]],
        (2, 16) => &[[23.0, 27.0], [37.0, 58.0], [81.0, 82.0]],
        (3, 8) => &[[10.0, 13.0], [16.0, 30.0], [33.0, 23.0]],
        (3, 16) => &[[30.0, 61.0], [62.0, 45.0], [59.0, 119.0]],
        (3, 32) => &[[116.0, 90.0], [156.0, 198.0], [373.0, 326.0]],
        _ => return None,
    };
    Some(a.to_vec())
}

/// Resolves what a model's outputs are from the configured family and the output shapes
/// (batch dimension first, any value). `Auto` decides only where the shapes are unambiguous:
/// one `[N, 5 + C]` output with N the stride 8/16/32 cells is YOLOX, with 3 × that many it is
/// an exported YOLOv5, one `[4 + C, N]` output with N those cells is YOLOv8; rank-4 heads are
/// darknet (YOLOv3) and rank-5 heads Ultralytics (YOLOv5).
pub fn resolve_head(
    family: DetectorFamily,
    size: u32,
    shapes: &[Vec<i64>],
    anchors: Option<&[Vec<[f32; 2]>]>,
) -> Result<Head, String> {
    use DetectorFamily as F;
    let grid = grid_cells(size);
    let single = match shapes {
        [s] if s.len() == 3 => Some((s[1], s[2])),
        _ => None,
    };
    let heads = !shapes.is_empty() && shapes.iter().all(|s| s.len() == 4 || s.len() == 5);
    let family = match family {
        F::Auto => match single {
            Some((a, b)) if a == grid && b > 5 => F::Yolox,
            Some((a, b)) if a == 3 * grid && b > 5 => F::Yolov5,
            Some((a, b)) if b == grid && a > 4 => F::Yolov8,
            _ if heads && shapes.iter().all(|s| s.len() == 4) => F::Yolov3,
            _ if heads && shapes.iter().all(|s| s.len() == 5) => F::Yolov5,
            _ => {
                return Err(format!(
                    "cannot tell the detector family from the output shapes {shapes:?} (input {size}); set detector.family"
                ))
            }
        },
        f => f,
    };
    let c = |v: i64, minus: i64| usize::try_from(v - minus).ok().filter(|c| *c > 0);
    match (family, single) {
        (F::Yolox, Some((a, b))) if a == grid => match c(b, 5) {
            Some(classes) => Ok(Head::Yolox { classes }),
            None => Err(format!("a YOLOX output needs 5 + classes columns, not {b}")),
        },
        (F::Yolox, _) => Err(format!(
            "a YOLOX model has one output [1, {grid}, 5 + classes] for input {size}; this one has {shapes:?}"
        )),
        (F::Yolov8, Some((a, b))) if b > 0 => match c(a, 4) {
            Some(classes) => Ok(Head::Yolov8 {
                classes,
                boxes: b as usize,
            }),
            None => Err(format!("a YOLOv8 output needs 4 + classes rows, not {a}")),
        },
        (F::Yolov8, _) => Err(format!(
            "a YOLOv8 model has one output [1, 4 + classes, N]; this one has {shapes:?}"
        )),
        (F::Yolov5, Some((a, b))) if a > 0 => match c(b, 5) {
            Some(classes) => Ok(Head::Yolov5Exported { classes }),
            None => Err(format!("a YOLOv5 output needs 5 + classes columns, not {b}")),
        },
        (F::Yolov3 | F::Yolov5, _) if heads => {
            anchor_heads(family == F::Yolov5, size, shapes, anchors)
        }
        (f, _) => Err(format!(
            "a {f:?} model has anchor heads [1, anchors × (5 + classes), H, W]; this one has outputs {shapes:?}"
        )),
    }
}

fn anchor_heads(
    yolov5: bool,
    size: u32,
    shapes: &[Vec<i64>],
    anchors: Option<&[Vec<[f32; 2]>]>,
) -> Result<Head, String> {
    if let Some(a) = anchors {
        if a.len() != shapes.len() {
            return Err(format!(
                "detector.anchors has {} lists but the model has {} outputs",
                a.len(),
                shapes.len()
            ));
        }
    }
    let mut heads = Vec::new();
    let mut classes = None;
    for (i, s) in shapes.iter().enumerate() {
        let (h, w) = (s[2], s[3]);
        if h <= 0 || w <= 0 || size as i64 % w != 0 || size as i64 % h != 0 || h != w {
            return Err(format!(
                "output {i} {s:?}: a {h}x{w} grid does not divide the {size}x{size} input"
            ));
        }
        let stride = (size as i64 / w) as u32;
        let list = match anchors {
            Some(a) => a[i].clone(),
            None => default_anchors(shapes.len(), stride).ok_or_else(|| {
                format!(
                    "no default anchors for {} heads at stride {stride}: set detector.anchors",
                    shapes.len()
                )
            })?,
        };
        let na = list.len() as i64;
        let per = if s.len() == 4 {
            if s[1] <= 0 || s[1] % na != 0 {
                return Err(format!(
                    "output {i} {s:?}: {} channels are not {na} anchors × (5 + classes)",
                    s[1]
                ));
            }
            s[1] / na
        } else {
            if s[1] != na {
                return Err(format!("output {i} {s:?}: {} anchors, not {na}", s[1]));
            }
            s[4]
        };
        let k = usize::try_from(per - 5)
            .ok()
            .filter(|k| *k > 0)
            .ok_or_else(|| format!("output {i} {s:?}: no class channels"))?;
        if classes.is_some_and(|c| c != k) {
            return Err(format!(
                "output {i} {s:?}: {k} classes, unlike the other heads"
            ));
        }
        classes = Some(k);
        heads.push(AnchorHead {
            stride,
            grid: (h as usize, w as usize),
            anchors: list,
            channels_last: s.len() == 5,
        });
    }
    Ok(Head::Anchors {
        yolov5,
        classes: classes.unwrap_or(0),
        heads,
    })
}

/// Class names from a model's `names` metadata as Ultralytics writes it (a Python dict
/// `{0: 'person', 1: 'bicycle', ...}`) or as a JSON list of strings.
pub fn parse_names_metadata(s: &str) -> Result<Vec<String>, String> {
    let s = s.trim();
    if s.starts_with('[') {
        return serde_json::from_str::<Vec<String>>(s).map_err(|e| e.to_string());
    }
    let body = s
        .strip_prefix('{')
        .and_then(|b| b.strip_suffix('}'))
        .ok_or_else(|| format!("'{s}' is neither {{id: 'name', ...}} nor a JSON list"))?;
    let mut chars = body.chars().peekable();
    let mut entries: Vec<(usize, String)> = Vec::new();
    loop {
        while chars.peek().is_some_and(|c| c.is_whitespace()) {
            chars.next();
        }
        if chars.peek().is_none() {
            break;
        }
        let mut key = String::new();
        while let Some(c) = chars.peek().copied().filter(|c| c.is_ascii_digit()) {
            key.push(c);
            chars.next();
        }
        let id: usize = key.parse().map_err(|_| {
            format!(
                "expected a class id at '{}'",
                chars.clone().collect::<String>()
            )
        })?;
        while chars.peek().is_some_and(|c| c.is_whitespace()) {
            chars.next();
        }
        if chars.next() != Some(':') {
            return Err(format!("expected ':' after class id {id}"));
        }
        while chars.peek().is_some_and(|c| c.is_whitespace()) {
            chars.next();
        }
        let quote = match chars.next() {
            Some(q @ ('\'' | '"')) => q,
            _ => return Err(format!("expected a quoted name for class id {id}")),
        };
        let mut name = String::new();
        loop {
            match chars.next() {
                Some('\\') => match chars.next() {
                    Some(c) => name.push(c),
                    None => return Err(format!("unterminated name of class id {id}")),
                },
                Some(c) if c == quote => break,
                Some(c) => name.push(c),
                None => return Err(format!("unterminated name of class id {id}")),
            }
        }
        entries.push((id, name));
        while chars.peek().is_some_and(|c| c.is_whitespace()) {
            chars.next();
        }
        match chars.next() {
            Some(',') | None => {}
            Some(c) => return Err(format!("expected ',' after class id {id}, found '{c}'")),
        }
    }
    entries.sort_by_key(|e| e.0);
    for (i, (id, _)) in entries.iter().enumerate() {
        if *id != i {
            return Err(format!(
                "class ids are not 0..{}: {id} at {i}",
                entries.len()
            ));
        }
    }
    Ok(entries.into_iter().map(|e| e.1).collect())
}

pub fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if ua <= 0.0 {
        0.0
    } else {
        inter / ua
    }
}

/// Greedy per-class NMS; returns detections sorted by descending score.
pub fn nms_per_class(mut dets: Vec<Detection>, iou_threshold: f32) -> Vec<Detection> {
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Detection> = Vec::new();
    for d in dets {
        if kept
            .iter()
            .any(|k| k.class_id == d.class_id && iou(&k.bbox, &d.bbox) > iou_threshold)
        {
            continue;
        }
        kept.push(d);
    }
    kept
}

/// The most tiles of one image (the full pass comes on top).
pub const MAX_TILES: usize = 16;

/// The passes a frame is detected with: regions (x, y, w, h) of the original image, and
/// whether a side of the region lies inside the image (a box touching it may be cut off).
///
/// `auto` tiles a wide image (aspect over `tile_aspect`) into squares of its height, and an
/// image the input would shrink more than `max_shrink` times into squares of `input_size ×
/// max_shrink`, in rows and columns overlapping by `tile_overlap`; the full image is the last
/// pass either way, for objects larger than a tile.
pub fn passes(width: u32, height: u32, cfg: &DetectorConfig) -> Vec<[u32; 4]> {
    let full = [0, 0, width, height];
    let shrink = width.max(height) as f32 / cfg.input_size as f32;
    let by_scale = cfg.max_shrink.is_some_and(|m| shrink > m);
    let tile = match cfg.tiling {
        Tiling::Off => false,
        Tiling::On => width > height || by_scale,
        Tiling::Auto => width as f32 / height as f32 > cfg.tile_aspect || by_scale,
    };
    if !tile {
        return vec![full];
    }
    let mut s = width.min(height);
    if let Some(m) = cfg.max_shrink {
        s = s.min((cfg.input_size as f32 * m) as u32).max(1);
    }
    // Tile origins along a side of `len` for tiles of `t`: evenly spread, the first at 0 and
    // the last at the end.
    let starts = |len: u32, t: u32| -> Vec<u32> {
        if len <= t {
            return vec![0];
        }
        let usable = (t as f64 * (1.0 - cfg.tile_overlap as f64)).max(1.0);
        let n = (((len - t) as f64 / usable).ceil() as u32 + 1).max(2);
        let step = (len - t) as f64 / (n - 1) as f64;
        (0..n).map(|i| (i as f64 * step).round() as u32).collect()
    };
    // However large or thin the image (16384 a side at most), at most MAX_TILES passes: the
    // tiles grow (the input shrinks them more) until they fit, clipped to the image.
    let (xs, ys, tw, th) = loop {
        let (tw, th) = (s.min(width), s.min(height));
        let (xs, ys) = (starts(width, tw), starts(height, th));
        if xs.len() * ys.len() <= MAX_TILES || (tw == width && th == height) {
            break (xs, ys, tw, th);
        }
        s = s.saturating_add(s.div_ceil(4));
    };
    let mut out: Vec<[u32; 4]> = ys
        .iter()
        .flat_map(|&y| xs.iter().map(move |&x| [x, y, tw, th]))
        .collect();
    out.push(full);
    out
}

/// Maps a box of a canvas (letterboxed with `lb` = (scale, dx, dy) from `region` of an
/// `img`-sized image) back to image pixels, clipped; `None` when it is empty or touches a side
/// of the region that lies inside the image: a cut-off object, which another tile or the full
/// pass sees whole.
pub fn to_source(
    bbox: &[f32; 4],
    lb: (f64, u32, u32),
    region: [u32; 4],
    img: (u32, u32),
) -> Option<[f32; 4]> {
    let (scale, dx, dy) = lb;
    let (w, h) = (img.0 as f32, img.1 as f32);
    let [ox, oy, rw, rh] = region;
    let margin = 2.0;
    let s = scale as f32;
    let (dx, dy) = (dx as f32, dy as f32);
    let (x1, y1) = ((bbox[0] - dx) / s, (bbox[1] - dy) / s);
    let (x2, y2) = ((bbox[2] - dx) / s, (bbox[3] - dy) / s);
    if (ox > 0 && x1 <= margin)
        || (ox + rw < img.0 && x2 >= rw as f32 - margin)
        || (oy > 0 && y1 <= margin)
        || (oy + rh < img.1 && y2 >= rh as f32 - margin)
    {
        return None;
    }
    let b = [
        (x1 + ox as f32).clamp(0.0, w),
        (y1 + oy as f32).clamp(0.0, h),
        (x2 + ox as f32).clamp(0.0, w),
        (y2 + oy as f32).clamp(0.0, h),
    ];
    (b[2] > b[0] && b[3] > b[1]).then_some(b)
}

/// Static dims of an input or output (`-1` where symbolic).
fn tensor_shape(t: &ort::value::ValueType) -> Option<Vec<i64>> {
    match t {
        ort::value::ValueType::Tensor { shape, .. } => Some(shape.iter().copied().collect()),
        _ => None,
    }
}

#[cfg(feature = "cuda")]
fn with_cuda(
    mut b: ort::session::builder::SessionBuilder,
) -> ort::session::builder::SessionBuilder {
    use ort::ep::ExecutionProvider;
    match ort::ep::CUDA::default().register(&mut b) {
        Ok(()) => tracing::info!("ONNX Runtime: CUDA execution provider registered"),
        Err(e) => {
            tracing::warn!("ONNX Runtime: no CUDA execution provider ({e}); detecting on the CPU")
        }
    }
    b
}

/// One detector session; not shared between threads (`Session::run` takes `&mut`).
pub struct Detector {
    session: Session,
    input: String,
    outputs: Vec<String>,
    batch_dynamic: bool,
    cfg: DetectorConfig,
    head: Head,
    pre: Preprocess,
    class_names: Vec<String>,
    /// Where the class names came from: a file, the model's metadata or the COCO default.
    names_source: String,
    keep: Vec<bool>,
    run_time: std::time::Duration,
    /// The input tensor's buffer lives as long as the detector: a fresh 10 MB for every
    /// sweep's five passes cost more in page faults than filling it.
    input_buf: Vec<f32>,
    /// The optimised graph it was loaded from, when an earlier run had kept one.
    from_cache: Option<PathBuf>,
}

/// One session call on the `count` images of `input` (NCHW, `size × size`); `each(j, outs)`
/// gets image `j`'s outputs in model order, borrowed from ONNX Runtime's. Returns what `each`
/// made of every image, and the output shapes.
#[allow(clippy::type_complexity)]
fn run_session<R>(
    session: &mut Session,
    input: &str,
    outputs: &[String],
    buf: &[f32],
    (count, size): (usize, u32),
    run_time: &mut std::time::Duration,
    mut each: impl FnMut(usize, &[&[f32]]) -> R,
) -> Result<(Vec<R>, Vec<Vec<i64>>), DetectError> {
    let shape = [count, 3, size as usize, size as usize];
    let tensor =
        TensorRef::from_array_view((shape, &buf[..count * 3 * size as usize * size as usize]))
            .map_err(|e| DetectError::Run(e.to_string()))?;
    // The calling thread's CPU time: ONNX Runtime runs on it with one intra-op thread (the
    // default); with more, their pool's time is not in the figure. A GPU's work is no
    // thread's CPU time: with CUDA, the wall clock.
    #[cfg(not(feature = "cuda"))]
    let t = crate::cputime::ThreadTime::now();
    #[cfg(feature = "cuda")]
    let t = std::time::Instant::now();
    let results = session
        .run(ort::inputs![input => tensor])
        .map_err(|e| DetectError::Run(e.to_string()))?;
    *run_time += t.elapsed();
    let mut datas: Vec<&[f32]> = Vec::with_capacity(outputs.len());
    let mut shapes = Vec::with_capacity(outputs.len());
    for name in outputs {
        let (oshape, data) = results[name.as_str()]
            .try_extract_tensor::<f32>()
            .map_err(|e| DetectError::Run(e.to_string()))?;
        if oshape.is_empty() || oshape[0] as usize != count {
            return Err(DetectError::Run(format!(
                "output {name} has shape {oshape:?} for a batch of {count}"
            )));
        }
        datas.push(data);
        shapes.push(oshape.iter().copied().collect());
    }
    let per_image = (0..count)
        .map(|j| {
            let outs: Vec<&[f32]> = datas
                .iter()
                .map(|d| {
                    let per = d.len() / count;
                    &d[j * per..(j + 1) * per]
                })
                .collect();
            each(j, &outs)
        })
        .collect();
    Ok((per_image, shapes))
}

/// Decodes the raw outputs of one canvas (placed as `lb` = (scale, dx, dy) says, showing
/// `region` of an `img`-sized image) into detections of the kept classes in source pixels,
/// before NMS.
fn decode_canvas(
    head: &Head,
    keep: &[bool],
    cfg: &DetectorConfig,
    outs: &[&[f32]],
    lb: (f64, u32, u32),
    region: [u32; 4],
    img: (u32, u32),
) -> Vec<Detection> {
    head.decode(outs, cfg.input_size, cfg.score_threshold)
        .into_iter()
        .filter(|c| keep.get(c.class_id).copied().unwrap_or(false))
        .filter_map(|c| {
            to_source(&c.bbox, lb, region, img).map(|bbox| Detection {
                class_id: c.class_id,
                score: c.score,
                bbox,
            })
        })
        .collect()
}

impl Detector {
    /// A detector whose optimised graph is kept in [`optimized::default_dir`].
    pub fn new(cfg: &DetectorConfig, runtime: Option<&Path>) -> Result<Self, DetectError> {
        Self::with_cache(cfg, runtime, optimized::default_dir().as_deref())
    }

    /// A detector whose optimised graph is kept in `cache` (`None`: not kept).
    pub fn with_cache(
        cfg: &DetectorConfig,
        runtime: Option<&Path>,
        cache: Option<&Path>,
    ) -> Result<Self, DetectError> {
        let env = init_runtime(runtime)?;
        // What errors call the model: its file, or the embedded one by name.
        let model_path = cfg.model.clone().unwrap_or_else(|| {
            PathBuf::from(format!("(embedded {})", models::EMBEDDED_MODEL_NAME))
        });
        let model_err = |e: ort::Error| DetectError::Model {
            path: model_path.clone(),
            message: e.to_string(),
        };
        if let Some(p) = cfg.model.as_ref().filter(|p| !p.is_file()) {
            return Err(DetectError::Model {
                path: p.clone(),
                message: "file not found (set detector.model or --model)".into(),
            });
        }
        let threads = cfg.intra_threads.max(1);
        let builder = |level| -> Result<SessionBuilder, DetectError> {
            let b = Session::builder(env)
                .map_err(model_err)?
                .with_intra_threads(threads)
                .map_err(|e| model_err(e.into()))?
                .with_inter_threads(1)
                .map_err(|e| model_err(e.into()))?
                .with_optimization_level(level)
                .map_err(|e| model_err(e.into()))?;
            #[cfg(feature = "cuda")]
            let b = with_cuda(b);
            Ok(b)
        };
        let commit = |b: &mut SessionBuilder| match &cfg.model {
            Some(p) => b.commit_from_file(p),
            None => b.commit_from_memory(models::EMBEDDED_MODEL),
        };
        // The graph an earlier run optimised (`optimized`). With CUDA the graph depends on
        // the device as well: it is optimised afresh.
        let kept = if cfg!(feature = "cuda") {
            None
        } else {
            cache.and_then(|dir| {
                let sha = match &cfg.model {
                    Some(p) => models::sha256_file(p).ok()?,
                    None => models::embedded_record().sha256.clone(),
                };
                optimized::path_in(dir, &sha, ort::info())
            })
        };
        let mut from_cache = None;
        let session = 'open: {
            if let Some(k) = kept.as_deref().filter(|k| k.is_file()) {
                match builder(GraphOptimizationLevel::Disable)?.commit_from_file(k) {
                    Ok(s) => {
                        from_cache = Some(k.to_path_buf());
                        break 'open s;
                    }
                    Err(e) => {
                        tracing::warn!(path = %k.display(), error = %e,
                            "the optimised model kept from an earlier run does not load: optimising afresh");
                        let _ = std::fs::remove_file(k);
                    }
                }
            }
            if let Some(k) = kept.as_deref() {
                let scratch = optimized::scratch_beside(k);
                if let Some(d) = k.parent() {
                    let _ = std::fs::create_dir_all(d);
                }
                // ONNX Runtime warns that such a graph suits only this machine: the file's name
                // holds the CPU it was made on.
                let mut saving = builder(GraphOptimizationLevel::All)?
                    .with_optimized_model_path(&scratch)
                    .map_err(|e| model_err(e.into()))?
                    .with_log_level(ort::logging::LogLevel::Error)
                    .map_err(|e| model_err(e.into()))?;
                match commit(&mut saving) {
                    Ok(s) => {
                        if let Err(e) = std::fs::rename(&scratch, k) {
                            tracing::debug!(path = %k.display(), error = %e, "optimised model not kept");
                            let _ = std::fs::remove_file(&scratch);
                        }
                        break 'open s;
                    }
                    // Perhaps the directory is not writable: a plain build says what is wrong
                    // with the model, if anything is.
                    Err(e) => {
                        tracing::debug!(path = %k.display(), error = %e, "optimised model not kept");
                        let _ = std::fs::remove_file(&scratch);
                    }
                }
            }
            commit(&mut builder(GraphOptimizationLevel::All)?).map_err(model_err)?
        };
        let layout = |message: String| DetectError::ModelLayout {
            path: model_path.clone(),
            message,
        };
        let input = session
            .inputs()
            .first()
            .ok_or_else(|| layout("no inputs".into()))?;
        let shape = tensor_shape(input.dtype())
            .ok_or_else(|| layout(format!("input is {:?}, expected a tensor", input.dtype())))?;
        if shape.len() != 4 {
            return Err(layout(format!(
                "input has shape {shape:?}, expected [N, 3, H, W]"
            )));
        }
        let size = cfg.input_size as i64;
        if (shape[2] > 0 && shape[2] != size) || (shape[3] > 0 && shape[3] != size) {
            return Err(layout(format!(
                "input is {}x{} but detector.input_size is {size}",
                shape[3], shape[2]
            )));
        }
        let batch_dynamic = shape[0] < 0;
        let input = input.name().to_string();
        let outputs: Vec<String> = session
            .outputs()
            .iter()
            .map(|o| o.name().to_string())
            .collect();
        if outputs.is_empty() {
            return Err(layout("no outputs".into()));
        }
        let mut shapes: Vec<Vec<i64>> = session
            .outputs()
            .iter()
            .map(|o| tensor_shape(o.dtype()).unwrap_or_default())
            .collect();
        let mut det = Detector {
            session,
            input,
            outputs,
            batch_dynamic,
            cfg: cfg.clone(),
            head: Head::Yolox { classes: 0 },
            pre: Preprocess::of(cfg.family),
            class_names: Vec::new(),
            names_source: String::new(),
            keep: Vec::new(),
            run_time: std::time::Duration::ZERO,
            input_buf: Vec::new(),
            from_cache,
        };
        // Symbolic output dims: run one padding canvas and read the real shapes.
        if shapes
            .iter()
            .any(|s| s.len() < 2 || s[1..].iter().any(|d| *d <= 0))
        {
            let canvas = vec![det.pre.pad; (cfg.input_size * cfg.input_size * 3) as usize];
            shapes = det.run_batch(&[&canvas])?.1;
        }
        det.head = resolve_head(cfg.family, cfg.input_size, &shapes, cfg.anchors.as_deref())
            .map_err(layout)?;
        det.pre = Preprocess::of(det.head.family());
        let metadata = det.session.metadata().ok().and_then(|m| m.custom("names"));
        let (class_names, names_source) = match (&cfg.class_names, metadata) {
            (Some(p), _) => (
                std::fs::read_to_string(p)
                    .map_err(|e| DetectError::ClassNames {
                        path: p.clone(),
                        message: e.to_string(),
                    })?
                    .lines()
                    .map(|l| l.trim().to_string())
                    .filter(|l| !l.is_empty())
                    .collect::<Vec<_>>(),
                p.display().to_string(),
            ),
            (None, Some(m)) => (
                parse_names_metadata(&m).map_err(|message| DetectError::ClassNames {
                    path: model_path.clone(),
                    message: format!("metadata 'names': {message}"),
                })?,
                format!("{} (metadata)", model_path.display()),
            ),
            (None, None) => (
                COCO_CLASSES.iter().map(|s| s.to_string()).collect(),
                "COCO".to_string(),
            ),
        };
        if class_names.len() != det.head.classes() {
            return Err(DetectError::ClassNames {
                path: cfg.class_names.clone().unwrap_or(model_path.clone()),
                message: format!(
                    "{} class names ({names_source}) but the model predicts {} classes",
                    class_names.len(),
                    det.head.classes()
                ),
            });
        }
        det.keep = class_names
            .iter()
            .map(|n| cfg.classes.contains(n))
            .collect();
        det.class_names = class_names;
        det.names_source = names_source;
        tracing::debug!(
            model = %model_path.display(),
            family = ?det.head.family(),
            batch_dynamic,
            optimized_from = ?det.from_cache,
            "detector ready"
        );
        Ok(det)
    }

    pub fn class_names(&self) -> &[String] {
        &self.class_names
    }

    /// Where the class names came from.
    pub fn class_names_source(&self) -> &str {
        &self.names_source
    }

    /// The optimised graph kept by an earlier run that this detector was loaded from
    /// ([`optimized`]); `None` when its graph was optimised afresh.
    pub fn optimized_from(&self) -> Option<&Path> {
        self.from_cache.as_deref()
    }

    pub fn head(&self) -> &Head {
        &self.head
    }

    pub fn family(&self) -> DetectorFamily {
        self.head.family()
    }

    pub fn preprocess(&self) -> Preprocess {
        self.pre
    }

    /// Time spent inside ONNX Runtime's `run` so far (the rest of detecting is letterbox,
    /// tiling, decoding and NMS around it).
    pub fn run_time(&self) -> std::time::Duration {
        self.run_time
    }

    /// Whether the model takes any number of canvases in one call.
    pub fn batch_dynamic(&self) -> bool {
        self.batch_dynamic
    }

    /// One session call on `batch` canvases: per canvas its outputs, and the output shapes.
    #[allow(clippy::type_complexity)]
    fn run_batch(
        &mut self,
        batch: &[&[u8]],
    ) -> Result<(Vec<Vec<Vec<f32>>>, Vec<Vec<i64>>), DetectError> {
        let size = self.cfg.input_size;
        let buf = &mut self.input_buf;
        buf.clear();
        for c in batch {
            push_planes(c, size, &self.pre, buf);
        }
        run_session(
            &mut self.session,
            &self.input,
            &self.outputs,
            &self.input_buf,
            (batch.len(), size),
            &mut self.run_time,
            |_, outs| outs.iter().map(|o| o.to_vec()).collect(),
        )
    }

    /// Runs the network on canvases (each `size × size` RGB, letterboxed as
    /// [`Detector::preprocess`] says) and returns per canvas its raw outputs in model order:
    /// all canvases in one call where the batch dimension is dynamic, else one by one.
    pub fn infer(&mut self, canvases: &[&[u8]]) -> Result<Vec<Vec<Vec<f32>>>, DetectError> {
        if canvases.is_empty() {
            return Ok(Vec::new());
        }
        if self.batch_dynamic {
            Ok(self.run_batch(canvases)?.0)
        } else {
            let mut all = Vec::with_capacity(canvases.len());
            for c in canvases {
                all.extend(self.run_batch(&[c])?.0);
            }
            Ok(all)
        }
    }

    /// Detects objects in an image, tiling it where the config says so.
    pub fn detect(&mut self, img: &RgbImage) -> Result<Vec<Detection>, DetectError> {
        Ok(self.detect_many(&[img])?.pop().unwrap_or_default())
    }

    /// Detects objects in several images (a sweep's cameras): every pass (tile) of every
    /// image goes through one session call where the model's batch dimension is dynamic.
    /// The passes are letterboxed straight into the input tensor, and decoded from ONNX
    /// Runtime's own output buffers: canvases and copies of the outputs cost as much as the
    /// decoding itself.
    pub fn detect_many(&mut self, imgs: &[&RgbImage]) -> Result<Vec<Vec<Detection>>, DetectError> {
        let size = self.cfg.input_size;
        let per = 3 * size as usize * size as usize;
        let jobs: Vec<(usize, [u32; 4])> = imgs
            .iter()
            .enumerate()
            .flat_map(|(i, img)| {
                passes(img.width, img.height, &self.cfg)
                    .into_iter()
                    .map(move |r| (i, r))
            })
            .collect();
        let batch = if self.batch_dynamic { jobs.len() } else { 1 };
        let mut per_image: Vec<Vec<Detection>> = vec![Vec::new(); imgs.len()];
        for group in jobs.chunks(batch.max(1)) {
            let buf = &mut self.input_buf;
            buf.resize(group.len() * per, 0.0);
            let placed: Vec<(f64, u32, u32)> = group
                .iter()
                .zip(buf.chunks_mut(per))
                .map(|(&(i, r), planes)| letterbox_planes(imgs[i], r, size, &self.pre, planes))
                .collect();
            let (head, keep, cfg) = (&self.head, &self.keep, &self.cfg);
            let (found, _) = run_session(
                &mut self.session,
                &self.input,
                &self.outputs,
                &self.input_buf,
                (group.len(), size),
                &mut self.run_time,
                |j, outs| {
                    let (i, region) = group[j];
                    let img = (imgs[i].width, imgs[i].height);
                    decode_canvas(head, keep, cfg, outs, placed[j], region, img)
                },
            )?;
            for (&(i, _), dets) in group.iter().zip(found) {
                per_image[i].extend(dets);
            }
        }
        Ok(per_image
            .into_iter()
            .zip(imgs)
            .map(|(dets, img)| {
                let mut dets = nms_per_class(dets, self.cfg.nms_iou);
                if let Some(f) = self.cfg.max_box_area_fraction {
                    let area = img.width as f32 * img.height as f32;
                    dets.retain(|d| (d.bbox[2] - d.bbox[0]) * (d.bbox[3] - d.bbox[1]) <= f * area);
                }
                dets
            })
            .collect())
    }

    /// Detections of one prepared canvas (no tiling) of an `image_size` image letterboxed
    /// with `scale`, as the reference in MODELS.md computes them.
    pub fn detect_canvas(
        &mut self,
        canvas: &[u8],
        scale: f64,
        image_size: (u32, u32),
    ) -> Result<Vec<Detection>, DetectError> {
        let out = self.infer(&[canvas])?;
        let size = self.cfg.input_size;
        let nw = ((image_size.0 as f64 * scale).floor() as u32).clamp(1, size);
        let nh = ((image_size.1 as f64 * scale).floor() as u32).clamp(1, size);
        let (dx, dy) = if self.pre.centred {
            ((size - nw) / 2, (size - nh) / 2)
        } else {
            (0, 0)
        };
        let region = [0, 0, image_size.0, image_size.1];
        let outs: Vec<&[f32]> = out[0].iter().map(Vec::as_slice).collect();
        let dets = decode_canvas(
            &self.head,
            &self.keep,
            &self.cfg,
            &outs,
            (scale, dx, dy),
            region,
            image_size,
        );
        Ok(nms_per_class(dets, self.cfg.nms_iou))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `w × h` image of pseudo-random bytes (an LCG from `seed`): every tap weight and
    /// every rounding case of the resize gets exercised.
    fn noise(w: u32, h: u32, seed: u32) -> RgbImage {
        let mut x = seed;
        RgbImage {
            width: w,
            height: h,
            data: (0..w * h * 3)
                .map(|_| {
                    x = x.wrapping_mul(1103515245).wrapping_add(12345);
                    (x >> 16) as u8
                })
                .collect(),
        }
    }

    /// The rule of MODELS.md written out pixel by pixel, as plainly as it reads.
    fn naive(img: &RgbImage, src: [u32; 4], nw: u32, nh: u32) -> Vec<u8> {
        let [ox, oy, w, h] = src;
        let mut out = Vec::new();
        for y in 0..nh {
            let sy = ((y as f64 + 0.5) * h as f64 / nh as f64 - 0.5).clamp(0.0, (h - 1) as f64);
            let (y0, fy) = (sy.floor() as u32, sy - sy.floor());
            let y1 = (y0 + 1).min(h - 1);
            for x in 0..nw {
                let sx = ((x as f64 + 0.5) * w as f64 / nw as f64 - 0.5).clamp(0.0, (w - 1) as f64);
                let (x0, fx) = (sx.floor() as u32, sx - sx.floor());
                let x1 = (x0 + 1).min(w - 1);
                for c in 0..3 {
                    let p = |xx: u32, yy: u32| img.pixel(ox + xx, oy + yy)[c] as f64;
                    let top = p(x0, y0) + (p(x1, y0) - p(x0, y0)) * fx;
                    let bot = p(x0, y1) + (p(x1, y1) - p(x0, y1)) * fx;
                    out.push((top + (bot - top) * fy + 0.5).floor() as u8);
                }
            }
        }
        out
    }

    #[test]
    fn resize_follows_the_reference_rule_exactly() {
        let (w, h) = (157u32, 61u32);
        let img = noise(w, h, 7);
        for (src, nw, nh) in [
            ([0, 0, w, h], 52, 20),    // shrink
            ([0, 0, w, h], 416, 162),  // enlarge: the bottom rows clamp
            ([30, 5, 50, 50], 64, 64), // a tile
            ([0, 0, w, h], w, h),      // identity
        ] {
            assert_eq!(
                resize_bilinear(&img, src, nw, nh),
                naive(&img, src, nw, nh),
                "{src:?} -> {nw}x{nh}"
            );
        }
        assert_eq!(resize_bilinear(&img, [0, 0, w, h], w, h), img.data);
    }

    #[test]
    fn a_reused_canvas_holds_what_a_fresh_one_does() {
        let (w, h) = (157u32, 61u32);
        let (a, b) = (noise(w, h, 7), noise(w, h, 8));
        for pre in [Preprocess::YOLOX, Preprocess::DARKNET] {
            // A full-size canvas first, then a wide strip whose padding the first had covered.
            let used = letterbox_with(&a, [0, 0, 61, 61], 64, &pre).rgb;
            let again = letterbox_reusing(&b, [0, 0, w, h], 64, &pre, used);
            let fresh = letterbox_with(&b, [0, 0, w, h], 64, &pre);
            assert_eq!(again.rgb, fresh.rgb);
            assert_eq!((again.dx, again.dy), (fresh.dx, fresh.dy));
            assert!(fresh.rgb.contains(&pre.pad));
        }
    }

    #[test]
    fn the_resize_gives_the_same_bytes_on_every_cpu() {
        // Where the CPU has AVX2, `resize_rows` runs the AVX2 copy; the body called directly is
        // the baseline x86-64 (SSE2) one. Odd sizes leave remainders for the vector loops.
        let (w, h) = (203u32, 77u32);
        let img = noise(w, h, 3);
        for (src, nw, nh) in [
            ([0, 0, w, h], 67, 25),
            ([0, 0, w, h], 417, 158),
            ([11, 3, 77, 70], 131, 129),
        ] {
            let (mut dispatched, mut baseline) = (Vec::new(), Vec::new());
            resize_rows(&img, src, nw, nh, &mut |_, r| {
                dispatched.extend_from_slice(r)
            });
            resize_rows_body(&img, src, nw, nh, &mut |_, r| baseline.extend_from_slice(r));
            assert_eq!(dispatched.len(), (nw * nh * 3) as usize);
            assert!(dispatched == baseline, "{src:?} -> {nw}x{nh}");
            // The rows come as planes; the reference interleaves.
            let planar: Vec<f32> = naive(&img, src, nw, nh)
                .chunks_exact(nw as usize * 3)
                .flat_map(|r| (0..3).flat_map(move |c| r.iter().skip(c).step_by(3)))
                .map(|&v| v as f32)
                .collect();
            assert!(baseline == planar, "{src:?} -> {nw}x{nh}");
        }
    }

    #[test]
    fn planes_straight_from_the_image_equal_the_canvas_s_planes() {
        let (w, h) = (157u32, 61u32);
        let img = noise(w, h, 11);
        for pre in [
            Preprocess::YOLOX,
            Preprocess::DARKNET,
            Preprocess::ULTRALYTICS,
        ] {
            for region in [[0, 0, w, h], [30, 5, 50, 50], [100, 0, 57, 61]] {
                let lb = letterbox_with(&img, region, 64, &pre);
                let mut want = Vec::new();
                push_planes(&lb.rgb, 64, &pre, &mut want);
                // A buffer that held something else before, as a detector's does.
                let mut got = vec![-1.0f32; 3 * 64 * 64];
                let placed = letterbox_planes(&img, region, 64, &pre, &mut got);
                assert_eq!(placed, (lb.scale, lb.dx, lb.dy), "{pre:?} {region:?}");
                assert!(got == want, "{pre:?} {region:?}");
            }
        }
    }

    #[test]
    fn kitti_frames_tile_into_four_squares_and_a_full_pass() {
        let cfg = DetectorConfig::default();
        let p = passes(1242, 375, &cfg);
        assert_eq!(p.len(), 5);
        assert_eq!(p[4], [0, 0, 1242, 375]);
        assert_eq!(p[0][0], 0);
        assert_eq!(p[3][0] + p[3][2], 1242);
        for t in p.windows(2).take(3) {
            let overlap = t[0][0] + t[0][2] - t[1][0];
            assert!(overlap as f32 >= 0.2 * 375.0, "{overlap}");
        }
        // Without the scale rule nuScenes' 1600x900 is not wide enough to tile.
        let aspect_only = DetectorConfig {
            max_shrink: None,
            ..DetectorConfig::default()
        };
        assert_eq!(passes(1600, 900, &aspect_only), vec![[0, 0, 1600, 900]]);
    }

    #[test]
    fn an_image_shrunk_more_than_max_shrink_tiles_in_rows_and_columns() {
        // nuScenes 1600x900 into 416: 3.8 times smaller. Tiles of 832 = 416 x 2, overlapping
        // by at least 20 %: three columns, two rows, and the full pass.
        let cfg = DetectorConfig::default();
        let p = passes(1600, 900, &cfg);
        assert_eq!(
            p,
            vec![
                [0, 0, 832, 832],
                [384, 0, 832, 832],
                [768, 0, 832, 832],
                [0, 68, 832, 832],
                [384, 68, 832, 832],
                [768, 68, 832, 832],
                [0, 0, 1600, 900],
            ]
        );
        // An image the input shrinks by 2 at most is one pass.
        assert_eq!(passes(832, 832, &cfg), vec![[0, 0, 832, 832]]);
        // The largest image the decoder accepts, and the thinnest: never more than MAX_TILES
        // tiles, each inside the image.
        for (w, h) in [(8192, 8192), (16384, 10), (10, 16384), (3840, 2160)] {
            let p = passes(w, h, &cfg);
            assert!(p.len() <= MAX_TILES + 1, "{w}x{h}: {} passes", p.len());
            assert!(
                p.iter().all(|r| r[0] + r[2] <= w && r[1] + r[3] <= h),
                "{w}x{h}: {p:?}"
            );
            assert_eq!(*p.last().unwrap(), [0, 0, w, h]);
        }
        // A bigger input needs no tiles for the same image.
        let big = DetectorConfig {
            input_size: 832,
            ..DetectorConfig::default()
        };
        assert_eq!(passes(1600, 900, &big), vec![[0, 0, 1600, 900]]);
    }

    #[test]
    fn nms_keeps_the_best_box_per_class() {
        let d = |c, s, x| Detection {
            class_id: c,
            score: s,
            bbox: [x, 0.0, x + 10.0, 10.0],
        };
        let kept = nms_per_class(
            vec![
                d(2, 0.5, 0.0),
                d(2, 0.9, 1.0),
                d(7, 0.4, 0.0),
                d(2, 0.6, 50.0),
            ],
            0.45,
        );
        assert_eq!(kept, vec![d(2, 0.9, 1.0), d(2, 0.6, 50.0), d(7, 0.4, 0.0)]);
    }
    #[test]
    fn families_are_recognised_from_output_shapes() {
        use DetectorFamily as F;
        let auto = |shapes: &[Vec<i64>], size| resolve_head(F::Auto, size, shapes, None);
        // The two shared models.
        assert_eq!(
            auto(&[vec![1, 3549, 85]], 416),
            Ok(Head::Yolox { classes: 80 })
        );
        let v3 = auto(&[vec![1, 255, 13, 13], vec![1, 255, 26, 26]], 416).unwrap();
        let Head::Anchors {
            yolov5: false,
            classes: 80,
            heads,
        } = &v3
        else {
            panic!("{v3:?}")
        };
        assert_eq!((heads[0].stride, heads[1].stride), (32, 16));
        assert_eq!(
            heads[0].anchors,
            [[81.0, 82.0], [135.0, 169.0], [344.0, 319.0]]
        );
        assert_eq!(heads[1].anchors, [[23.0, 27.0], [37.0, 58.0], [81.0, 82.0]]);
        // Ultralytics layouts: YOLOv8 at 640 (8400 cells), exported YOLOv5, raw YOLOv5 heads.
        assert_eq!(
            auto(&[vec![1, 84, 8400]], 640),
            Ok(Head::Yolov8 {
                classes: 80,
                boxes: 8400
            })
        );
        assert_eq!(
            auto(&[vec![1, 25200, 85]], 640),
            Ok(Head::Yolov5Exported { classes: 80 })
        );
        let v5 = auto(
            &[
                vec![1, 3, 80, 80, 85],
                vec![1, 3, 40, 40, 85],
                vec![1, 3, 20, 20, 85],
            ],
            640,
        )
        .unwrap();
        assert_eq!(v5.family(), F::Yolov5);
        // Ambiguous or wrong shapes are refused with the shapes named.
        let e = auto(&[vec![1, 100, 6]], 416).unwrap_err();
        assert!(
            e.contains("[1, 100, 6]") && e.contains("detector.family"),
            "{e}"
        );
        let e = resolve_head(
            F::Yolox,
            416,
            &[vec![1, 255, 13, 13], vec![1, 255, 26, 26]],
            None,
        )
        .unwrap_err();
        assert!(e.contains("YOLOX"), "{e}");
        // Anchors override: one list per output.
        let one = vec![vec![[10.0, 10.0]]];
        assert!(resolve_head(
            F::Yolov3,
            416,
            &[vec![1, 255, 13, 13], vec![1, 255, 26, 26]],
            Some(&one)
        )
        .is_err());
        let h = resolve_head(F::Yolov3, 416, &[vec![1, 7, 13, 13]], Some(&one)).unwrap();
        assert_eq!(h.classes(), 2);
    }

    #[test]
    fn yolov8_layout_decodes_a_crafted_tensor() {
        // [4 + 3 classes, 4 candidates], channel-major as Ultralytics exports it.
        let (classes, n) = (3usize, 4usize);
        let mut out = vec![0f32; (4 + classes) * n];
        let mut set = |k: usize, i: usize, v: f32| out[k * n + i] = v;
        // Candidate 1: a class-2 box centred at (100, 50), 40 x 20, score 0.9.
        for (k, v) in [100.0, 50.0, 40.0, 20.0].into_iter().enumerate() {
            set(k, 1, v);
        }
        set(4, 1, 0.2);
        set(6, 1, 0.9);
        // Candidate 3: best class 0 at 0.3, not strictly above the threshold.
        for (k, v) in [10.0, 10.0, 4.0, 4.0].into_iter().enumerate() {
            set(k, 3, v);
        }
        set(4, 3, 0.3);
        let c = Head::Yolov8 { classes, boxes: n }.decode(&[&out], 416, 0.3);
        assert_eq!(
            c,
            vec![Candidate {
                class_id: 2,
                score: 0.9,
                bbox: [80.0, 40.0, 120.0, 60.0]
            }]
        );
        // Mapped back through a centred letterbox (r = 0.5, dy = 8): source pixels.
        assert_eq!(
            to_source(&c[0].bbox, (0.5, 0, 8), [0, 0, 800, 400], (800, 400)),
            Some([160.0, 64.0, 240.0, 104.0])
        );
    }

    #[test]
    fn anchor_heads_decode_in_both_channel_layouts() {
        let (gh, gw, classes) = (2usize, 2usize, 2usize);
        let per = 5 + classes;
        let n = gh * gw;
        // Cell (gx 1, gy 0): tx = ty = 0, tw = ln 2, th = 0, obj logit 3, class logits [-5, 2].
        let vals = [0.0, 0.0, 2f32.ln(), 0.0, 3.0, -5.0, 2.0];
        let mut first = vec![-20f32; per * n];
        let mut last = vec![-20f32; per * n];
        for (k, v) in vals.iter().enumerate() {
            first[k * n + 1] = *v;
            last[per + k] = *v;
        }
        let head = |channels_last| AnchorHead {
            stride: 16,
            grid: (gh, gw),
            anchors: vec![[10.0, 20.0]],
            channels_last,
        };
        let s = |x: f32| 1.0 / (1.0 + (-x).exp());
        let a = decode_anchor_heads(&[&first], &[head(false)], classes, false, 0.3);
        let b = decode_anchor_heads(&[&last], &[head(true)], classes, false, 0.3);
        assert_eq!(a, b);
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].class_id, 1);
        assert!((a[0].score - s(3.0) * s(2.0)).abs() < 1e-6);
        // Darknet: cx = (0.5 + 1) * 16 = 24, cy = 8, w = 2 * 10, h = 20.
        let want = [14.0, -2.0, 34.0, 18.0];
        for (x, y) in a[0].bbox.iter().zip(want) {
            assert!((x - y).abs() < 1e-4, "{:?}", a[0].bbox);
        }
        // YOLOv5: cx = (2 * 0.5 - 0.5 + 1) * 16 = 24, w = (2 * s(ln 2))^2 * 10.
        let v5 = decode_anchor_heads(&[&first], &[head(false)], classes, true, 0.3);
        let w = (2.0 * s(2f32.ln())).powi(2) * 10.0;
        assert!(
            (v5[0].bbox[2] - v5[0].bbox[0] - w).abs() < 1e-4,
            "{:?}",
            v5[0]
        );
    }

    #[test]
    fn names_metadata_parses_the_ultralytics_dict() {
        assert_eq!(
            parse_names_metadata("{0: 'person', 1: \"o'brien\", 2: 'traffic light'}").unwrap(),
            ["person", "o'brien", "traffic light"]
        );
        assert_eq!(parse_names_metadata(r#"["a", "b"]"#).unwrap(), ["a", "b"]);
        assert!(parse_names_metadata("{0: 'a', 2: 'b'}").is_err());
        assert!(parse_names_metadata("{0: 'a'").is_err());
        assert!(parse_names_metadata("person, car").is_err());
    }

    #[test]
    fn centred_letterbox_places_kitti_as_models_md_says() {
        let img = RgbImage {
            width: 1242,
            height: 375,
            data: vec![200; 1242 * 375 * 3],
        };
        let lb = letterbox_with(&img, [0, 0, 1242, 375], 416, &Preprocess::DARKNET);
        assert_eq!((lb.dx, lb.dy), (0, 145));
        assert_eq!(&lb.rgb[..3], &[128, 128, 128]);
        let row = |y: usize| &lb.rgb[y * 416 * 3..y * 416 * 3 + 3];
        assert_eq!(
            (row(144), row(145), row(269), row(270)),
            (
                &[128u8; 3][..],
                &[200u8; 3][..],
                &[200u8; 3][..],
                &[128u8; 3][..]
            )
        );
        let mut planes = Vec::new();
        push_planes(&lb.rgb, 416, &Preprocess::DARKNET, &mut planes);
        assert_eq!(planes[0], 128.0 / 255.0);
    }
}
