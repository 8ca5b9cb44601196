//! material-transfer: make existing PBR material maps take on the look of photos by optimising
//! the latent code of a tileable generator inside ONNX Runtime.

pub mod api;
pub mod cli;
pub mod engine;
pub mod error_code;
pub mod job;
pub mod jobs;
pub mod material;
pub mod runtime;
