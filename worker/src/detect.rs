//! 2D detection: YOLOX through ONNX Runtime, with the exact letterbox of `shared/models/MODELS.md`,
//! grid decoding, per-class NMS and tiling of wide images.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::session::Session;
use ort::value::Tensor;

use crate::config::{DetectorConfig, Tiling};
use crate::image::RgbImage;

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
    #[error("ONNX Runtime library not found (looked for {looked}). Run `scripts/setup.sh`, which fetches onnxruntime==1.32.0 from PyPI into .ort/, or set ORT_DYLIB_PATH to libonnxruntime.so")]
    RuntimeNotFound { looked: String },
    #[error("cannot load ONNX Runtime from {path}: {message}")]
    RuntimeLoad { path: PathBuf, message: String },
    #[error("cannot load model {path}: {message}")]
    Model { path: PathBuf, message: String },
    #[error("model {path} does not look like a YOLOX export: {message}")]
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
static RUNTIME_PATH: OnceLock<PathBuf> = OnceLock::new();

/// Where ONNX Runtime is looked for: `explicit`, else `ORT_DYLIB_PATH`, and only when neither
/// is given `.ort/` in the working directory and in the ancestors of the executable (where
/// `scripts/setup.sh` puts it). A path the user named is never silently replaced by another.
pub fn runtime_candidates(explicit: Option<&Path>) -> Vec<PathBuf> {
    if let Some(p) = explicit {
        return vec![p.to_path_buf()];
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return vec![PathBuf::from(p)];
    }
    let mut c = Vec::new();
    let lib = Path::new(".ort").join("libonnxruntime.so");
    if let Ok(cwd) = std::env::current_dir() {
        c.push(cwd.join(&lib));
    }
    if let Ok(exe) = std::env::current_exe() {
        for dir in exe.ancestors().skip(1) {
            c.push(dir.join(&lib));
        }
    }
    c
}

/// Loads ONNX Runtime once per process. Later calls return the first outcome.
pub fn init_runtime(
    explicit: Option<&Path>,
) -> Result<&'static ort::environment::Environment, DetectError> {
    if let Some(Ok(env)) = RUNTIME.get() {
        return Ok(env);
    }
    let candidates = runtime_candidates(explicit);
    let path = candidates.iter().find(|p| p.is_file()).cloned();
    let Some(path) = path else {
        return Err(DetectError::RuntimeNotFound {
            looked: candidates
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
        });
    };
    let res = RUNTIME.get_or_init(|| {
        let _ = RUNTIME_PATH.set(path.clone());
        ort::init_from(&path)
            .map_err(|e| e.to_string())?
            .with_name("lidarlabel")
            .build()
            .map_err(|e| e.to_string())
    });
    match res {
        Ok(env) => Ok(env),
        Err(message) => Err(DetectError::RuntimeLoad {
            path: RUNTIME_PATH.get().cloned().unwrap_or(path),
            message: message.clone(),
        }),
    }
}

/// Resizes the `src` region (x, y, w, h) of `img` to `nw × nh` with bilinear interpolation on
/// half-pixel centres and no antialiasing (OpenCV `INTER_LINEAR`), exactly as MODELS.md states.
pub fn resize_bilinear(img: &RgbImage, src: [u32; 4], nw: u32, nh: u32) -> Vec<u8> {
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
    let xt = taps(nw, w);
    let yt = taps(nh, h);
    let stride = img.width as usize * 3;
    let row_len = nw as usize * 3;
    let mut out = vec![0u8; row_len * nh as usize];
    // Horizontally interpolated source rows, cached: neighbouring output rows share them.
    let mut cache: [(usize, Vec<f64>); 2] = [
        (usize::MAX, vec![0.0; row_len]),
        (usize::MAX, vec![0.0; row_len]),
    ];
    let hrow = |y: usize, buf: &mut [f64]| {
        let base = (oy as usize + y) * stride + ox as usize * 3;
        let r = &img.data[base..base + w as usize * 3];
        for (o, &(x0, x1, fx)) in buf.chunks_exact_mut(3).zip(&xt) {
            let (a, b) = (&r[x0 * 3..x0 * 3 + 3], &r[x1 * 3..x1 * 3 + 3]);
            for c in 0..3 {
                let (a, b) = (a[c] as f64, b[c] as f64);
                o[c] = a + (b - a) * fx;
            }
        }
    };
    for (o, &(y0, y1, fy)) in out.chunks_exact_mut(row_len).zip(&yt) {
        if cache[0].0 != y0 {
            if cache[1].0 == y0 {
                cache.swap(0, 1);
            } else {
                hrow(y0, &mut cache[0].1);
                cache[0].0 = y0;
            }
        }
        if cache[1].0 != y1 {
            let [c0, c1] = &mut cache;
            if c0.0 == y1 {
                c1.1.copy_from_slice(&c0.1);
            } else {
                hrow(y1, &mut c1.1);
            }
            c1.0 = y1;
        }
        let (r0, r1) = (&cache[0].1, &cache[1].1);
        for ((o, a), b) in o.iter_mut().zip(r0).zip(r1) {
            // v lies in [0, 255]; the saturating cast truncates, so this is floor(v + 0.5).
            *o = (a + (b - a) * fy + 0.5) as u8;
        }
    }
    out
}

