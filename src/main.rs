//! `lidarlabel`: the command line of the labelling pipeline.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use lidarlabel_worker::config::{DenoiseMethod, Tiling};
use lidarlabel_worker::{Config, Progress, RunOptions, Summary};

#[derive(Parser)]
#[command(
    name = "lidarlabel",
    version,
    about = "Automatic LiDAR labelling from camera detections"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Label a bag (rosbag2 directory or .mcap) into a dataset directory.
    Run(Box<RunArgs>),
    /// List the topics of a bag with their types and message counts.
    Topics {
        /// rosbag2 directory or .mcap file
        bag: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum DenoiseArg {
    None,
    Kmeans,
}

#[derive(Clone, Copy, ValueEnum)]
enum TilingArg {
    Auto,
    On,
    Off,
}

#[derive(clap::Args)]
struct RunArgs {
    /// rosbag2 directory (metadata.yaml + .mcap files) or a bare .mcap file
    bag: PathBuf,
    /// Output dataset directory (written atomically: it appears only when complete)
    #[arg(long)]
    out: PathBuf,
    /// Config file (JSON or TOML); flags override it
    #[arg(long)]
    config: Option<PathBuf>,
    /// PointCloud2 topic to label (needed when the bag has several)
    #[arg(long)]
    lidar: Option<String>,
    /// Image topic to use as a camera (repeatable; default: every image topic)
    #[arg(long = "camera")]
    cameras: Vec<String>,
    /// CameraInfo topic for an image topic, as IMAGE_TOPIC=INFO_TOPIC (repeatable)
    #[arg(long = "camera-info", value_parser = parse_pair)]
    camera_info: Vec<(String, String)>,
    /// YOLOX ONNX model
    #[arg(long)]
    model: Option<PathBuf>,
    /// Detection score threshold
    #[arg(long)]
    score_threshold: Option<f32>,
    /// COCO classes to keep, comma separated
    #[arg(long, value_delimiter = ',')]
    classes: Option<Vec<String>>,
    /// Tiling of wide images
    #[arg(long, value_enum)]
    tiling: Option<TilingArg>,
    /// The paper's large-box filter: drop 2D boxes covering more than this share of the image
    #[arg(long)]
    max_box_fraction: Option<f32>,
    /// Denoising of the frustum points
    #[arg(long, value_enum)]
    denoise: Option<DenoiseArg>,
    /// k of k-means
    #[arg(long)]
    k: Option<usize>,
    /// Largest sweep–image stamp difference, ms
    #[arg(long)]
    sync_tolerance_ms: Option<f64>,
    /// Worker threads (0 = one per core)
    #[arg(long)]
    threads: Option<usize>,
    /// libonnxruntime.so (default: $ORT_DYLIB_PATH, then .ort/ as scripts/setup.sh installs it)
    #[arg(long, env = "LIDARLABEL_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    /// Replace an existing dataset at --out
    #[arg(long)]
    overwrite: bool,
    /// Print the summary as JSON instead of a table
    #[arg(long)]
    json: bool,
}

fn parse_pair(s: &str) -> Result<(String, String), String> {
    s.split_once('=')
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .ok_or_else(|| format!("expected IMAGE_TOPIC=INFO_TOPIC, got '{s}'"))
}

fn config_from(args: &RunArgs) -> Result<Config> {
    let mut cfg = match &args.config {
        Some(p) => Config::from_file(p)?,
        None => Config::default(),
    };
    if let Some(l) = &args.lidar {
        cfg.lidar = Some(l.clone());
    }
    if !args.cameras.is_empty() {
        cfg.cameras = args.cameras.clone();
    }
    for (img, info) in &args.camera_info {
        cfg.camera_info.insert(img.clone(), info.clone());
    }
    let d = &mut cfg.detector;
    if let Some(m) = &args.model {
        d.model = m.clone();
    }
    if let Some(t) = args.score_threshold {
        d.score_threshold = t;
    }
    if let Some(c) = &args.classes {
        d.classes = c.iter().map(|s| s.trim().to_string()).collect();
    }
    if let Some(t) = args.tiling {
        d.tiling = match t {
            TilingArg::Auto => Tiling::Auto,
            TilingArg::On => Tiling::On,
            TilingArg::Off => Tiling::Off,
        };
    }
    if let Some(f) = args.max_box_fraction {
        d.max_box_area_fraction = Some(f);
    }
    if let Some(m) = args.denoise {
        cfg.denoise.method = match m {
            DenoiseArg::None => DenoiseMethod::None,
            DenoiseArg::Kmeans => DenoiseMethod::Kmeans,
        };
    }
    if let Some(k) = args.k {
        cfg.denoise.k = k;
    }
    if let Some(t) = args.sync_tolerance_ms {
        cfg.sync.tolerance_ms = t;
    }
    if let Some(t) = args.threads {
        cfg.threads = t;
    }
    cfg.validate()?;
    Ok(cfg)
}

struct Bar(ProgressBar);

impl Progress for Bar {
    fn started(&self, total: usize) {
        self.0.set_length(total as u64);
    }
    fn frame_done(&self, done: usize, _total: usize) -> bool {
        self.0.set_position(done as u64);
        true
    }
}

fn print_summary(s: &Summary) {
    let pct = |a: u64, b: u64| {
        if b == 0 {
            0.0
        } else {
            100.0 * a as f64 / b as f64
        }
    };
    println!("labelled {} -> {}", s.bag, s.output);
    println!(
        "  lidar      {} (frame {})",
        s.lidar_topic, s.lidar_frame_id
    );
    for c in &s.cameras {
        println!(
            "  camera     {} {}x{} ({}): {} frames matched, {} unmatched, {} detections, mean skew {:.1} ms",
            c.name, c.width, c.height, c.topic, c.frames_matched, c.frames_unmatched, c.detections, c.mean_skew_ms
        );
    }
    println!(
        "  frames     {} ({} without any image in tolerance)",
        s.frames, s.frames_without_images
    );
    println!(
        "  points     {} total, {} in box frustums",
        s.points, s.points_in_frustums
    );
    println!(
        "  labelled   {} ({:.1}% of frustum points); removed by denoising {} ({:.1}%)",
        s.points_labelled,
        pct(s.points_labelled, s.points_in_frustums),
        s.points_removed,
        pct(s.points_removed, s.points_in_frustums)
    );
    let classes = s
        .objects_per_class
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect::<Vec<_>>()
        .join(", ");
    println!(
        "  objects    {} ({})",
        s.objects,
        if classes.is_empty() {
            "none".into()
        } else {
            classes
        }
    );
    let t = &s.stage_seconds;
    let per = |x: f64| {
        if s.frames == 0 {
            0.0
        } else {
            1000.0 * x / s.frames as f64
        }
    };
    println!(
        "  ms/frame   read {:.1}  decode {:.1}  detect {:.1}  project {:.2}  denoise {:.2}  boxes {:.2}  write {:.1}  (plan {:.0} ms)",
        per(t.read_s), per(t.decode_s), per(t.detect_s), per(t.project_s), per(t.denoise_s), per(t.boxes_s), per(t.write_s), t.plan_s * 1000.0
    );
    println!(
        "  wall       {:.2} s, {:.1} frames/s",
        s.wall_seconds, s.frames_per_second
    );
}

fn run(args: RunArgs) -> Result<()> {
    let cfg = config_from(&args)?;
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} labelling [{bar:40}] {pos}/{len} frames {per_sec} eta {eta}",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    let bar = Bar(bar);
    let opts = RunOptions {
        runtime: args.ort_lib.clone(),
        overwrite: args.overwrite,
    };
    let res = lidarlabel_worker::run(&args.bag, &args.out, &cfg, &opts, &bar);
    bar.0.finish_and_clear();
    let summary = res.with_context(|| format!("labelling {}", args.bag.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_summary(&summary);
    }
    Ok(())
}

fn topics(bag: PathBuf) -> Result<()> {
    let b = lidarlabel_worker::bag::Bag::open(&bag)?;
    for t in b.topics()? {
        println!("{:<50} {:<32} {}", t.name, t.type_name, t.count);
    }
    Ok(())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("LIDARLABEL_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let r = match cli.command {
        Command::Run(a) => run(*a),
        Command::Topics { bag } => topics(bag),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
