//! Service routes: liveness, readiness (every worker's runner built), the model bundle, metrics and the contract.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::Json;
use serde_json::{json, Value};

use super::AppState;
use crate::service::WorkerStatus;

/// `proto/openapi.yaml` as JSON, converted when the binary was built (build.rs).
pub const OPENAPI_JSON: &str = include_str!(concat!(env!("OUT_DIR"), "/openapi.json"));

pub(super) async fn openapi() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI_JSON)
}

/// Prometheus text format: queue depth, running jobs, finished jobs by state, job and step
/// durations, upload sizes.
pub(super) async fn metrics(State(app): State<AppState>) -> impl IntoResponse {
    let svc = app.service();
    let text = svc.metrics().render(svc.gauges());
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
}

pub(super) async fn health() -> Json<Value> {
    Json(json!({"status": "ok"}))
}

/// 200 once every worker built its runner (graphs loaded, sessions created) and storage works;
/// 503 with the reason before that, when one failed, or while job outcomes cannot be stored or
/// the data folder was replaced, so a load balancer never sends jobs to a server that would
/// only queue or lose them.
pub(super) async fn ready(State(app): State<AppState>) -> (StatusCode, Json<Value>) {
    let workers: Vec<WorkerStatus> = app.service().health().borrow().clone();
    let problems: Vec<String> = workers
        .iter()
        .enumerate()
        .filter_map(|(i, w)| match w {
            WorkerStatus::Starting => Some(format!("worker {i} is still loading the model bundle")),
            WorkerStatus::Failed { error } => Some(format!("worker {i} could not start: {error}")),
            WorkerStatus::Stopped => Some(format!("worker {i} has stopped")),
            _ => None,
        })
        .collect();
    let shutting_down = app.service().is_shutting_down();
    let storage = app
        .service()
        .storage_problem()
        .map(|why| crate::service::store::without_paths(&why));
    let ready = problems.is_empty() && !shutting_down && storage.is_none();
    let reason = if shutting_down {
        Some("the server is shutting down".to_string())
    } else if let Some(why) = &storage {
        Some(format!("storage: {why}"))
    } else {
        problems.first().cloned()
    };
    let status = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    // An open route: what each worker does, not which job (job ids are for their submitters).
    let workers: Vec<Value> = workers
        .iter()
        .map(|w| match w {
            WorkerStatus::Busy { .. } => json!({"status": "busy"}),
            other => json!(other),
        })
        .collect();
    (
        status,
        Json(json!({"ready": ready, "reason": reason, "workers": workers})),
    )
}

/// The bundle as the manifest describes it: what runs, at which resolution, with which weights.
pub(super) async fn models(State(app): State<AppState>) -> Json<Value> {
    let m = &app.inner.manifest;
    let graphs: Vec<Value> = match m.get("graphs") {
        Some(Value::Object(g)) => g
            .iter()
            .map(|(name, g)| {
                json!({"name": name, "kind": g.get("kind"), "purpose": g.get("purpose"), "resolution": g.get("resolution")})
            })
            .collect(),
        Some(Value::Array(a)) => a.clone(),
        _ => Vec::new(),
    };
    let weights = m.get("weights").cloned().unwrap_or(Value::Null);
    let model = json!({
        "name": m.get("name"),
        "description": m.get("description"),
        "format_version": m.get("format_version"),
        "resolution": m.get("resolution"),
        "refine_resolution": m.get("refine_resolution"),
        "refine_resolutions": m.get("refine_resolutions"),
        "graphs": graphs,
        "weights": weights,
        "provenance": m.pointer("/weights/provenance").cloned().unwrap_or(Value::Null),
        "defaults": app.inner.defaults,
    });
    Json(json!({"models": [model]}))
}
