//! The end-to-end tests, one module per area, in one test binary: the workspace links it
//! once, where 23 binaries each linked the pipeline, the server and their dependencies.
//! `cargo test --test it -- service::` runs one area.

mod common;

mod access;
mod bad_input;
mod bags;
mod cameras;
mod crash;
mod dashboard;
mod detector;
mod detectors;
mod ego;
mod end_to_end;
mod eval;
mod export;
mod hostile;
mod install;
mod layouts;
mod limits;
mod multicam;
mod quality;
mod recordings;
mod scaleout;
mod schemas;
mod service;
mod split;
mod tracks;
