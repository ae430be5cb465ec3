//! Guidance: the follower's per-cycle safety QP (DESIGN.md "Guidance"). It turns the
//! velocity a command asks for into the closest velocity that lets no sample point of
//! the tool approach tissue faster than `eta (d - d_safe)`, within speed limits.
//!
//! - [`settings`]: `d_safe`, `eta`, `lambda`, `mu` and the speed limits, with units and
//!   validation.
//! - [`tool`]: the straight stick of the source method and any rigid tool given as
//!   sample points in the flange frame.
//! - [`qp`]: the point and rigid-tool problems, built once and updated in place each
//!   cycle, solved by the dense interior-point method of [`dense_ipm`] with clarabel as
//!   reference and fallback; outcomes are values and the caller holds on anything
//!   but [`qp::Outcome::Solved`] (S6).
//! - [`clock`]: the monotonic clock a solve reads, passed in (recorded and replayed by
//!   the follower).
//! - [`clearance`]: the whole tool's clearance against a reference distance (S8).
//! - [`closed_form`]: the point model's exact solution for one constraint, the
//!   cross-check of the solver.
//! - [`closed_loop`]: the study's simulation: scripted operator, guidance at a fixed
//!   rate, kinematic integration, clearance against the scan's ground truth (S8).
//! - [`route`]: the operator's route found in the scan (the deepest anterior approach
//!   into enclosed air) and the walls to push against.
//! - [`study`]: every guidance at every `d_safe` on the same script, with reach.
//! - [`primitive`]: the baseline of the source method, spheres of air fitted to the
//!   scan, behind the same field interface.

pub mod clearance;
pub mod clock;
pub mod closed_form;
pub mod closed_loop;
pub mod dense_ipm;
pub mod primitive;
pub mod qp;
pub mod route;
pub mod settings;
pub mod study;
pub mod testing;
pub mod tool;
pub mod vec3;

pub use clock::{Clock, MonotonicClock};
pub use qp::{GuidanceQp, Method, NonFinite, Outcome, Solution, SolveMode};
pub use settings::GuidanceSettings;
pub use tool::Tool;
