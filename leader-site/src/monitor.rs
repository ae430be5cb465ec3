//! `leader-site monitor`: subscribes to one robot's state and feedback streams and prints
//! each message as the leader sees it, decoded and validated, one JSON line each.

use proto::net::{MonitorArgs, ZenohArgs};
use proto::{keys, FollowerState, HapticFeedback, ValidationContext, ValidationLimits};

/// Prints each received state and feedback message to `out` until a limit is reached.
pub fn run(
    zenoh: &ZenohArgs,
    args: &MonitorArgs,
    out: &mut impl std::io::Write,
) -> Result<u64, proto::net::MonitorError> {
    let streams = [keys::state(&args.robot)?, keys::feedback(&args.robot)?];
    let session = proto::net::open_session(zenoh)?;
    tracing::info!(state = %streams[0], feedback = %streams[1], "monitoring follower");
    let printed = proto::net::monitor(&session, &streams, args, out, |index, bytes| {
        let ctx = ValidationContext::now(ValidationLimits::default());
        if index == 0 {
            proto::describe::<FollowerState>(bytes, &ctx)
        } else {
            proto::describe::<HapticFeedback>(bytes, &ctx)
        }
    })?;
    Ok(printed)
}
