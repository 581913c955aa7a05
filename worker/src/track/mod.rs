//! Objects through time. So far the sweeps' own ego motion ([`ego`]), on which tracking
//! across sweeps (issue 19) is to build; nothing of the run calls it yet.

pub mod ego;
