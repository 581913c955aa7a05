//! `lidarlabel eval`: scores a dataset against KITTI or nuScenes ground truth, optionally
//! labelling a bag into it first (so that `--detections kitti-label2:DIR` and `--denoise`
//! can be compared in one command).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use lidarlabel_worker::{eval, Config, DenoiseMethod, DetectionsConfig, RunOptions};

#[derive(clap::Args)]
pub struct EvalArgs {
    /// The dataset to score (with --bag: where to write it; default a temporary directory).
    /// Repeatable: the frames of every dataset are pooled into one report
    #[arg(long)]
    pred: Vec<PathBuf>,
    /// KITTI object folder with calib/, label_2/ and image_2/ (e.g. ../shared/data/kitti/training)
    #[arg(long, conflicts_with = "nuscenes")]
    kitti: Option<PathBuf>,
    /// KITTI id of each dataset frame, in order (default: the ids the run recorded, then the
    /// bag's kitti_frame_ids metadata)
    #[arg(long, value_delimiter = ',')]
    frames: Option<Vec<String>>,
    /// nuScenes keyframe info (mmdetection3d record as JSON, e.g. ../shared/data/nuscenes/sample_info.json)
    #[arg(long)]
    nuscenes: Option<PathBuf>,
    /// Label this bag into --pred first. Repeatable (bags of different calibrations): each
    /// is labelled into its own --pred (or temporary directory) and the frames are pooled
    #[arg(long)]
    bag: Vec<PathBuf>,
    /// With --bag: config file (JSON or TOML)
    #[arg(long, requires = "bag")]
    config: Option<PathBuf>,
    /// With --bag: denoising method (none, kmeans, ground, cluster, geometric)
    #[arg(long, requires = "bag")]
    denoise: Option<DenoiseMethod>,
    /// With --bag: 2D boxes from ground truth instead of the detector: kitti-label2:DIR
    #[arg(long, requires = "bag", value_parser = parse_detections)]
    detections: Option<DetectionsConfig>,
    /// With --bag: YOLOX ONNX model
    #[arg(long, requires = "bag")]
    model: Option<PathBuf>,
    /// With --bag: calibration overriding the bag's, [IMAGE_TOPIC=]FILE (as `run --calibration`)
    #[arg(long = "calibration", requires = "bag")]
    calibration: Vec<String>,
    /// With --bag: libonnxruntime.so
    #[arg(long, env = "LIDARLABEL_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    /// With --bag: replace an existing dataset at --pred
    #[arg(long)]
    overwrite: bool,
    /// Print the report as JSON instead of a table
    #[arg(long)]
    json: bool,
}

fn parse_detections(s: &str) -> Result<DetectionsConfig, String> {
    DetectionsConfig::parse_flag(s).map_err(|e| e.to_string())
}

