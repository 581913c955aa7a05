//! Objects through time: the sweeps' own ego motion ([`ego`]), tracks across sweeps
//! ([`tracker`]), each track's boxes refined from all its sweeps ([`refine`]) and, asked for,
//! its boxes in the sweeps where the detector missed it ([`fill`]).

pub mod ego;
mod fill;
mod refine;
mod tracker;

pub use fill::{fill_of, label_fills, Fill};
pub use refine::Refined;
pub use tracker::{FrameTracks, Tracker, TrackingSummary};
