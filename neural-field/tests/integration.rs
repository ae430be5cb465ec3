//! neural-field's integration tests, one executable (each file a module, so the crate and
//! its dependencies are linked once).

mod foreign_artifact;
