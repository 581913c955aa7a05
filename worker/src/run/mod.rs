//! A run of the pipeline over a bag ([`pipeline`]), a bag cut into parts and the parts'
//! datasets assembled into one ([`split`]), and the job loop of a worker ([`jobs`]).

pub mod jobs;
pub mod pipeline;
pub mod split;
