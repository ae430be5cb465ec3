//! A site's Zenoh router, opened through the zenoh API rather than `zenohd`: it is the
//! same zenoh (1.10.2, pinned) that every site process links, so the protocol never
//! drifts between router and clients; it needs no `cargo install zenohd` (about eight
//! minutes here) and no plugin loading; and it reads zenoh's own JSON5 configuration,
//! so TLS, access control and WAN endpoints are configured exactly as zenohd's would be.

pub mod pki;

use proto::net::{ZenohArgs, ZenohMode};
use zenoh::Wait;

/// Opens a router from `args` (a config file and/or flags); the mode is forced to
/// `router`, whatever the file says, so a client config can never be mistaken for one.
pub fn open(args: &ZenohArgs) -> anyhow::Result<zenoh::Session> {
    let args = ZenohArgs { mode: Some(ZenohMode::Router), ..args.clone() };
    let config = args.zenoh_config()?;
    zenoh::open(config).wait().map_err(|e| anyhow::anyhow!("cannot open the router: {e}"))
}

/// A router listening on `listen` and connecting to `connect` (other sites' routers),
/// without a file: what tests and the one-machine demo start.
pub fn open_at(listen: &[String], connect: &[String]) -> anyhow::Result<zenoh::Session> {
    open(&ZenohArgs { listen: listen.to_vec(), connect: connect.to_vec(), ..Default::default() })
}
