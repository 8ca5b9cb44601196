//! runtime
pub mod ort_env;
