//! ur5e's integration tests, one executable (each file a module).

mod rtde_driver;
