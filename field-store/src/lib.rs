//! The field store: versioned patient field models and the scan-to-field pipeline.
//! So far it holds the pipeline (scan -> air mask -> signed distance, with pictures to
//! check them by eye; then the field models of `neural-field`) and the built-in phantom.

pub mod keys;
pub mod model;
pub mod picture;
pub mod sdf;
pub mod serve;
