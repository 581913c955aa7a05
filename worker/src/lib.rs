//! The lidarlabel pipeline: a ROS 2 bag in, a labelled LiDAR dataset out.
//!
//! Stages, each a module with one job, composed by [`pipeline`]:
//! [`bag`] → [`msgs`] (CDR) → [`cloud`] / [`image`] → [`plan`] (topics, calibration, sync)
//! → [`detect`] (YOLOX via ONNX Runtime) → [`fusion`] (projection, frustums, [`denoise`],
//! [`boxfit`]) → [`dataset`] (Parquet). This crate knows nothing of HTTP or SQL.

pub mod archive;
pub mod bag;
pub mod beyond;
pub mod boxfit;
pub mod calib;
pub mod calib_file;
pub mod candidates;
pub mod cloud;
pub mod cluster;
pub mod config;
pub mod dataset;
pub mod db3;
pub mod denoise;
pub mod detect;
pub mod eval;
pub mod export;
pub mod external;
pub mod fusion;
pub mod ground;
pub mod image;
pub mod job_config;
pub mod jobs;
pub mod kitti;
pub mod models;
pub mod msgs;
pub mod pipeline;
pub mod plan;
pub mod rectify;
pub mod ros1;
pub mod split;
pub mod view;
pub mod wire;

pub use config::Config;
pub use pipeline::{run, FrameReport, Progress, RunOptions, Summary};

/// Everything that can stop a run, each with the reason a user needs.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Bag(#[from] bag::BagError),
    #[error("{topic}: {source}")]
    Decode {
        topic: String,
        #[source]
        source: msgs::DecodeError,
    },
    #[error("frame {frame} ({topic}): {source}")]
    Cloud {
        frame: u32,
        topic: String,
        #[source]
        source: cloud::CloudError,
    },
    #[error("{topic}: {source}")]
    Image {
        topic: String,
        #[source]
        source: image::ImageError,
    },
    #[error(transparent)]
    Calib(#[from] calib::CalibError),
    #[error(transparent)]
    CalibFile(#[from] calib_file::CalibFileError),
    #[error(transparent)]
    Detect(#[from] detect::DetectError),
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    #[error(transparent)]
    External(#[from] external::ExternalError),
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
