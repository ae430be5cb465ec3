//! The whole system on one machine: [`demo`] runs the sites as the separate processes
//! they are at hospitals and reports on the session; [`processes`] starts and stops them.

pub mod demo;
pub mod figures;
pub mod processes;
pub mod report;
