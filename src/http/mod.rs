//! The HTTP API (axum): routes, shared state, health, and the OpenAPI document (utoipa, Swagger UI at /docs).
//! Handlers are thin: they parse, call `store`/`jobs` and the scheduler (through `Dispatch`), and map errors through `ApiError`.

pub mod auth;
pub mod clouds;
pub mod edge;
pub mod error;
pub mod events;
pub mod extract;
pub mod images;
pub mod jobs;
pub mod keys;
mod shared;
pub mod spec;

use std::sync::Arc;

use axum::Router;
use axum::extract::{DefaultBodyLimit, State};
use axum::routing::{get, post};
use serde::Serialize;
use utoipa::{OpenApi, ToSchema};

use utoipa_swagger_ui::SwaggerUi;

use crate::config::Config;
use crate::store::Store;

/// What handlers need of the scheduler. `app` implements it for `worker::Scheduler`, so `http`
/// depends on no worker code.
pub trait Dispatch: Send + Sync {
    /// Wakes the claim loop (call after an enqueue).
    fn wake(&self);
    /// A receiver that changes whenever any job finishes.
    fn subscribe(&self) -> tokio::sync::watch::Receiver<u64>;
    /// Flips the cancel flag of a running job, if this process runs it.
    fn cancel_running(&self, id: &str);
    /// Jobs running in this process now.
    fn running_count(&self) -> usize;
    /// Called after a queued job was canceled in the database, so waiters see it at once.
    fn job_changed(&self);
}

/// What every handler can reach.
#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub scheduler: Arc<dyn Dispatch>,
    pub cfg: Arc<Config>,
    pub started: Arc<std::time::Instant>,
    /// Flips when the service stops: open event streams end, so graceful shutdown can finish.
    pub shutdown: tokio::sync::watch::Receiver<bool>,
}

/// A tenant's usage against its quotas.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct UsageReport {
    pub tenant: String,
    pub storage: UsageStorage,
    pub jobs: UsageJobs,
}

/// Stored bytes against `--quota-bytes`.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct UsageStorage {
    /// Bytes of the tenant's clouds, images and job artifacts.
    pub used_bytes: u64,
    /// Null: no quota.
    pub quota_bytes: Option<u64>,
}

/// Jobs against `--quota-queued-jobs` and `--quota-running-jobs`.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct UsageJobs {
    pub queued: u64,
    pub running: u64,
    /// Null: only the service's --max-queued-jobs.
    pub max_queued: Option<u64>,
    /// Null: no per-tenant limit.
    pub max_running: Option<u64>,
}

fn quota(v: u64) -> Option<u64> {
    (v > 0).then_some(v)
}

#[utoipa::path(get, path = "/v1/usage", operation_id = "getUsage", tag = "service",
    responses((status = 200, description = "The caller's tenant: what it stores and runs, against its quotas", body = UsageReport)))]
pub async fn usage(
    State(st): State<AppState>,
    caller: auth::Caller,
) -> Result<axum::Json<UsageReport>, error::ApiError> {
    let u = crate::store::usage::usage(&st.store.db, Some(&caller.tenant)).await?;
    Ok(axum::Json(UsageReport {
        storage: UsageStorage {
            used_bytes: u.used_bytes,
            quota_bytes: quota(st.cfg.quota_bytes),
        },
        jobs: UsageJobs {
            queued: u.queued_jobs,
            running: u.running_jobs,
            max_queued: quota(st.cfg.quota_queued_jobs),
            max_running: quota(st.cfg.quota_running_jobs),
        },
        tenant: caller.tenant,
    }))
}

/// Health report. Answered from memory, never waiting on the database, so it stays fast under
/// load; only an admin's request (any request with `--auth none`) also gets the stored bytes (as
/// of the last 5 s), and only with `--auth keys` does checking the admin's key read the database.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct Health {
    /// Always `ok` when the process answers.
    pub status: String,
    pub version: String,
    pub uptime_seconds: f64,
    /// Jobs running in this process now.
    pub running_jobs: usize,
    pub workers: usize,
    /// Free space, the watermark and the reserve; `status: full` means writes answer 507.
    pub storage: crate::store::StorageHealth,
    /// For admins only: every tenant's stored bytes, and the per-tenant quota.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub usage: Option<UsageStorage>,
}

#[utoipa::path(get, path = "/v1/health", operation_id = "getHealth", tag = "service", responses((status = 200, description = "The service answers", body = Health)))]
pub async fn health(
    State(st): State<AppState>,
    headers: axum::http::HeaderMap,
) -> axum::Json<Health> {
    let admin = match st.cfg.auth {
        crate::config::AuthMode::None => true,
        crate::config::AuthMode::Keys => match auth::bearer(&headers) {
            Some(token) => matches!(
                crate::store::keys::authenticate(&st.store.db, token).await,
                Ok(Some(k)) if k.role == crate::store::keys::Role::Admin
            ),
            None => false,
        },
    };
    // From memory (the housekeeping loop refreshes it every 5 s), like the rest of health.
    let used = st
        .store
        .space
        .used_bytes
        .load(std::sync::atomic::Ordering::Relaxed);
    let usage = (admin && used != u64::MAX).then(|| UsageStorage {
        used_bytes: used,
        quota_bytes: quota(st.cfg.quota_bytes),
    });
    axum::Json(Health {
        usage,
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        uptime_seconds: st.started.elapsed().as_secs_f64(),
        running_jobs: st.scheduler.running_count(),
        workers: st.cfg.workers,
        storage: st.store.space.health(),
    })
}

