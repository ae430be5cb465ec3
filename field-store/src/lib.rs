//! The field store: versioned patient field models and the scan-to-field pipeline.
//! It holds the pipeline (scan -> air mask -> signed distance, with pictures to check
//! them by eye; then the field models of `neural-field`), the built-in phantom, signing
//! keys, the embedded store ([`store`]: a redb catalogue and content-addressed payloads)
//! with its command-line verbs ([`catalogue`]), serving over Zenoh ([`serve`]) and
//! mirroring between stores ([`mirror`], with [`numbering`] keeping version numbers
//! unique across them).

pub mod catalogue;
pub mod keys;
pub mod mirror;
pub mod model;
pub mod numbering;
pub mod picture;
pub mod sdf;
pub mod serve;
pub mod store;
