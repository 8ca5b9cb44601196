//! `GET /jobs/{id}/events`: the job's stored events as Server-Sent Events, replayed after `Last-Event-ID`, live until the end event.

use std::collections::VecDeque;
use std::convert::Infallible;

use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures::Stream;
use serde::Deserialize;

use super::{ApiError, ApiPath, AppState};
use crate::service::store::EventRecord;
use crate::service::EventKind;

/// Events read from the database per query.
const BATCH: u32 = 200;

#[derive(Debug, Deserialize)]
pub(super) struct EventsQuery {
    /// Same as the `Last-Event-ID` header, for clients that cannot set headers.
    after: Option<i64>,
}

pub(super) async fn stream(
    State(app): State<AppState>,
    caller: super::access::Caller,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
    query: Result<Query<EventsQuery>, QueryRejection>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let Query(q) = query.map_err(|e| ApiError::InvalidQuery {
        field: "after".into(),
        message: e.body_text(),
    })?;
    super::jobs::load(&app, &caller, &id)?;
    let header_id = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .map(str::trim);
    let after = match header_id {
        Some(s) if !s.is_empty() => s.parse::<i64>().map_err(|_| ApiError::InvalidHeader {
            field: "Last-Event-ID".into(),
            message: format!("`{s}` is not an event id of this API"),
        })?,
        _ => q.after.unwrap_or(0),
    };
    let keep_alive = app.inner.keep_alive;
    let state = Cursor {
        rx: app.service().store().subscribe(),
        app,
        id,
        after,
        pending: VecDeque::new(),
        done: false,
    };
    let events = futures::stream::unfold(state, |mut c| async move {
        let rec = c.next().await?;
        let ev = Event::default()
            .id(rec.id.to_string())
            .event(rec.kind.as_str())
            .json_data(&rec.data)
            .unwrap_or_default();
        Some((Ok(ev), c))
    });
    Ok(Sse::new(events).keep_alive(KeepAlive::new().interval(keep_alive)))
}

struct Cursor {
    app: AppState,
    rx: tokio::sync::watch::Receiver<i64>,
    id: String,
    after: i64,
    pending: VecDeque<EventRecord>,
    done: bool,
}

impl Cursor {
    /// The next event of the job; `None` after its end event, when it is deleted, or at shutdown.
    async fn next(&mut self) -> Option<EventRecord> {
        loop {
            if let Some(rec) = self.pending.pop_front() {
                self.after = rec.id;
                // Delivery records are served by GET /jobs/{id}/webhooks.
                if rec.kind == EventKind::Webhook {
                    continue;
                }
                if rec.kind == EventKind::End {
                    self.done = true;
                }
                return Some(rec);
            }
            if self.done {
                return None;
            }
            // Mark the current value seen *before* querying, so an event appended between the
            // query and the wait still wakes us.
            self.rx.borrow_and_update();
            let store = self.app.service().store();
            let batch = store.events_after(&self.id, self.after, BATCH).ok()?;
            if !batch.is_empty() {
                self.pending.extend(batch);
                continue;
            }
            // Nothing new. A finished job has all its events stored (the end event is written in
            // the same transaction as the final state), so a client past the end is done.
            match store.get(&self.id) {
                Ok(Some(job)) if !job.state.is_terminal() => {}
                _ => return None,
            }
            let shutdown = self.app.service().shutdown_signal();
            tokio::select! {
                changed = self.rx.changed() => changed.ok()?,
                _ = shutdown.cancelled() => return None,
            }
        }
    }
}
