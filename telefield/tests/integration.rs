//! telefield's integration tests, one executable (each file a module): the demo's and
//! the study's command lines as a user runs them.

mod cli;
mod study;
