//! The follower site: the service that runs beside the UR5e (`follower-site run`), the
//! shells around the follower's pure core (`follower-core`) and the UR5e's drivers
//! (`ur5e`): the fixed-rate control thread ([`control_loop`]), the Zenoh service
//! ([`service`]), the config and its validation ([`config`]), the verified field load
//! (fetched from a store by `field-client`), MCAP recording and replay, the simulated
//! UR5e as a process ([`sim_command`]), and the command monitor. What is judged offline
//! (the study, the recordings' audit) is `follower-analysis`.

pub mod config;
pub mod control_loop;
pub mod field;
pub mod monitor;
pub mod recording;
pub mod service;
pub mod sim_command;
pub mod view;
