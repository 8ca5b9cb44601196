//! material-transfer: make existing PBR material maps take on the look of photos by optimising
//! the maps per pixel or the latent code of a tileable generator inside ONNX Runtime.
//!
//! `cli` puts the program together; below it the HTTP layer (`api`), the job system (`service`),
//! the engine (`engine`), what a job is to the engine (`job`), ONNX Runtime (`runtime`), map
//! and photo I/O (`material`, beside `runtime`) and the error-code table (`error_code`); each
//! imports only modules further down that list (`tests/layering.rs`).

pub mod api;
pub mod cli;
pub mod engine;
pub mod error_code;
pub mod job;
pub mod material;
pub mod runtime;
pub mod service;
