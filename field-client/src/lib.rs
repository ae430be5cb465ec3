//! The client side of the field store's Zenoh protocol, shared by the follower (which
//! fetches its session's field) and by stores mirroring each other: [`list_versions`]
//! asks every reachable store what it holds, [`fetch_field`] brings one version into a
//! model folder, every payload checked against the signed manifest's hashes.

pub mod fetch;
pub mod listing;

pub use fetch::{fetch_field, Fetched};
pub use listing::{list_versions, ListedField};
