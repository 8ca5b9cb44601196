//! `proto/openapi.yaml` against the code: routes both ways, error codes, the JSON the server sends validated against the schemas, and insta snapshots of every shape.

use crate::common;

use std::collections::BTreeSet;

use axum::body::Body;
use axum::http::{Method, Request, StatusCode};
use common::inproc::{parse_sse, Options, TestApp};
use material_transfer::api::{ApiError, ROUTES};
use material_transfer::error_code::ErrorCode;
use serde_json::{json, Value};

const METHODS: [&str; 5] = ["GET", "POST", "PUT", "DELETE", "PATCH"];

fn openapi() -> Value {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/proto/openapi.yaml"))
        .unwrap();
    serde_yaml::from_str(&text).expect("proto/openapi.yaml parses")
}

fn documented_operations(doc: &Value) -> BTreeSet<(String, String)> {
    let mut ops = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for m in METHODS {
            if item.get(m.to_ascii_lowercase()).is_some() {
                ops.insert((m.to_string(), path.clone()));
            }
        }
    }
    ops
}

fn concrete(path: &str) -> String {
    path.replace("{id}", "00000000-0000-4000-8000-000000000000")
        .replace("{name}", "albedo.png")
}

#[test]
fn document_is_openapi_3_1() {
    let doc = openapi();
    assert_eq!(doc["openapi"], "3.1.0");
    // Every $ref points at something.
    fn refs(v: &Value, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => {
                if let Some(Value::String(r)) = m.get("$ref") {
                    out.push(r.clone());
                }
                m.values().for_each(|x| refs(x, out));
            }
            Value::Array(a) => a.iter().for_each(|x| refs(x, out)),
            _ => {}
        }
    }
    let mut all = Vec::new();
    refs(&doc, &mut all);
    for r in all {
        let pointer = r.strip_prefix('#').expect("local refs only");
        assert!(doc.pointer(pointer).is_some(), "dangling $ref {r}");
    }
}

#[test]
fn route_table_matches_the_document() {
    let doc = openapi();
    let table: BTreeSet<(String, String)> = ROUTES
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(
        table,
        documented_operations(&doc),
        "api::ROUTES and proto/openapi.yaml list different operations"
    );
}

#[tokio::test]
async fn router_serves_exactly_the_documented_operations() {
    let doc = openapi();
    let app = TestApp::new(Options::default());
    let documented = documented_operations(&doc);
    let paths: BTreeSet<String> = documented.iter().map(|(_, p)| p.clone()).collect();
    for path in &paths {
        for m in METHODS {
            let req = Request::builder()
                .method(Method::from_bytes(m.as_bytes()).unwrap())
                .uri(concrete(path))
                .body(Body::empty())
                .unwrap();
            let r = app.send(req).await;
            let code = serde_json::from_slice::<Value>(&r.body)
                .ok()
                .and_then(|v| v["code"].as_str().map(str::to_string));
            let routed = !matches!(
                code.as_deref(),
                Some("route_not_found") | Some("method_not_allowed")
            );
            let is_documented = documented.contains(&(m.to_string(), path.clone()));
            assert_eq!(
                routed, is_documented,
                "{m} {path}: answered {} {:?}",
                r.status, code
            );
            if !is_documented {
                assert_eq!(r.status, StatusCode::METHOD_NOT_ALLOWED, "{m} {path}");
            }
        }
    }
    app.get("/not/in/the/document")
        .await
        .expect_error(404, "route_not_found", None);
}

