//! One job's optimisation inside ONNX Runtime: the inputs prepared, projection, transfer
//! (latent or per pixel) and refinement as steps of one loop (Adam, sampling from the job seed,
//! checkpoints), and the outputs.

pub mod adam;
pub mod checkpoint;
pub mod graphs;
pub mod inputs;
mod job_run;
pub mod latent;
pub mod light;
mod optimise;
pub mod outputs;
mod prepare;
mod quality;
mod rss;
mod runner;
pub mod sampling;
pub mod step;
pub mod style;
pub mod variables;

pub use graphs::Graphs;
pub use runner::{runner_factory, EngineRunner};
