//! The follower site: the service that runs beside the UR5e (`follower-site run`), the
//! shells around the follower's pure core (`follower-core`) and the UR5e's drivers
//! (`ur5e`): the fixed-rate control thread ([`control_loop`]), the Zenoh service
//! ([`service`]), the config and its validation ([`config`]), the verified field load
//! (fetched from a store by `field-client`), MCAP recording and replay, the simulated
//! UR5e as a process ([`sim_command`]). Also the command monitor, the recordings' audit
//! and the offline closed-loop guidance study, whose guided runs are the core on the
//! simulated arm ([`simulated_session`]).

pub mod audit;
pub mod config;
pub mod control_loop;
pub mod field;
pub mod monitor;
pub mod recording;
pub mod service;
pub mod sim_command;
pub mod simulated_session;
pub mod study;