/// The strings of a schema's `enum`.
fn enum_of(schema: &Value) -> Vec<&str> {
    schema["enum"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect()
}

#[test]
fn error_codes_match_the_document() {
    let doc = openapi();
    let schema = &doc["components"]["schemas"]["ErrorCode"];
    let table: Vec<&str> = ErrorCode::http().map(|c| c.as_str()).collect();
    assert_eq!(
        enum_of(schema),
        table,
        "ErrorCode enum in proto/openapi.yaml vs the HTTP codes of src/error_code.rs"
    );
    let mut want = String::from(
        "Stable machine-readable codes with their HTTP status (`src/error_code.rs` holds the same table):\n",
    );
    for c in ErrorCode::http() {
        want += &format!("{c} ({}): {}.\n", c.status().unwrap(), c.meaning());
    }
    assert_eq!(
        schema["description"].as_str().unwrap(),
        want,
        "the ErrorCode description of proto/openapi.yaml should be the table:\n{want}"
    );
    for e in ApiError::examples() {
        validate(
            &doc,
            &serde_json::to_value(e.body()).unwrap(),
            &json!({"$ref": "#/components/schemas/Error"}),
            "Error",
        );
    }
}

#[test]
fn job_failure_codes_match_the_document() {
    let doc = openapi();
    let schema = &doc["components"]["schemas"]["JobError"]["properties"]["code"];
    let table: Vec<&str> = ErrorCode::job_failures().map(|c| c.as_str()).collect();
    assert_eq!(
        enum_of(schema),
        table,
        "JobError.code enum in proto/openapi.yaml vs the job failure codes of src/error_code.rs"
    );
    let mut want = String::from("Why the job failed:\n");
    for c in ErrorCode::job_failures() {
        want += &format!("{c}: {}.\n", c.meaning());
    }
    assert_eq!(
        schema["description"].as_str().unwrap(),
        want,
        "the JobError.code description of proto/openapi.yaml should be the table:\n{want}"
    );
}

/// The `snake_case` words in backticks of `text` (codes, not header names).
fn backticked_codes(text: &str) -> Vec<String> {
    text.split('`')
        .skip(1)
        .step_by(2)
        .filter(|w| !w.is_empty() && w.bytes().all(|b| b.is_ascii_lowercase() || b == b'_'))
        .map(str::to_string)
        .collect()
}

/// Binary bodies in OpenAPI 3.1's idiom: binary media types of responses without a schema, and
/// multipart file parts as strings with `contentMediaType`. (3.0's `format: binary` made 3.1
/// validators such as openapi-core refuse a real PNG.)
#[test]
fn binary_bodies_use_the_openapi_3_1_idiom() {
    let doc = openapi();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3.1"));
    let mut binary_responses = 0;
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            let Some(responses) = op.get("responses").and_then(Value::as_object) else {
                continue;
            };
            for (status, r) in responses {
                for (media, body) in r["content"].as_object().into_iter().flatten() {
                    if media.starts_with("image/") || media == "application/zip" {
                        binary_responses += 1;
                        assert!(
                            body.get("schema").is_none(),
                            "{method} {path} {status} {media}: a binary body has no schema in 3.1"
                        );
                    }
                }
            }
        }
    }
    assert!(binary_responses >= 4, "{binary_responses}");
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/proto/openapi.yaml"))
        .unwrap();
    assert!(
        !text.contains("format: binary"),
        "3.0's binary idiom is left"
    );
}

/// docs/api.md states the image limits the server has, in each place it gives them (it once gave
/// 64 Mi pixels and 16384 per side in one place, 16 Mi and 8192 in another).
#[test]
fn the_api_reference_states_the_default_image_limits() {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/api.md")).unwrap();
    let limits = material_transfer::material::DecodeLimits::default();
    let (pixels, side) = (limits.max_pixels >> 20, limits.max_dimension);
    assert!(
        text.contains(&format!("`MT_MAX_IMAGE_PIXELS` ({pixels} Mi)"))
            && text.contains(&format!("`MT_MAX_IMAGE_DIMENSION` ({side})")),
        "the flag list gives other defaults than {pixels} Mi pixels and {side} per side"
    );
    for (i, _) in text.match_indices(" Mi pixels") {
        let figure = text[..i]
            .rsplit(|c: char| !c.is_ascii_digit())
            .next()
            .unwrap();
        assert_eq!(
            figure,
            pixels.to_string(),
            "docs/api.md: `{figure} Mi pixels`"
        );
    }
}

