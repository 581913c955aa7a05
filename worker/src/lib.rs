//! The lidarlabel pipeline: a ROS bag in, a labelled LiDAR dataset out. This crate knows
//! nothing of HTTP or SQL.
//!
//! One folder per stage of the data flow, bottom first; a stage imports only itself and the
//! stages below it (checked by `layers::every_stage_imports_only_itself_and_the_stages_below`):
//!
//! - [`input`]: bag formats (MCAP, rosbag2 SQLite, ROS 1), CDR, point clouds, images, archives
//! - [`calib`]: TF tree, lens models, calibration files, rectification
//! - [`config`]: the run config
//! - [`plan`]: topics, cameras, sweep–image pairs; a part of a split run
//! - [`detect`]: ONNX Runtime detectors, their models by name, boxes from elsewhere, the fate
//!   of every 2D box
//! - [`fusion`]: projection, frustums, ground, clusters, denoising, 3D boxes
//! - [`dataset`]: the Parquet tables and `summary.json`
//! - [`run`]: the run (threads, progress), split runs and their assembly, the job loop;
//!   [`job_config`]: a job's config as the service receives it
//! - [`export`], [`view`], [`eval`]: what reads a dataset back

mod calib;
mod config;
mod cputime;
mod dataset;
mod detect;
pub mod eval;
pub mod export;
mod fusion;
mod input;
mod job_config;
mod num;
mod plan;
mod run;
mod track;
mod view;

#[cfg(test)]
mod layers;

// The API: what the server, the CLI, benches, fuzz targets and tests may use. The stages are
// private; their other items are the crate's own. `eval` and `export` are namespaces of
// their own (a report and the export formats), as are the ROS messages and split runs.

// Bags in.
pub use input::archive::{unpack as unpack_archive, ArchiveError, ArchiveKind, ArchiveLimits};
pub use input::bag::{
    mcap_chunk_records, mcap_split_records, mcap_window_records, Bag, BagError, FileKind,
    MessageRef, Wire,
};
pub use input::cloud::{decode_cloud, Cloud};
pub use input::image::{
    decode_compressed, decode_raw, load_file as load_image, RgbImage,
    MAX_PIXELS as MAX_IMAGE_PIXELS,
};
pub use input::msgs;
pub use input::ros1::MAGIC as ROS1_MAGIC;

// Calibration.
pub use calib::file::{
    load_file as load_calibration_file, parse_text as parse_calibration_text, CameraCalibration,
};
pub use calib::rectify::Rectifier;
pub use calib::{CameraCalib, CameraModel, Distortion, DISTORTION_MODELS};

// The run and its config.
pub use config::{
    CalibrationConfig, CalibrationFileRef, CameraMode, Config, DenoiseMethod, DetectionsConfig,
    DetectorFamily, Tiling, TrackingConfig,
};
pub use job_config::{check as check_job_config, JobConfig, JOB_CONFIG_SCHEMA};
pub use plan::part::{Part, PartRecord, MAX_PARTS, PART_RECORD};
pub use plan::{plan, Plan};
pub use run::jobs::{
    work, Budget, Claim, Control, JobQueue, JobResult, QueueError, Work, WorkerOptions,
};
pub use run::pipeline::{run, FrameReport, Progress, Quiet, RunOptions, Summary};
pub use run::split;

// Detection.
pub use detect::external::{sidecar_batch, SidecarEntry};
pub use detect::models::{
    embedded_record, is_model_name, Model, ModelRecord, Models, EMBEDDED_MODEL_NAME,
};
pub use detect::optimized::default_dir as optimized_models_dir;
pub use detect::runtime::{locate as locate_runtime, Located as RuntimeLocation};
pub use detect::{
    init_runtime, iou, letterbox, letterbox_planes, letterbox_with, loaded_runtime, passes,
    push_planes, Detection, Detector, Head, Preprocess, COCO_CLASSES,
};

// Fusion.
pub use fusion::boxfit::Box3d;
/// How far to trust a box (`quality` and `flags` of boxes.parquet), and the model's fit.
pub use fusion::quality;
pub use fusion::{label_frame, project, CameraView, FrameLabels, Instance, Projected};

// Through time.
pub use track::ego::{register as register_sweeps, static_points, EgoMotion, EgoParams, Motion};
pub use track::{FrameTracks, TrackingSummary};

// The dataset, and what reads it back.
pub use dataset::{
    boxes_schema, candidates_schema, frames_schema, points_schema, BoxRow, DatasetWriter, Review,
    Source as BoxSource,
};
pub use view::{encode_png, FrameViewer, ViewError};

/// Everything that can stop a run, each with the reason a user needs.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Bag(#[from] input::bag::BagError),
    #[error("{topic}: {source}")]
    Decode {
        topic: String,
        #[source]
        source: input::msgs::DecodeError,
    },
    #[error("frame {frame} ({topic}): {source}")]
    Cloud {
        frame: u32,
        topic: String,
        #[source]
        source: input::cloud::CloudError,
    },
    #[error("{topic}: {source}")]
    Image {
        topic: String,
        #[source]
        source: input::image::ImageError,
    },
    #[error(transparent)]
    Calib(#[from] calib::CalibError),
    #[error(transparent)]
    CalibFile(#[from] calib::file::CalibFileError),
    #[error(transparent)]
    Detect(#[from] detect::DetectError),
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    #[error(transparent)]
    External(#[from] detect::external::ExternalError),
    #[error(transparent)]
    Dataset(#[from] dataset::DatasetError),
    /// The bag lacks what the run needs (no LiDAR topic, no camera, no CameraInfo, ...).
    #[error("{0}")]
    Topics(String),
    #[error("the run was canceled")]
    Canceled,
    #[error("a pipeline thread failed: {0}")]
    Thread(String),
}

/// A plan's refusal is the run's, variant for variant.
impl From<plan::PlanError> for Error {
    fn from(e: plan::PlanError) -> Self {
        use plan::PlanError as P;
        match e {
            P::Bag(e) => Error::Bag(e),
            P::Decode { topic, source } => Error::Decode { topic, source },
            P::Calib(e) => Error::Calib(e),
            P::CalibFile(e) => Error::CalibFile(e),
            P::Topics(m) => Error::Topics(m),
        }
    }
}
