//! What is judged offline about the follower, apart from the service that drives the
//! arm (so `follower-site`, the real-time binary, links none of it): the closed-loop
//! study on a scan or the phantom ([`study`], `telefield study`), the recordings' audit
//! against the scan's exact distance along the whole tool ([`audit`], the demo's report
//! and the multi-site tests), and the simulated session that runs the follower's own
//! core on the simulated UR5e ([`simulated_session`]), which carries the study's guided
//! runs.
//!
//! The study's parts: [`closed_loop`] (scripted operator, a follower at a fixed rate,
//! clearance against the scan's ground truth, S8), [`route`] (the operator's route found
//! in the scan, the deepest anterior approach into enclosed air, and the walls to push
//! against), [`runs`] (every guidance at every `d_safe` on the same script, with reach)
//! and [`primitive`] (the source method's baseline, spheres of air fitted to the scan,
//! behind the same field interface).

pub mod audit;
pub mod closed_loop;
pub mod primitive;
pub mod report;
pub mod route;
pub mod runs;
pub mod simulated_session;
pub mod study;

/// The scripted operator the closed loop plays ([`closed_loop::simulate`] takes its
/// types), for callers that build its route and script.
pub use scripted_operator;