#[test]
fn the_api_reference_lists_every_code_under_its_status() {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/api.md")).unwrap();
    let errors = &text[text.find("## Errors").expect("docs/api.md has ## Errors")..];
    let errors = &errors[..errors[3..].find("\n## ").map_or(errors.len(), |i| i + 3)];
    let mut documented = std::collections::BTreeMap::new();
    for line in errors.lines() {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        if let [_, status, codes, _] = cells[..] {
            if let Ok(status) = status.parse::<u16>() {
                for code in backticked_codes(codes) {
                    documented.insert(code, Some(status));
                }
            }
        }
    }
    let mut want = std::collections::BTreeMap::new();
    for c in ErrorCode::http() {
        want.insert(c.as_str().to_string(), c.status());
    }
    assert_eq!(
        documented, want,
        "the status table of docs/api.md vs src/error_code.rs"
    );
    let job_line = errors
        .lines()
        .find(|l| l.starts_with("A failed job's `error.code`"))
        .expect("docs/api.md says which codes a failed job has");
    let mut listed = backticked_codes(&errors[errors.find(job_line).unwrap()..]);
    listed.retain(|w| ErrorCode::ALL.iter().any(|c| c.as_str() == w));
    listed.sort();
    let mut job: Vec<String> = ErrorCode::job_failures()
        .map(|c| c.as_str().to_string())
        .collect();
    job.sort();
    assert_eq!(listed, job, "the job failure codes of docs/api.md");
}

#[tokio::test]
async fn responses_validate_against_the_schemas() {
    let doc = openapi();
    let schema = |name: &str| json!({"$ref": format!("#/components/schemas/{name}")});
    let app = TestApp::new(Options::default());
    app.script.gate.close();
    let r = app
        .submit(common::fixtures::simple_form(
            r#"{"refine": {}, "transfer": {"iterations": 2}, "projection": {"iterations": 1}}"#,
        ))
        .await;
    let queued_or_running = r.json();
    validate(&doc, &queued_or_running, &schema("Job"), "Job (new)");
    let id = queued_or_running["id"].as_str().unwrap().to_string();
    let running = app
        .wait_for(&id, |j| {
            j["state"] == "running" && j["progress"]["iteration"] == 1
        })
        .await;
    validate(&doc, &running, &schema("Job"), "Job (running)");
    app.script.gate.open();
    let done = app.wait_state(&id, "succeeded").await;
    validate(&doc, &done, &schema("Job"), "Job (succeeded)");
    validate(
        &doc,
        &app.get("/jobs?limit=1").await.json(),
        &schema("JobList"),
        "JobList",
    );
    validate(
        &doc,
        &app.get(&format!("/jobs/{id}/result")).await.json(),
        &schema("Result"),
        "Result",
    );
    for (_, kind, data) in parse_sse(&app.get(&format!("/jobs/{id}/events")).await.text()) {
        validate(&doc, &data, &schema("Event"), &format!("Event {kind}"));
    }
    validate(
        &doc,
        &app.get("/ready").await.json(),
        &schema("Ready"),
        "Ready",
    );
    let models = app.get("/models").await.json();
    validate(&doc, &models["models"][0], &schema("Model"), "Model");
    for bad in ["/jobs?state=x", "/jobs/nope", "/nope"] {
        validate(&doc, &app.get(bad).await.json(), &schema("Error"), bad);
    }
    // The spec a user may send: the brief's full example validates against JobSpec.
    let full = json!({"projection": {"iterations": 200, "lr": 0.08}, "transfer": {"iterations": 300, "lr": 0.02},
        "loss": "cramer", "prior": "gan", "refine": {"iterations": 100, "lr": 0.005},
        "light": {"kind": "point", "position": [0, 0, 20], "camera": [0, 0, 20], "power": 3000, "size": 30},
        "weights": {"style": 1.0, "content": 1.0, "style_layers": [5, 5, 5, 0.5, 5, 5, 5, 5], "normal_smoothness": 0.1, "reference": 0.1},
        "rules": [{"material_label": 0, "target": 0, "target_label": 255}], "seed": 42,
        "normals": {"input": "opengl", "output": "directx"}, "outputs": {"formats": ["png8", "png16", "exr"]}, "preview_every": 50});
    validate(&doc, &full, &schema("JobSpec"), "JobSpec");
}

/// Replace values that change from run to run.
fn redact(v: &mut Value) {
    match v {
        Value::Object(m) => {
            for (k, x) in m.iter_mut() {
                match k.as_str() {
                    "id" | "job_id" if x.is_string() => *x = json!("[id]"),
                    "id" if x.is_number() => *x = json!("[event id]"),
                    "seed" | "eta_seconds" if x.is_number() => *x = json!("[number]"),
                    k if k.ends_with("_at") || k == "at" => {
                        if x.is_string() {
                            *x = json!("[timestamp]")
                        }
                    }
                    "self" | "events" | "cancel" | "result" | "result_zip" | "url" | "zip"
                        if x.is_string() =>
                    {
                        let s = x.as_str().unwrap();
                        let parts: Vec<&str> = s.split('/').collect();
                        if parts.len() > 2 && parts[1] == "jobs" {
                            let mut p = parts.clone();
                            p[2] = "[id]";
                            *x = json!(p.join("/"));
                        }
                    }
                    _ => redact(x),
                }
            }
        }
        Value::Array(a) => a.iter_mut().for_each(redact),
        _ => {}
    }
}

