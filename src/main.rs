//! `lidarlabel`: the command line of the labelling pipeline.

mod doctor;
mod eval_cmd;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use lidarlabel_server::settings::ServiceArgs;
use lidarlabel_worker::{
    Config, DenoiseMethod, DetectorFamily, Progress, RunOptions, Summary, Tiling,
};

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
    /// Label a bag (rosbag2 directory, .mcap, ROS 1 .bag or .db3) into a dataset directory.
    Run(Box<RunArgs>),
    /// Run the labelling service: HTTP API, job store and in-process workers.
    Serve(Box<ServiceArgs>),
    /// Run workers on a data directory shared with `serve` (any number of processes).
    Worker(Box<ServiceArgs>),
    /// Score a dataset against KITTI or nuScenes ground truth (optionally labelling a bag first).
    Eval(Box<eval_cmd::EvalArgs>),
    /// Export a job, a dataset, or a `run` output directory as KITTI, OpenPCDet, Parquet or MCAP.
    Export(Box<ExportArgs>),
    /// API tokens of a data directory: create (shown once), list, revoke.
    Token(Box<TokenArgs>),
    /// Show what a run and the service would use here: ONNX Runtime, the default detector,
    /// the data directory, PostgreSQL and S3 settings.
    Doctor(Box<doctor::DoctorArgs>),
    /// List the topics of a bag with their types and message counts.
    Topics {
        /// rosbag2 directory, .mcap, ROS 1 .bag or rosbag2 .db3 (recognised by content)
        bag: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum DenoiseArg {
    None,
    Kmeans,
    Ground,
    Cluster,
    Geometric,
}

#[derive(Clone, Copy, ValueEnum)]
enum TilingArg {
    Auto,
    On,
    Off,
}

#[derive(Clone, Copy, ValueEnum)]
enum FamilyArg {
    Auto,
    Yolox,
    Yolov3,
    Yolov5,
    Yolov8,
}

#[derive(clap::Args)]
struct RunArgs {
    /// rosbag2 directory (metadata.yaml + .mcap or .db3 files), a bare .mcap or .db3, or a ROS 1
    /// .bag; recognised by content, not name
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
    /// Detector ONNX model (YOLOX, YOLOv3/v5 heads or the YOLOv8/YOLO11 layout)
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
    /// Denoising of the frustum points (default geometric)
    #[arg(long, value_enum)]
    denoise: Option<DenoiseArg>,
    /// k of k-means
    #[arg(long)]
    k: Option<usize>,
    /// Take the 2D boxes from elsewhere instead of the detector: kitti-label2:DIR (DIR/label_2/<id>.txt;
    /// sweep i takes the i-th id of --frames or of the bag's kitti_frame_ids), file:PATH (a
    /// sidecar .json/.parquet, as --write-detections writes it), topics (the bag's
    /// Detection2DArray topics, paired with the cameras by frame_id) or
    /// topics:IMAGE_TOPIC=DETECTION_TOPIC,...
    #[arg(long)]
    detections: Option<String>,
    /// Also write every 2D box of the run to this sidecar file (.json or .parquet), to replace
    /// the detector later with --detections file:PATH
    #[arg(long)]
    write_detections: Option<PathBuf>,
    /// Detector output layout (default auto: recognised from the model's output shapes)
    #[arg(long, value_enum)]
    family: Option<FamilyArg>,
    /// KITTI ids of the sweeps, comma separated (with --detections)
    #[arg(long, value_delimiter = ',')]
    frames: Option<Vec<String>>,
    /// Largest sweep–image stamp difference, ms
    #[arg(long)]
    sync_tolerance_ms: Option<f64>,
    /// Calibration overriding the bag's: [IMAGE_TOPIC=]FILE, a JSON/YAML calibration
    /// (schemas/calibration.schema.json), a KITTI calib.txt or a ROS camera_info YAML (repeatable)
    #[arg(long = "calibration")]
    calibration: Vec<String>,
    /// Rectify every camera's image before detection (config: camera_options)
    #[arg(long)]
    rectify: bool,
    /// Time offset added to an image topic's stamps before pairing, IMAGE_TOPIC=MS (repeatable)
    #[arg(long = "time-offset-ms", value_parser = parse_offset)]
    time_offset_ms: Vec<(String, f64)>,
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

fn service(args: ServiceArgs, serve: bool) -> Result<()> {
    let settings = args.resolve()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        if serve {
            lidarlabel_server::serve(settings).await
        } else {
            lidarlabel_server::work(settings).await
        }
    })
}

#[derive(clap::Args)]
struct TokenArgs {
    /// The service's data directory
    #[arg(
        long = "data",
        env = "LIDARLABEL_DATA",
        default_value = "lidarlabel-data",
        global = true
    )]
    data: PathBuf,
    /// The job store, as for `serve` [default: DATA/lidarlabel.db]
    #[arg(long, env = "LIDARLABEL_DATABASE", global = true)]
    database: Option<String>,
    #[command(subcommand)]
    action: TokenAction,
}

