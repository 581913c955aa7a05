//! Objects through time: the sweeps' own ego motion ([`ego`]), tracks across sweeps
//! ([`tracker`]) and each track's boxes refined from all its sweeps ([`refine`]).

pub mod ego;
mod refine;
mod tracker;

pub use refine::Refined;
pub use tracker::{FrameTracks, Tracker, TrackingSummary};
