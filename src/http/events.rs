//! Server-Sent Events: one job's stream (its state first, then every change, ending after its
//! `result`) and the tenant's firehose, both read from the bounded event log so `Last-Event-ID`
//! resumes without loss, with heartbeat comments while idle.

use std::collections::VecDeque;
use std::convert::Infallible;
use std::time::Duration;

use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::json;
use sqlx::SqlitePool;
use tokio::sync::watch;
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ErrorBody};
use super::extract::{Path, Query, empty_as_none};
use crate::store::events::{self, Event, EventFilter};
use crate::store::jobs::{self as jobstore, JobRecord, JobStatus};

/// How often an idle stream looks at the log even without a wake-up: covers changes another
/// process made to the same database.
const POLL: Duration = Duration::from_secs(2);

/// The `data` of a `progress` event: the job's id, type and status with its progress.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobProgressEvent {
    pub id: String,
    #[serde(rename = "type")]
    #[schema(value_type = crate::jobs::JobType)]
    pub kind: String,
    pub status: JobStatus,
    pub progress: EventProgress,
}

/// Progress within the current stage.
#[derive(Debug, Serialize, ToSchema)]
pub struct EventProgress {
    /// 0..1 within the stage.
    pub fraction: f64,
    pub stage: String,
    /// A tiled job's current tile, 1-based.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tile: Option<EventTile>,
}

/// A tile of a tiled job.
#[derive(Debug, Serialize, ToSchema)]
pub struct EventTile {
    pub index: u64,
    pub count: u64,
}

/// The `data` of a `reset` event: the stream resumed from before the oldest event the log still
/// holds, so events may have been missed; refetch the state (the per-job stream sends it next).
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct EventReset {
    pub message: String,
    /// The `Last-Event-ID` the client sent.
    pub last_event_id: i64,
    /// The oldest event id the log still holds.
    pub oldest_event_id: i64,
}

/// One event of either stream as an SSE parser reads it (the schema of each event, which is
/// what OpenAPI 3.1 tools such as schemathesis validate a `text/event-stream` body against).
#[derive(Debug, Serialize, ToSchema)]
pub struct StreamEvent {
    pub event: StreamEventName,
    /// What `Last-Event-ID` resumes after.
    #[schema(pattern = "^[0-9]+$")]
    pub id: String,
    /// JSON: a Job (`status`, `result`), a JobProgressEvent (`progress`) or an EventReset
    /// (`reset`).
    pub data: String,
}

/// The `event:` field of a stream event.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub enum StreamEventName {
    Status,
    Progress,
    Result,
    Reset,
}

/// `Last-Event-ID`, if sent: an event id (a whole number, 0 to 2⁶³ − 1 as the spec's int64 says).
fn last_event_id(headers: &HeaderMap) -> Result<Option<i64>, ApiError> {
    let Some(v) = headers.get("last-event-id") else {
        return Ok(None);
    };
    let bad = || {
        ApiError::invalid_params(
            "Last-Event-ID must be the id of an event this service sent (a whole number)",
            "Last-Event-ID",
        )
    };
    let s = v.to_str().map_err(|_| bad())?.trim();
    match s.parse::<i64>() {
        Ok(n) if n >= 0 => Ok(Some(n)),
        _ => Err(bad()),
    }
}

/// Whether a stream resumed after `n` can continue from the log: nothing after `n` was trimmed,
/// and `n` is not from the future (another database).
fn resumable(n: i64, (oldest, newest): (i64, i64)) -> bool {
    n.saturating_add(1) >= oldest && n <= newest
}

fn reset(n: i64, oldest: i64, cursor: i64) -> SseEvent {
    let data = json!(EventReset {
        message: "events after Last-Event-ID are no longer in the event log; refetch the state"
            .into(),
        last_event_id: n,
        oldest_event_id: oldest,
    });
    SseEvent::default()
        .id(cursor.to_string())
        .event("reset")
        .data(data.to_string())
}

fn job_event(id: i64, kind: &str, job: &JobRecord) -> SseEvent {
    SseEvent::default()
        .id(id.to_string())
        .event(kind)
        .data(json!(job).to_string())
}

fn logged(e: &Event) -> SseEvent {
    SseEvent::default()
        .id(e.id.to_string())
        .event(&e.kind)
        .data(&e.data)
}

/// A stream over the event log: what is pending first, then the log after `cursor`.
struct Tail {
    db: SqlitePool,
    filter: EventFilter,
    cursor: i64,
    pending: VecDeque<SseEvent>,
    /// The per-job stream ends after its `result` event.
    ends_on_result: bool,
    done: bool,
    changes: watch::Receiver<u64>,
    shutdown: watch::Receiver<bool>,
}

impl Tail {
    async fn next(&mut self) -> Option<SseEvent> {
        loop {
            if let Some(e) = self.pending.pop_front() {
                return Some(e);
            }
            if self.done || *self.shutdown.borrow() {
                return None;
            }
            // Seen before reading, so a commit during the read still wakes the wait below.
            self.changes.borrow_and_update();
            match events::after(&self.db, &self.filter, self.cursor, 100).await {
                Ok(rows) if !rows.is_empty() => {
                    for r in rows {
                        self.cursor = r.id;
                        self.pending.push_back(logged(&r));
                        if self.ends_on_result && r.kind == "result" {
                            self.done = true;
                            break;
                        }
                    }
                }
                Ok(_) => {
                    tokio::select! {
                        _ = self.changes.changed() => {}
                        _ = tokio::time::sleep(POLL) => {}
                        // Graceful shutdown waits for open responses; streams end so it can finish.
                        _ = self.shutdown.changed() => {}
                    }
                }
                Err(e) => {
                    // The client resumes from the last id it saw.
                    tracing::warn!(error = %e, "reading the event log failed; ending the stream");
                    return None;
                }
            }
        }
    }

