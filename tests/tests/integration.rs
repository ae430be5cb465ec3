//! tests's integration tests, one executable (each file a module, so the crate and
//! its dependencies are linked once).

mod faults;
mod field_store_mirror;
mod field_store_serve;
mod follower_service;
mod leader_service;
mod monitor;
mod security;
mod wan;