#[tokio::test]
async fn snapshots_of_what_clients_see() {
    let app = TestApp::new(Options::default());
    let id = app.submit_ok(r#"{"projection": {"iterations": 1}, "transfer": {"iterations": 2}, "preview_every": 2, "seed": 1}"#).await;
    let mut job = app.wait_state(&id, "succeeded").await;
    redact(&mut job);
    insta::assert_json_snapshot!("job_succeeded", job);

    let events = parse_sse(&app.get(&format!("/jobs/{id}/events")).await.text());
    let mut one_of_each = Vec::new();
    for kind in ["state", "progress", "preview", "end"] {
        let mut e = events
            .iter()
            .find(|e| e.1 == kind)
            .unwrap_or_else(|| panic!("no {kind} event"))
            .2
            .clone();
        redact(&mut e);
        one_of_each.push(e);
    }
    insta::assert_json_snapshot!("events", one_of_each);

    let mut result = app.get(&format!("/jobs/{id}/result")).await.json();
    redact(&mut result);
    insta::assert_json_snapshot!("result", result);

    let errors: Vec<Value> = ApiError::examples()
        .iter()
        .map(|e| json!({"status": e.status().as_u16(), "body": serde_json::to_value(e.body()).unwrap()}))
        .collect();
    insta::assert_json_snapshot!("errors", errors);
}

// -- a small JSON Schema validator: the subset proto/openapi.yaml uses ---------------------------

fn resolve<'a>(doc: &'a Value, schema: &'a Value) -> &'a Value {
    match schema.get("$ref").and_then(Value::as_str) {
        Some(r) => resolve(
            doc,
            doc.pointer(r.trim_start_matches('#'))
                .unwrap_or_else(|| panic!("bad $ref {r}")),
        ),
        None => schema,
    }
}

fn type_ok(t: &str, v: &Value) -> bool {
    match t {
        "null" => v.is_null(),
        "boolean" => v.is_boolean(),
        "string" => v.is_string(),
        "integer" => v.is_i64() || v.is_u64(),
        "number" => v.is_number(),
        "array" => v.is_array(),
        "object" => v.is_object(),
        other => panic!("unknown type {other} in the document"),
    }
}

fn errors(doc: &Value, v: &Value, schema: &Value, path: &str, out: &mut Vec<String>) {
    let s = resolve(doc, schema);
    if let Some(t) = s.get("type") {
        let ok = match t {
            Value::String(t) => type_ok(t, v),
            Value::Array(ts) => ts.iter().any(|t| type_ok(t.as_str().unwrap(), v)),
            _ => panic!("bad type at {path}"),
        };
        if !ok {
            out.push(format!("{path}: {v} is not of type {t}"));
            return;
        }
    }
    if let Some(Value::Array(allowed)) = s.get("enum") {
        if !allowed.contains(v) {
            out.push(format!("{path}: {v} is not one of {allowed:?}"));
        }
    }
    for key in ["oneOf", "anyOf"] {
        if let Some(Value::Array(options)) = s.get(key) {
            let passing = options
                .iter()
                .filter(|o| {
                    let mut e = Vec::new();
                    errors(doc, v, o, path, &mut e);
                    e.is_empty()
                })
                .count();
            let ok = if key == "oneOf" {
                passing == 1
            } else {
                passing >= 1
            };
            if !ok {
                out.push(format!(
                    "{path}: {v} matches {passing} of the {key} options"
                ));
            }
        }
    }
    if let (Some(min), Value::Number(n)) = (s.get("minimum").and_then(Value::as_f64), v) {
        if n.as_f64().unwrap() < min {
            out.push(format!("{path}: {n} < minimum {min}"));
        }
    }
    if let (Some(max), Value::Number(n)) = (s.get("maximum").and_then(Value::as_f64), v) {
        if n.as_f64().unwrap() > max {
            out.push(format!("{path}: {n} > maximum {max}"));
        }
    }
    if let Value::Array(items) = v {
        if let Some(min) = s.get("minItems").and_then(Value::as_u64) {
            if (items.len() as u64) < min {
                out.push(format!("{path}: fewer than {min} items"));
            }
        }
        if let Some(max) = s.get("maxItems").and_then(Value::as_u64) {
            if items.len() as u64 > max {
                out.push(format!("{path}: more than {max} items"));
            }
        }
        if let Some(item) = s.get("items") {
            for (i, x) in items.iter().enumerate() {
                errors(doc, x, item, &format!("{path}[{i}]"), out);
            }
        }
    }
    if let Value::Object(obj) = v {
        if let Some(Value::Array(required)) = s.get("required") {
            for r in required {
                if !obj.contains_key(r.as_str().unwrap()) {
                    out.push(format!("{path}: missing required property {r}"));
                }
            }
        }
        let props = s.get("properties").and_then(Value::as_object);
        for (k, x) in obj {
            match props.and_then(|p| p.get(k)) {
                Some(p) => errors(doc, x, p, &format!("{path}.{k}"), out),
                None => match s.get("additionalProperties") {
                    Some(Value::Bool(false)) => {
                        out.push(format!("{path}: property `{k}` is not in the document"))
                    }
                    Some(extra @ Value::Object(_)) => {
                        errors(doc, x, extra, &format!("{path}.{k}"), out)
                    }
                    _ => {}
                },
            }
        }
    }
}

fn validate(doc: &Value, v: &Value, schema: &Value, what: &str) {
    let mut out = Vec::new();
    errors(doc, v, schema, what, &mut out);
    assert!(
        out.is_empty(),
        "{what} does not match proto/openapi.yaml:\n  {}\nvalue: {v:#}",
        out.join("\n  ")
    );
}

#[test]
fn the_validator_catches_drift() {
    let doc = openapi();
    let error = json!({"$ref": "#/components/schemas/Error"});
    let mut out = Vec::new();
    errors(
        &doc,
        &json!({"code": "nope", "message": "m", "extra": 1}),
        &error,
        "e",
        &mut out,
    );
    assert_eq!(out.len(), 2, "{out:?}");
    out.clear();
    errors(&doc, &json!({"message": "m"}), &error, "e", &mut out);
    assert_eq!(out.len(), 1, "{out:?}");
}

#[tokio::test]
async fn webhook_jobs_and_their_deliveries_match_the_document() {
    use material_transfer::service::webhook::{Secret, WebhookConfig};
    let doc = openapi();
    let schema = |name: &str| json!({"$ref": format!("#/components/schemas/{name}")});
    let receiver = common::receiver::Receiver::start(1);
    let app = TestApp::new(Options {
        webhooks: WebhookConfig {
            secret: Some(Secret::parse(common::receiver::SECRET).unwrap()),
            allowed_hosts: vec!["127.0.0.1".into()],
            backoff: std::time::Duration::from_millis(10),
            ..WebhookConfig::default()
        },
        ..Options::default()
    });
    let spec = json!({"transfer": {"iterations": 2}, "webhook": receiver.url("/h"),
                      "webhook_events": ["end"]});
    validate(&doc, &spec, &schema("JobSpec"), "JobSpec with a webhook");
    let id = app.submit_ok(&spec.to_string()).await;
    let done = app.wait_state(&id, "succeeded").await;
    validate(&doc, &done, &schema("Job"), "Job with a webhook");
    let path = format!("/jobs/{id}/webhooks");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    let record = loop {
        let v = app.get(&path).await.json();
        if v["deliveries"].as_array().is_some_and(|d| d.len() == 2) {
            break v;
        }
        assert!(std::time::Instant::now() < deadline, "{v}");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    };
    validate(
        &doc,
        &record,
        &schema("WebhookDeliveries"),
        "WebhookDeliveries",
    );
    let plain = app.submit_ok("{}").await;
    validate(
        &doc,
        &app.get(&format!("/jobs/{plain}/webhooks")).await.json(),
        &schema("WebhookDeliveries"),
        "WebhookDeliveries without a webhook",
    );
}