    fn into_response(self, st: &AppState) -> Response {
        let stream = futures_util::stream::unfold(self, |mut t| async move {
            t.next().await.map(|e| (Ok::<_, Infallible>(e), t))
        });
        let beat = Duration::from_millis(st.cfg.sse_heartbeat_ms.max(100));
        let mut resp = Sse::new(stream)
            .keep_alive(KeepAlive::new().interval(beat).text("heartbeat"))
            .into_response();
        // nginx buffers responses unless told otherwise, which would hold events back.
        resp.headers_mut()
            .insert("x-accel-buffering", HeaderValue::from_static("no"));
        resp
    }
}

/// A stream from `last` (a `Last-Event-ID`) when the log still holds what follows it; else from
/// now (`bounds.1`), opening with a `reset` if the client asked for an id the log cannot resume.
fn tail(st: &AppState, filter: EventFilter, last: Option<i64>, bounds: (i64, i64)) -> Tail {
    let (oldest, newest) = bounds;
    let mut pending = VecDeque::new();
    let cursor = match last {
        Some(n) if resumable(n, bounds) => n,
        Some(n) => {
            pending.push_back(reset(n, oldest, newest));
            newest
        }
        None => newest,
    };
    Tail {
        db: st.store.db.clone(),
        filter,
        cursor,
        pending,
        ends_on_result: false,
        done: false,
        changes: st.store.events.subscribe(),
        shutdown: st.shutdown.clone(),
    }
}

#[utoipa::path(get, path = "/v1/jobs/{id}/events", operation_id = "streamJobEvents", tag = "jobs",
    params(("id" = String, Path),
        ("Last-Event-ID" = Option<u64>, Header, description = "Resume after this event id (browsers' EventSource sends it when it reconnects)")),
    responses(
        (status = 200, description = "Server-Sent Events (docs/events.md). Without Last-Event-ID it opens with a `status` event holding the job as it is now; then `progress` (data: JobProgressEvent, at most about one a second per stage), `status` (data: Job, on every transition) and `result` (data: Job, the last event; the stream then ends). A resume from before the oldest logged event opens with `reset` (data: EventReset) and the state. Idle streams get `: heartbeat` comments.",
            content_type = "text/event-stream", body = StreamEvent),
        (status = 204, description = "Resumed after the job's last event: nothing more will come, and EventSource stops reconnecting"),
        (status = 400, description = "Last-Event-ID is not an event id (invalid_params; details.field names it)", body = ErrorBody),
        (status = 404, description = "No such job (not_found)", body = ErrorBody)))]
pub async fn job_events(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let last = last_event_id(&headers)?;
    // The cursor is read before the job, so nothing after the snapshot is skipped (an event may
    // repeat what the snapshot shows, never go missing).
    let bounds = events::bounds(&st.store.db).await?;
    let job = jobstore::get(&st.store.db, &caller.tenant, &id).await?;
    let filter = EventFilter {
        tenant: caller.tenant,
        job: Some(id),
        ..Default::default()
    };
    if let Some(n) = last
        && resumable(n, bounds)
        && job.status.is_terminal()
        && events::after(&st.store.db, &filter, n, 1).await?.is_empty()
    {
        return Ok(StatusCode::NO_CONTENT.into_response());
    }
    let mut t = tail(&st, filter, last, bounds);
    if !last.is_some_and(|n| resumable(n, bounds)) {
        // A fresh start (or a reset): the state as it is now.
        t.pending.push_back(job_event(bounds.1, "status", &job));
        if job.status.is_terminal() {
            t.pending.push_back(job_event(bounds.1, "result", &job));
            t.done = true;
        }
    }
    t.ends_on_result = true;
    Ok(t.into_response(&st))
}

/// Firehose filters. An empty value is the same as leaving it out.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct EventsQuery {
    /// Only events of jobs of this kind.
    #[serde(rename = "type", default, deserialize_with = "empty_as_none")]
    #[param(rename = "type", value_type = Option<crate::jobs::JobType>)]
    pub kind: Option<String>,
    /// Only events whose job has this status (`running` includes its `progress` events).
    #[serde(default, deserialize_with = "empty_as_none")]
    pub status: Option<JobStatus>,
}

#[utoipa::path(get, path = "/v1/events", operation_id = "streamEvents", tag = "jobs",
    params(EventsQuery,
        ("Last-Event-ID" = Option<u64>, Header, description = "Resume after this event id")),
    responses(
        (status = 200, description = "Server-Sent Events of every job of the caller's tenant, from now on (or after Last-Event-ID): `progress`, `status` and `result`, as on a job's own stream, without the opening state; a resume from before the oldest logged event opens with `reset`. It does not end by itself.",
            content_type = "text/event-stream", body = StreamEvent),
        (status = 400, description = "A filter or Last-Event-ID does not parse (invalid_params; details.field names it)", body = ErrorBody)))]
pub async fn firehose(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<EventsQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    super::shared::check_kind_filter(q.kind.as_deref())?;
    let last = last_event_id(&headers)?;
    let bounds = events::bounds(&st.store.db).await?;
    let filter = EventFilter {
        tenant: caller.tenant,
        job: None,
        job_type: q.kind,
        status: q.status.map(|s| s.as_str().to_string()),
    };
    let t = tail(&st, filter, last, bounds);
    Ok(t.into_response(&st))
}
