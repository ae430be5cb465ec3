//! What is judged offline about the follower, apart from the service that drives the
//! arm (so `follower-site`, the real-time binary, links none of it): the closed-loop
//! study on a scan or the phantom ([`study`], `telefield study`), the recordings' audit
//! against the scan's exact distance along the whole tool ([`audit`], the demo's report
//! and the multi-site tests), and the simulated session that runs the follower's own
//! core on the simulated UR5e ([`simulated_session`]), which carries the study's guided
//! runs.

pub mod audit;
pub mod simulated_session;
pub mod study;