/// The OpenAPI document of the v1 API.
#[derive(OpenApi)]
#[openapi(
    info(title = "pointd", description = "Point-cloud processing service: upload clouds, run Open3D-compatible jobs, download results."),
    paths(
        health, usage,
        clouds::upload, clouds::list, clouds::get, clouds::download, clouds::delete,
        jobs::create, jobs::list, jobs::get, jobs::delete, jobs::cancel, jobs::artifact,
        events::job_events, events::firehose,
        images::upload, images::list, images::get, images::download, images::delete,
        keys::create, keys::list, keys::revoke,
    ),
    modifiers(&KindSchemas),
    components(schemas(
        error::ErrorBody, error::ErrorDetail, crate::code::Code, Health, crate::store::StorageHealth, UsageReport, UsageStorage, UsageJobs,
        crate::store::CloudRecord, clouds::FormatName, crate::store::Bounds, crate::store::FieldInfo, clouds::CloudPage,
        crate::store::JobRecord, crate::store::JobStatus, crate::jobs::JobType, crate::store::jobs::JobInputs,
        crate::store::jobs::JobProgress, crate::store::jobs::JobResult, crate::store::jobs::ArtifactInfo,
        crate::store::jobs::ErrorInfo, jobs::CreateJob, jobs::JobPage,
        jobs::CallbackRequest, jobs::CallbackEvent, crate::store::jobs::CallbackState,
        events::JobProgressEvent, events::EventProgress, events::EventTile, events::EventReset,
        events::StreamEvent, events::StreamEventName,
        crate::store::images::ImageRecord, images::ImagePage,
        crate::store::keys::Role, crate::store::keys::KeyRecord, keys::CreateKey, keys::NewKey, keys::KeyList,
    )),
    tags(
        (name = "clouds", description = "Upload, inspect, download and delete point clouds"),
        (name = "jobs", description = "Queue processing jobs and collect their results"),
        (name = "images", description = "Upload depth maps, colour images and stereo views as job inputs"),
        (name = "keys", description = "API keys of `--auth keys` (admin keys only)"),
        (name = "service", description = "Health and usage"),
    )
)]
pub struct ApiDoc;

/// Adds every job kind's params schema from the kind registry (`jobs::kinds!`).
struct KindSchemas;

impl utoipa::Modify for KindSchemas {
    fn modify(&self, api: &mut utoipa::openapi::OpenApi) {
        let mut schemas = Vec::new();
        crate::jobs::params_schemas(&mut schemas);
        let components = api.components.get_or_insert_with(Default::default);
        for (name, schema) in schemas {
            components.schemas.entry(name).or_insert(schema);
        }
    }
}

/// The OpenAPI document as pretty JSON (what `pointd openapi` prints and `openapi/openapi.json` holds).
pub fn openapi_json() -> String {
    serde_json::to_string_pretty(&spec::document())
        .unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
}

/// The router with every route, Swagger UI at /docs and the spec at /v1/openapi.json.
/// Every response carries `X-Request-Id`; with `cors`, browsers on the allowed origins may call
/// the API (preflights are answered before routing, so OPTIONS needs no route).
pub fn router(state: AppState, cors: Option<tower_http::cors::CorsLayer>) -> Router {
    let api = Router::new()
        .route("/v1/health", get(health))
        .route(
            "/v1/clouds",
            post(clouds::upload)
                // The upload handler enforces POINTD_MAX_UPLOAD_BYTES itself while streaming (413).
                .layer(DefaultBodyLimit::disable())
                .get(clouds::list),
        )
        .route("/v1/clouds/{id}", get(clouds::get).delete(clouds::delete))
        .route("/v1/clouds/{id}/data", get(clouds::download))
        .route(
            "/v1/images",
            post(images::upload)
                // The upload handler enforces POINTD_MAX_UPLOAD_BYTES itself while streaming (413).
                .layer(DefaultBodyLimit::disable())
                .get(images::list),
        )
        .route("/v1/images/{id}", get(images::get).delete(images::delete))
        .route("/v1/images/{id}/data", get(images::download))
        .route("/v1/jobs", post(jobs::create).get(jobs::list))
        .route("/v1/jobs/{id}", get(jobs::get).delete(jobs::delete))
        .route("/v1/usage", get(usage))
        .route("/v1/jobs/{id}/cancel", post(jobs::cancel))
        .route("/v1/jobs/{id}/events", get(events::job_events))
        .route("/v1/events", get(events::firehose))
        .route("/v1/jobs/{id}/artifacts/{name}", get(jobs::artifact))
        .route("/v1/keys", post(keys::create).get(keys::list))
        .route("/v1/keys/{id}", axum::routing::delete(keys::revoke))
        .fallback(extract::not_found)
        .method_not_allowed_fallback(extract::method_not_allowed)
        // Inside the routes' own layers but around every handler and the fallbacks, so an
        // unknown route answers 401 without a key rather than telling what exists.
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::require_key,
        ))
        .with_state(state);
    let mut app = api.merge(
        SwaggerUi::new("/docs")
            .external_urls_from_iter_unchecked([("/v1/openapi.json", spec::document())]),
    );
    if let Some(cors) = cors {
        app = app.layer(cors);
    }
    // Outermost, so that preflight answers and fallbacks carry the id too.
    app.layer(axum::middleware::from_fn(edge::with_request_id))
}
