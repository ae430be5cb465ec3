//! A site's Zenoh router, opened through the zenoh API rather than `zenohd`: it is the
//! same zenoh (1.10.2, pinned) that every site process links, so the protocol never
//! drifts between router and clients; it needs no `cargo install zenohd` (about eight
//! minutes here) and no plugin loading; and it reads zenoh's own JSON5 configuration,
//! so TLS, access control and WAN endpoints are configured exactly as zenohd's would be.

pub mod pki;

use std::time::{Duration, Instant};

use proto::net::{SessionError, ZenohArgs, ZenohMode};
use zenoh::Wait;

/// Opens a router from `args` (a config file and/or flags); the mode is forced to
/// `router`, whatever the file says, so a client config can never be mistaken for one.
pub fn open(args: &ZenohArgs) -> Result<zenoh::Session, SessionError> {
    proto::net::open_session(&ZenohArgs { mode: Some(ZenohMode::Router), ..args.clone() })
}

/// A router from a zenoh configuration already in hand (a shipped file loaded and
/// changed as data); its mode is forced to `router`, as [`open`] forces it.
pub fn open_config(mut config: zenoh::Config) -> Result<zenoh::Session, SessionError> {
    config
        .insert_json5("mode", "\"router\"")
        .map_err(|e| SessionError::Open(format!("cannot make the config a router's: {e}")))?;
    zenoh::open(config).wait().map_err(|e| SessionError::Open(e.to_string()))
}

/// A router listening on `listen` and connecting to `connect` (other sites' routers),
/// without a file: what tests and the one-machine demo start.
pub fn open_at(listen: &[String], connect: &[String]) -> Result<zenoh::Session, SessionError> {
    open(&ZenohArgs { listen: listen.to_vec(), connect: connect.to_vec(), ..Default::default() })
}

/// [`open`], tried again every 200 ms for up to `within` while it fails: a router
/// coming back on the endpoint it had, whose port the system may not have released yet.
pub fn reopen(args: &ZenohArgs, within: Duration) -> Result<zenoh::Session, SessionError> {
    let deadline = Instant::now() + within;
    loop {
        match open(args) {
            Err(e) if Instant::now() < deadline => {
                tracing::debug!("the router cannot open yet: {e}");
                std::thread::sleep(Duration::from_millis(200));
            }
            result => return result,
        }
    }
}

/// The endpoints `router` listens on, as bound: a listener configured on port 0 (the
/// way tests and the one-machine demo listen) shows the port the system gave it. Who
/// must tell others where to connect reads it here, rather than choosing a port
/// before anything binds it, which another process can take in between.
pub fn listening(router: &zenoh::Session) -> Vec<String> {
    router.info().locators().wait().iter().map(|locator| locator.to_string()).collect()
}

/// The first of [`listening`]'s endpoints on `protocol` (`tcp`, `udp`, `tls`), without
/// its metadata (what follows `?`): where a client connects.
pub fn listening_on(router: &zenoh::Session, protocol: &str) -> Option<String> {
    endpoint_on(&listening(router), protocol)
}

/// The first of `endpoints` on `protocol`, without its metadata: where a client of a
/// router that said where it listens (`site-router` prints it) connects.
pub fn endpoint_on(endpoints: &[String], protocol: &str) -> Option<String> {
    let prefix = format!("{protocol}/");
    endpoints
        .iter()
        .find(|endpoint| endpoint.starts_with(&prefix))
        .map(|endpoint| endpoint.split('?').next().unwrap_or_default().to_owned())
}

/// The port of an endpoint such as `tcp/127.0.0.1:7447` or `udp/[::1]:7448?rel=1`.
pub fn port_of(endpoint: &str) -> Option<u16> {
    let address = endpoint.split('?').next()?;
    address.rsplit_once(':')?.1.parse().ok()
}
