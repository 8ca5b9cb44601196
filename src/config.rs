//! Command line and environment configuration.
pub fn main() -> std::process::ExitCode { std::process::ExitCode::SUCCESS }
