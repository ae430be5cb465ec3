//! field-training's integration tests, one executable (each file a module).

mod training;