/// A YOLOX letterbox canvas: RGB bytes `size × size`, the resized content at the top left,
/// padded with 114; `scale` maps canvas pixels back to source pixels (`src = canvas / scale`).
pub struct Letterbox {
    pub rgb: Vec<u8>,
    pub scale: f64,
    pub size: u32,
}

pub fn letterbox(img: &RgbImage, region: [u32; 4], size: u32) -> Letterbox {
    let (w, h) = (region[2], region[3]);
    let r = (size as f64 / w as f64).min(size as f64 / h as f64);
    let nw = ((w as f64 * r).floor() as u32).clamp(1, size);
    let nh = ((h as f64 * r).floor() as u32).clamp(1, size);
    let resized = resize_bilinear(img, region, nw, nh);
    let mut rgb = vec![114u8; size as usize * size as usize * 3];
    for y in 0..nh as usize {
        let dst = y * size as usize * 3;
        rgb[dst..dst + nw as usize * 3]
            .copy_from_slice(&resized[y * nw as usize * 3..(y + 1) * nw as usize * 3]);
    }
    Letterbox {
        rgb,
        scale: r,
        size,
    }
}

/// Appends a canvas to an NCHW float tensor buffer in the BGR channel order YOLOX expects,
/// values 0..255 without normalisation.
pub fn push_bgr_planes(rgb: &[u8], size: u32, out: &mut Vec<f32>) {
    let n = size as usize * size as usize;
    for c in [2usize, 1, 0] {
        out.extend((0..n).map(|i| rgb[i * 3 + c] as f32));
    }
}

/// A candidate in canvas pixels, before NMS.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    pub class_id: usize,
    pub score: f32,
    pub bbox: [f32; 4],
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
                    bbox: [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0],
                });
            }
        }
    }
    cands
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

/// The passes a frame is detected with: regions (x, y, w, h) of the original image, and
/// whether a side of the region lies inside the image (a box touching it may be cut off).
pub fn passes(width: u32, height: u32, cfg: &DetectorConfig) -> Vec<[u32; 4]> {
    let full = [0, 0, width, height];
    let tile = match cfg.tiling {
        Tiling::Off => false,
        Tiling::On => width > height,
        Tiling::Auto => width as f32 / height as f32 > cfg.tile_aspect,
    };
    if !tile {
        return vec![full];
    }
    let s = height;
    let usable = s as f64 * (1.0 - cfg.tile_overlap as f64);
    let n = (((width - s) as f64 / usable).ceil() as u32 + 1).max(2);
    let step = (width - s) as f64 / (n - 1) as f64;
    let mut out: Vec<[u32; 4]> = (0..n)
        .map(|i| [(i as f64 * step).round() as u32, 0, s, s])
        .collect();
    out.push(full);
    out
}

/// One YOLOX session; not shared between threads (`Session::run` takes `&mut`).
pub struct Detector {
    session: Session,
    input: String,
    output: String,
    batch_dynamic: bool,
    cfg: DetectorConfig,
    class_names: Vec<String>,
    keep: Vec<bool>,
}

