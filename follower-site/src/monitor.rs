//! `follower-site monitor`: subscribes to one robot's command stream and prints every
//! command as the follower sees it, decoded and validated, one JSON line each.

use proto::net::{MonitorArgs, ZenohArgs};
use proto::{keys, LeaderCommand, ValidationContext, ValidationLimits};

/// Prints each received command to `out` until `args`' limits are reached.
pub fn run(
    zenoh: &ZenohArgs,
    args: &MonitorArgs,
    out: &mut impl std::io::Write,
) -> Result<u64, proto::net::MonitorError> {
    let key = keys::command(&args.robot)?;
    let session = proto::net::open_session(zenoh)?;
    tracing::info!(%key, "monitoring commands");
    let printed = proto::net::monitor(&session, &[key], args, out, |_, bytes| {
        proto::describe::<LeaderCommand>(bytes, &ValidationContext::now(ValidationLimits::default()))
    })?;
    Ok(printed)
}
