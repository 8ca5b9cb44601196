//! Every integration test, built as one test binary: one compile of `common/` and one link
//! instead of one per file (`autotests = false` in Cargo.toml). Run one file's tests with
//! `cargo test --test integration e2e_kill9::`.
//!
//! In process: `api_routes`, `api_ops`, `bad_input`, `contract` (the router through
//! `tower::ServiceExt::oneshot`), `engine`, `results` (what the maps of a job are like),
//! `pg_store`, `fuzz_replay`, `layering`.
//! End to end (the real binary on port 0, driven with curl): `e2e_*`.

mod common;

mod api_ops;
mod api_routes;
mod bad_input;
mod contract;
mod engine;
mod fuzz_replay;
mod layering;
mod pg_store;
mod results;

mod e2e_animation;
mod e2e_bad_input;
mod e2e_hostile;
mod e2e_jobs;
mod e2e_kill9;
mod e2e_ops;
mod e2e_replicas;
mod e2e_run;