impl Detector {
    pub fn new(cfg: &DetectorConfig, runtime: Option<&Path>) -> Result<Self, DetectError> {
        let env = init_runtime(runtime)?;
        let model_err = |e: ort::Error| DetectError::Model {
            path: cfg.model.clone(),
            message: e.to_string(),
        };
        if !cfg.model.is_file() {
            return Err(DetectError::Model {
                path: cfg.model.clone(),
                message: "file not found (set detector.model or --model)".into(),
            });
        }
        let threads = cfg.intra_threads.max(1);
        let session = Session::builder(env)
            .map_err(model_err)?
            .with_intra_threads(threads)
            .map_err(|e| model_err(e.into()))?
            .with_inter_threads(1)
            .map_err(|e| model_err(e.into()))?
            .with_optimization_level(ort::session::builder::GraphOptimizationLevel::All)
            .map_err(|e| model_err(e.into()))?
            .commit_from_file(&cfg.model)
            .map_err(model_err)?;
        let layout = |message: String| DetectError::ModelLayout {
            path: cfg.model.clone(),
            message,
        };
        let input = session
            .inputs()
            .first()
            .ok_or_else(|| layout("no inputs".into()))?;
        let batch_dynamic = match input.dtype() {
            ort::value::ValueType::Tensor { shape, .. } => {
                if shape.len() != 4 {
                    return Err(layout(format!(
                        "input has shape {shape:?}, expected [N, 3, H, W]"
                    )));
                }
                shape[0] < 0
            }
            t => return Err(layout(format!("input is {t:?}, expected a tensor"))),
        };
        let input = input.name().to_string();
        let output = session
            .outputs()
            .first()
            .ok_or_else(|| layout("no outputs".into()))?
            .name()
            .to_string();
        let class_names: Vec<String> = match &cfg.class_names {
            Some(p) => std::fs::read_to_string(p)
                .map_err(|e| DetectError::ClassNames {
                    path: p.clone(),
                    message: e.to_string(),
                })?
                .lines()
                .map(|l| l.trim().to_string())
                .filter(|l| !l.is_empty())
                .collect(),
            None => COCO_CLASSES.iter().map(|s| s.to_string()).collect(),
        };
        let keep = class_names
            .iter()
            .map(|n| cfg.classes.contains(n))
            .collect();
        Ok(Detector {
            session,
            input,
            output,
            batch_dynamic,
            cfg: cfg.clone(),
            class_names,
            keep,
        })
    }

    pub fn class_names(&self) -> &[String] {
        &self.class_names
    }

    /// Runs the network on canvases (each `size × size` RGB) and returns the raw outputs,
    /// one `[rows × (5 + classes)]` slice per canvas.
    pub fn infer(&mut self, canvases: &[&[u8]]) -> Result<Vec<Vec<f32>>, DetectError> {
        let size = self.cfg.input_size;
        let run = |session: &mut Session, input: &str, output: &str, batch: &[&[u8]]| {
            let mut buf = Vec::with_capacity(batch.len() * 3 * (size * size) as usize);
            for c in batch {
                push_bgr_planes(c, size, &mut buf);
            }
            let shape = [batch.len(), 3, size as usize, size as usize];
            let tensor =
                Tensor::from_array((shape, buf)).map_err(|e| DetectError::Run(e.to_string()))?;
            let outputs = session
                .run(ort::inputs![input => tensor])
                .map_err(|e| DetectError::Run(e.to_string()))?;
            let (oshape, data) = outputs[output]
                .try_extract_tensor::<f32>()
                .map_err(|e| DetectError::Run(e.to_string()))?;
            let per = data.len() / batch.len();
            if oshape.len() != 3 || oshape[0] as usize != batch.len() {
                return Err(DetectError::Run(format!(
                    "unexpected output shape {oshape:?}"
                )));
            }
            Ok::<_, DetectError>(data.chunks(per).map(|c| c.to_vec()).collect::<Vec<_>>())
        };
        if self.batch_dynamic {
            run(&mut self.session, &self.input, &self.output, canvases)
        } else {
            let mut all = Vec::new();
            for c in canvases {
                all.extend(run(&mut self.session, &self.input, &self.output, &[c])?);
            }
            Ok(all)
        }
    }