#[derive(Subcommand)]
enum TokenAction {
    /// Create a token and print it on stdout: it is shown only now (the database keeps its hash)
    Create {
        /// read: GET endpoints, events and the dashboard's views; admin: everything
        #[arg(long, default_value = "read", value_parser = ["read", "admin"])]
        scope: String,
        /// What the token is for (shown by `token list`)
        #[arg(long, default_value = "")]
        name: String,
    },
    /// List the tokens (ids, names, scopes, dates; never the tokens themselves)
    List,
    /// Revoke a token by id: the next request that carries it is refused
    Revoke {
        /// The token's id (tok_..., from `token list`)
        id: String,
    },
}

fn token_cmd(a: TokenArgs) -> Result<()> {
    use lidarlabel_server::auth;
    let settings = ServiceArgs::of_data(a.data.clone(), a.database.clone(), None).resolve()?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let (_, store) = lidarlabel_server::open_data(&settings).await?;
        let pool = store.pool();
        match a.action {
            TokenAction::Create { scope, name } => {
                let scope: auth::Scope = scope.parse().map_err(anyhow::Error::msg)?;
                let (t, secret) = auth::create(pool, scope, &name).await?;
                eprintln!(
                    "created {} token {}{} in {}; it is shown only this once:",
                    t.scope.as_str(),
                    t.id,
                    if name.is_empty() {
                        String::new()
                    } else {
                        format!(" ({name})")
                    },
                    a.data.display()
                );
                println!("{secret}");
            }
            TokenAction::List => {
                let tokens = auth::list(pool).await?;
                println!(
                    "{:<18} {:<6} {:<26} {:<26} NAME",
                    "ID", "SCOPE", "CREATED", "REVOKED"
                );
                for t in tokens {
                    println!(
                        "{:<18} {:<6} {:<26} {:<26} {}",
                        t.id,
                        t.scope.as_str(),
                        lidarlabel_server::job_db::rfc3339(t.created_at),
                        t.revoked_at
                            .map_or("-".into(), lidarlabel_server::job_db::rfc3339),
                        t.name
                    );
                }
            }
            TokenAction::Revoke { id } => {
                if auth::revoke(pool, &id).await? {
                    eprintln!("revoked {id}");
                } else {
                    eprintln!("{id} was already revoked");
                }
            }
        }
        anyhow::Ok(())
    })
}

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["job", "dataset", "input"])))]
struct ExportArgs {
    /// A succeeded job of the data directory
    #[arg(long)]
    job: Option<String>,
    /// A dataset of the data directory, by name or id
    #[arg(long)]
    dataset: Option<String>,
    /// A dataset directory written by `lidarlabel run` (its summary.json names the bag)
    #[arg(long)]
    input: Option<PathBuf>,
    /// The service's data directory
    #[arg(long, env = "LIDARLABEL_DATA", default_value = "lidarlabel-data")]
    data: PathBuf,
    /// The job store, as for `serve` [default: DATA/lidarlabel.db]
    #[arg(long, env = "LIDARLABEL_DATABASE")]
    database: Option<String>,
    /// Object storage, as for `serve` [default: the data directory]
    #[arg(long, env = "LIDARLABEL_STORAGE")]
    storage: Option<String>,
    /// kitti, kitti_tracking, openpcdet, parquet or mcap
    #[arg(long)]
    format: String,
    /// Output directory (written atomically)
    #[arg(long)]
    out: PathBuf,
    /// Split by frame or by job (for --job and --input; a dataset has its own)
    #[arg(long, default_value = "frame")]
    split: String,
    /// Share of frames (or jobs) in the val set
    #[arg(long, default_value_t = 0.2)]
    val_fraction: f64,
    /// Seed of the split
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera whose frame the KITTI labels use (default: the one looking most nearly forward),
    /// or `all`: one KITTI tree per camera, each under a directory named by the camera
    #[arg(long)]
    reference_camera: Option<String>,
    /// JSON file: {"map": {"car": "Car", ...}, "keep_unmapped": false, "rider_radius": 1.0}
    #[arg(long)]
    class_map: Option<PathBuf>,
    /// Leave out the boxes of lower quality (0-1; boxes.parquet `quality`), their points
    /// unlabelled
    #[arg(long, default_value_t = 0.0)]
    min_quality: f32,
    /// Replace an existing directory at --out
    #[arg(long)]
    overwrite: bool,
}

