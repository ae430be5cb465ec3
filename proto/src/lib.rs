//! Telefield's vocabulary: the messages that cross the network, their key expressions,
//! their codec and the validation every receiver applies before trusting them.
//!
//! Everything here is plain data and pure functions, apart from [`net`], which turns the
//! command-line block every binary shares into a Zenoh configuration.
//!
//! Conventions (see `shared/DESIGN.md`): SI units, quaternions `x, y, z, w`, timestamps
//! as `u64` nanoseconds since the UNIX epoch from the sender's clock.

pub mod codec;
pub mod geometry;
#[cfg(feature = "zenoh")]
pub mod keys;
pub mod messages;
#[cfg(feature = "zenoh")]
pub mod net;
pub mod signing;
pub mod validate;

pub use codec::{decode, describe, encode, encode_into, from_json, to_json, DecodeError, EncodeError, WireMessage};
pub use geometry::{Aabb, Pose, Quaternion, Vector3};
pub use messages::*;
pub use validate::{Validate, ValidationContext, ValidationError, ValidationLimits};