    /// Decodes raw outputs of a canvas into detections in source pixels (before NMS).
    fn to_detections(
        &self,
        out: &[f32],
        scale: f64,
        region: [u32; 4],
        img: (u32, u32),
    ) -> Vec<Detection> {
        let classes = self.class_names.len();
        let expected_rows: u32 = [8, 16, 32]
            .iter()
            .map(|s| (self.cfg.input_size / s).pow(2))
            .sum();
        if out.len() != expected_rows as usize * (5 + classes) {
            return Vec::new();
        }
        let (w, h) = (img.0 as f32, img.1 as f32);
        let [ox, oy, rw, rh] = region;
        // A box that touches a region side lying inside the image may be a cut-off object:
        // another tile or the full pass sees it whole.
        let margin = 2.0;
        let inner_left = ox > 0;
        let inner_right = ox + rw < img.0;
        let inner_top = oy > 0;
        let inner_bottom = oy + rh < img.1;
        decode_yolox(out, self.cfg.input_size, classes, self.cfg.score_threshold)
            .into_iter()
            .filter(|c| self.keep.get(c.class_id).copied().unwrap_or(false))
            .filter_map(|c| {
                let s = scale as f32;
                let (x1, y1) = (c.bbox[0] / s, c.bbox[1] / s);
                let (x2, y2) = (c.bbox[2] / s, c.bbox[3] / s);
                if (inner_left && x1 <= margin)
                    || (inner_right && x2 >= rw as f32 - margin)
                    || (inner_top && y1 <= margin)
                    || (inner_bottom && y2 >= rh as f32 - margin)
                {
                    return None;
                }
                let b = [
                    (x1 + ox as f32).clamp(0.0, w),
                    (y1 + oy as f32).clamp(0.0, h),
                    (x2 + ox as f32).clamp(0.0, w),
                    (y2 + oy as f32).clamp(0.0, h),
                ];
                (b[2] > b[0] && b[3] > b[1]).then_some(Detection {
                    class_id: c.class_id,
                    score: c.score,
                    bbox: b,
                })
            })
            .collect()
    }

    /// Detects objects in an image, tiling it where the config says so.
    pub fn detect(&mut self, img: &RgbImage) -> Result<Vec<Detection>, DetectError> {
        let regions = passes(img.width, img.height, &self.cfg);
        let boxes: Vec<Letterbox> = regions
            .iter()
            .map(|r| letterbox(img, *r, self.cfg.input_size))
            .collect();
        let canvases: Vec<&[u8]> = boxes.iter().map(|b| b.rgb.as_slice()).collect();
        let outs = self.infer(&canvases)?;
        let mut dets = Vec::new();
        for ((out, lb), region) in outs.iter().zip(&boxes).zip(&regions) {
            dets.extend(self.to_detections(out, lb.scale, *region, (img.width, img.height)));
        }
        let mut dets = nms_per_class(dets, self.cfg.nms_iou);
        if let Some(f) = self.cfg.max_box_area_fraction {
            let area = img.width as f32 * img.height as f32;
            dets.retain(|d| (d.bbox[2] - d.bbox[0]) * (d.bbox[3] - d.bbox[1]) <= f * area);
        }
        Ok(dets)
    }

    /// Detections of one prepared canvas (no tiling), as the reference in MODELS.md computes them.
    pub fn detect_canvas(
        &mut self,
        canvas: &[u8],
        scale: f64,
        image_size: (u32, u32),
    ) -> Result<Vec<Detection>, DetectError> {
        let out = self.infer(&[canvas])?;
        let region = [0, 0, image_size.0, image_size.1];
        let dets = self.to_detections(&out[0], scale, region, image_size);
        Ok(nms_per_class(dets, self.cfg.nms_iou))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let mut x = 7u32;
        let data = (0..w * h * 3)
            .map(|_| {
                x = x.wrapping_mul(1103515245).wrapping_add(12345);
                (x >> 16) as u8
            })
            .collect();
        let img = RgbImage {
            width: w,
            height: h,
            data,
        };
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
        // nuScenes 1600x900 is not wide enough to tile by default.
        assert_eq!(passes(1600, 900, &cfg), vec![[0, 0, 1600, 900]]);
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
}