fn export_cmd(a: ExportArgs) -> Result<()> {
    use lidarlabel_server::routes::datasets::{Split, SplitBy};
    use lidarlabel_worker::export;
    let format: export::Format = a.format.parse()?;
    let split = Split {
        by: match a.split.as_str() {
            "frame" => SplitBy::Frame,
            "job" => SplitBy::Job,
            s => anyhow::bail!("--split {s}: expected frame or job"),
        },
        val_fraction: a.val_fraction,
        seed: a.seed,
    };
    anyhow::ensure!(
        (0.0..=1.0).contains(&a.val_fraction),
        "--val-fraction must be in [0, 1]"
    );
    let mut req = if let Some(dir) = &a.input {
        let text = std::fs::read_to_string(dir.join("summary.json"))
            .with_context(|| format!("{} is not a lidarlabel dataset", dir.display()))?;
        let s: serde_json::Value = serde_json::from_str(&text)?;
        let config: lidarlabel_worker::Config = serde_json::from_value(s["config"].clone())?;
        let frames = s["frames"].as_u64().unwrap_or(0) as u32;
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "dataset".into());
        let job = export::JobInput {
            job: name.clone(),
            dir: dir.clone(),
            bag: PathBuf::from(s["bag"].as_str().unwrap_or_default()),
            config,
            subsets: split.subsets(&name, frames),
            frames,
            // A directory on its own has no review; the service's datasets do.
            corrections: Default::default(),
        };
        let mut req = export::Request {
            name: name.clone(),
            format,
            jobs: vec![job],
            reference_camera: None,
            classes: export::ClassMap::default(),
            min_quality: 0.0,
            manifest: serde_json::Value::Null,
        };
        req.manifest = serde_json::json!({"name": name, "jobs": [{"id": name, "frames": frames, "config": s["config"], "bag": {"path": s["bag"]}}], "classes": export::mcap_class_list(&req)?, "split": split});
        req
    } else {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()?;
        rt.block_on(async {
            let settings =
                ServiceArgs::of_data(a.data.clone(), a.database.clone(), a.storage.clone());
            let (layout, store) = lidarlabel_server::open_data(&settings.resolve()?).await?;
            if let Some(job) = &a.job {
                anyhow::ensure!(
                    store.job(job).await?.is_some(),
                    "no job {job} in {}",
                    a.data.display()
                );
            }
            let ds = match (&a.job, &a.dataset) {
                (Some(job), _) => lidarlabel_server::routes::datasets::Dataset {
                    id: job.clone(),
                    name: job.clone(),
                    jobs: vec![job.clone()],
                    split: split.clone(),
                    frames: 0,
                    train_frames: 0,
                    val_frames: 0,
                    formats: vec![],
                    degraded: None,
                    require_review: false,
                    review: Default::default(),
                    created_at: String::new(),
                },
                (None, Some(d)) => lidarlabel_server::routes::datasets::find(&store, d)
                    .await?
                    .with_context(|| format!("no dataset {d} in {}", a.data.display()))?,
                _ => unreachable!("clap requires a source"),
            };
            lidarlabel_server::routes::datasets::request(&store, &layout, &ds, format)
                .await
                .map_err(|e| anyhow::anyhow!("{}", e.message))
        })?
    };
    req.reference_camera = a.reference_camera.clone();
    anyhow::ensure!(
        (0.0..=1.0).contains(&a.min_quality),
        "--min-quality must be in [0, 1], not {}",
        a.min_quality
    );
    req.min_quality = a.min_quality;
    if a.min_quality > 0.0 {
        req.manifest["min_quality"] = serde_json::Value::from(a.min_quality);
    }
    if let Some(p) = &a.class_map {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("class map {}", p.display()))?;
        req.classes =
            serde_json::from_str(&text).with_context(|| format!("class map {}", p.display()))?;
    }
    if a.out.exists()
        && std::fs::read_dir(&a.out)
            .map(|mut d| d.next().is_some())
            .unwrap_or(true)
        && !a.overwrite
    {
        anyhow::bail!(
            "{} already exists and is not empty (use --overwrite to replace it)",
            a.out.display()
        );
    }
    let parent = a
        .out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    std::fs::create_dir_all(parent)?;
    let tmp = tempfile::Builder::new()
        .prefix(".lidarlabel-export-")
        .tempdir_in(parent)?;
    let mut sink = export::DirSink {
        root: tmp.path().to_path_buf(),
    };
    let stats = export::export(&req, &mut sink)?;
    if a.out.exists() {
        std::fs::remove_dir_all(&a.out)?;
    }
    std::fs::rename(tmp.keep(), &a.out)?;
    println!(
        "exported {} frames, {} objects, {} files as {} into {}",
        stats.frames,
        stats.objects,
        stats.files,
        a.format,
        a.out.display()
    );
    Ok(())
}

fn parse_pair(s: &str) -> Result<(String, String), String> {
    s.split_once('=')
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .ok_or_else(|| format!("expected IMAGE_TOPIC=INFO_TOPIC, got '{s}'"))
}

