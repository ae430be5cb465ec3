//! The field store: versioned patient field models and the scan-to-field pipeline.
//! It holds the pipeline ([`sdf`]: scan -> air mask -> signed distance, with
//! [`picture`]s to check it by eye; [`pipeline`]: -> a field model of `neural-field`,
//! certified -> a signed version in a store), signing [`keys`], the embedded store
//! ([`store`]: a redb catalogue and content-addressed payloads), serving over Zenoh
//! ([`serve`]) and mirroring between stores ([`mirror`], with [`numbering`] keeping
//! version numbers unique across them). Each is a library call with typed errors;
//! serving and mirroring take their shutdown flag as an argument. The `field-store`
//! binary (`src/bin/field-store/`) parses, calls these and prints.

pub mod keys;
pub mod mirror;
pub mod model;
pub mod numbering;
pub mod picture;
pub mod pipeline;
pub mod sdf;
pub mod serve;
pub mod store;
