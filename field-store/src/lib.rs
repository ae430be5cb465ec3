//! The field store: versioned patient field models and the scan-to-field pipeline.
//! So far it holds the first stages of that pipeline (scan -> air mask -> signed
//! distance, with pictures to check them by eye) and the built-in phantom.

pub mod picture;
pub mod sdf;
