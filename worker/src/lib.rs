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

pub mod calib;
pub mod config;
pub mod dataset;
pub mod detect;
pub mod eval;
pub mod export;
pub mod fusion;
pub mod input;
pub mod job_config;
pub mod plan;
pub mod run;
pub mod view;

#[cfg(test)]
mod layers;

pub use config::Config;
pub use run::pipeline::{run, FrameReport, Progress, RunOptions, Summary};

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
