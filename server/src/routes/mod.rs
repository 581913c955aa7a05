//! The API's routes, one module per resource; `crate::api::router` assembles them.

pub mod bags;
pub mod dashboard;
pub mod datasets;
pub mod detectors;
pub mod events;
pub mod jobs;
pub mod results;
pub mod review;