/// The KITTI ids of a dataset's frames: given, recorded by the run, or the bag's metadata.
fn frame_ids(args: &EvalArgs, pred: &Path, bag: Option<&Path>) -> Result<Vec<String>> {
    if let Some(f) = &args.frames {
        return Ok(f.iter().map(|s| s.trim().to_string()).collect());
    }
    let summary: Option<serde_json::Value> = std::fs::read_to_string(pred.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    if let Some(ids) = summary
        .as_ref()
        .and_then(|s| s["config"]["detections"]["frames"].as_array())
    {
        let ids: Vec<String> = ids
            .iter()
            .filter_map(|v| v.as_str().map(String::from))
            .collect();
        if !ids.is_empty() {
            return Ok(ids);
        }
    }
    let bag = match (bag, summary.as_ref().and_then(|s| s["bag"].as_str())) {
        (Some(b), _) => b.to_path_buf(),
        (None, Some(b)) => PathBuf::from(b),
        (None, None) => bail!(
            "no --frames, and {} has no summary.json naming its bag",
            pred.display()
        ),
    };
    let b = lidarlabel_worker::Bag::open(&bag)
        .with_context(|| format!("reading the KITTI ids of {}", bag.display()))?;
    match b.custom_data.get("kitti_frame_ids") {
        Some(ids) => Ok(ids.split_whitespace().map(String::from).collect()),
        None => bail!(
            "no --frames, and {} has no kitti_frame_ids metadata",
            bag.display()
        ),
    }
}

/// A temporary directory, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new() -> Result<Scratch> {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let dir =
            std::env::temp_dir().join(format!("lidarlabel-eval-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Scratch(dir))
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn run(args: EvalArgs) -> Result<()> {
    if args.kitti.is_none() && args.nuscenes.is_none() {
        bail!("give the ground truth: --kitti DIR or --nuscenes sample_info.json");
    }
    if args.pred.is_empty() && args.bag.is_empty() {
        bail!("give the dataset to score (--pred DIR) or a bag to label (--bag)");
    }
    if !args.bag.is_empty() && !args.pred.is_empty() && args.bag.len() != args.pred.len() {
        bail!(
            "{} --bag but {} --pred: give one --pred per bag, or none",
            args.bag.len(),
            args.pred.len()
        );
    }
    let n = args.bag.len().max(args.pred.len());
    if n > 1 && args.frames.is_some() {
        bail!("--frames names the frames of one dataset: give one --bag or --pred with it");
    }
    // Without --pred a labelled bag goes to a temporary directory, removed at the end.
    let scratch = if args.pred.is_empty() {
        Some(Scratch::new()?)
    } else {
        None
    };
    let preds: Vec<PathBuf> = match &scratch {
        Some(s) => (0..n).map(|k| s.0.join(format!("dataset-{k}"))).collect(),
        None => args.pred.clone(),
    };
    let mut frames = Vec::new();
    let mut gt = Vec::new();
    for (k, pred) in preds.iter().enumerate() {
        let bag = args.bag.get(k).map(PathBuf::as_path);
        if let Some(bag) = bag {
            label(&args, bag, pred)?;
        }
        gt.extend(if let Some(dir) = &args.kitti {
            let ids = frame_ids(&args, pred, bag)?;
            eval::kitti_ground_truth(dir, &ids)?
        } else if let Some(info) = &args.nuscenes {
            eval::nuscenes_ground_truth(info)?
        } else {
            unreachable!("checked above")
        });
        let f = eval::read_dataset(pred)
            .with_context(|| format!("reading the dataset {}", pred.display()))?;
        let own = &gt[frames.len()..];
        if f.len() != own.len() {
            bail!(
                "the dataset {} has {} frame(s) but the ground truth {} ({})",
                pred.display(),
                f.len(),
                own.len(),
                own.iter()
                    .map(|g| g.id.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        frames.extend(f);
    }
    let report = eval::evaluate(&frames, &gt)?;
    drop(scratch);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

/// Labels `bag` into `pred` with the run flags of `eval`.
fn label(args: &EvalArgs, bag: &Path, pred: &Path) -> Result<()> {
    let mut cfg = match &args.config {
        Some(p) => Config::from_file(p)?,
        None => Config::default(),
    };
    if let Some(m) = args.denoise {
        cfg.denoise.method = m;
    }
    if let Some(d) = &args.detections {
        let mut d = d.clone();
        if let Some(f) = &args.frames {
            d.frames = f.clone();
        }
        cfg.detections = Some(d);
    }
    if let Some(m) = &args.model {
        cfg.detector.model = Some(m.clone());
    }
    crate::add_calibration(&mut cfg, &args.calibration);
    cfg.validate()?;
    let opts = RunOptions {
        runtime: args.ort_lib.clone(),
        overwrite: args.overwrite,
        ..Default::default()
    };
    lidarlabel_worker::run(bag, pred, &cfg, &opts, &lidarlabel_worker::Quiet)
        .with_context(|| format!("labelling {}", bag.display()))?;
    Ok(())
}
