//! The field store: versioned patient field models and the scan-to-field pipeline.
//! It holds the pipeline (scan -> air mask -> signed distance, with pictures to check
//! them by eye; then the field models of `neural-field`), the built-in phantom, signing
//! keys, the embedded store ([`store`]: a redb catalogue and content-addressed payloads)
//! with its command-line verbs ([`catalogue`]), and serving over Zenoh ([`serve`]).

pub mod catalogue;
pub mod keys;
pub mod model;
pub mod picture;
pub mod sdf;
pub mod serve;
pub mod store;