fn parse_offset(s: &str) -> Result<(String, f64), String> {
    let (t, v) = s
        .split_once('=')
        .ok_or_else(|| format!("expected IMAGE_TOPIC=MS, got '{s}'"))?;
    let v: f64 = v
        .parse()
        .map_err(|_| format!("'{v}' is not a number of milliseconds"))?;
    Ok((t.to_string(), v))
}

/// `--calibration` flags into the config (files in order, after any of the config file).
pub(crate) fn add_calibration(cfg: &mut Config, flags: &[String]) {
    if flags.is_empty() {
        return;
    }
    let c = cfg.calibration.get_or_insert_with(Default::default);
    c.files.extend(
        flags
            .iter()
            .map(|f| lidarlabel_worker::CalibrationFileRef::parse_flag(f)),
    );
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
        d.model = Some(m.clone());
    }
    if let Some(f) = args.family {
        d.family = match f {
            FamilyArg::Auto => DetectorFamily::Auto,
            FamilyArg::Yolox => DetectorFamily::Yolox,
            FamilyArg::Yolov3 => DetectorFamily::Yolov3,
            FamilyArg::Yolov5 => DetectorFamily::Yolov5,
            FamilyArg::Yolov8 => DetectorFamily::Yolov8,
        };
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
            DenoiseArg::Ground => DenoiseMethod::Ground,
            DenoiseArg::Cluster => DenoiseMethod::Cluster,
            DenoiseArg::Geometric => DenoiseMethod::Geometric,
        };
    }
    if let Some(k) = args.k {
        cfg.denoise.k = k;
    }
    if let Some(d) = &args.detections {
        let mut det = lidarlabel_worker::DetectionsConfig::parse_flag(d)?;
        if let Some(f) = &args.frames {
            det.frames = f.clone();
        }
        cfg.detections = Some(det);
    }
    if let Some(t) = args.sync_tolerance_ms {
        cfg.sync.tolerance_ms = t;
    }
    if let Some(t) = args.threads {
        cfg.threads = t;
    }
    add_calibration(&mut cfg, &args.calibration);
    if args.rectify {
        cfg.camera_options.entry("*".into()).or_default().mode =
            lidarlabel_worker::CameraMode::Rectified;
    }
    for (topic, ms) in &args.time_offset_ms {
        cfg.camera_options
            .entry(topic.clone())
            .or_default()
            .time_offset_ms = *ms;
    }
    cfg.validate()?;
    Ok(cfg)
}

struct Bar(ProgressBar);

impl Progress for Bar {
    fn started(&self, total: usize) {
        self.0.set_length(total as u64);
    }
    fn frame_done(&self, r: &lidarlabel_worker::FrameReport) -> bool {
        self.0.set_position(r.done as u64);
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
        println!(
            "             {:?} mode, max skew {:.1} ms (offset {:.1} ms), calibration {}",
            c.mode, c.max_skew_ms, c.time_offset_ms, c.calibration_source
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
    let tr = &s.tracking;
    if tr.enabled {
        println!(
            "  tracks     {} ({} over several sweeps, longest {} sweeps; {} static and {} moving refined), {} segment(s)",
            tr.tracks, tr.multi_sweep_tracks, tr.longest, tr.refined_static, tr.refined_moving, tr.segments
        );
    }
    let t = &s.stage_seconds;
    let per = |x: f64| {
        if s.frames == 0 {
            0.0
        } else {
            1000.0 * x / s.frames as f64
        }
    };
    println!(
        "  ms/frame   read {:.1}  decode {:.1}  detect: onnx {:.1} + pre/post {:.1}  project {:.2}  denoise {:.2}  boxes {:.2}  track {:.2}  write {:.1}  (plan {:.0} ms)",
        per(t.read_s), per(t.decode_s), per(t.infer_s), per(t.detect_s), per(t.project_s), per(t.denoise_s), per(t.boxes_s), per(t.track_s), per(t.write_s), t.plan_s * 1000.0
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
        write_detections: args.write_detections.clone(),
        part: None,
        model: None,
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
    let b = lidarlabel_worker::Bag::open(&bag)?;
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
        Command::Serve(a) => service(*a, true),
        Command::Worker(a) => service(*a, false),
        Command::Eval(a) => eval_cmd::run(*a),
        Command::Export(a) => export_cmd(*a),
        Command::Token(a) => token_cmd(*a),
        Command::Topics { bag } => topics(bag),
        Command::Doctor(a) => doctor::run(*a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", said_once(&e));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes, each said once: the pipeline's errors already carry their
/// source's message ("x is not a valid MCAP file: Bad magic number"), so the plain chain
/// would say it twice.
fn said_once(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let s = cause.to_string();
        if out.contains(&s) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&s);
    }
    out
}
