//! What the cloud, image and job handlers share: the upload budget, `Location` answers, blob
//! downloads and row-then-blob deletes, so that the three resources behave alike.

use std::fmt::Display;
use std::future::Future;
use std::sync::Arc;

use axum::body::{Body, Bytes};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, IntoResponseParts, Response};
use serde::Serialize;

use super::AppState;
use super::error::ApiError;
use crate::code::Code;
use crate::store::StoreError;

/// An upload request whose budget was checked before a byte of it was read: the byte limit and
/// the declared length (413 or 507 otherwise).
pub struct Upload {
    limit: u64,
    declared: Option<u64>,
    req: axum::extract::Request,
}

impl Upload {
    /// The byte limit, the declared length and the request.
    pub fn into_parts(self) -> (u64, Option<u64>, axum::extract::Request) {
        (self.limit, self.declared, self.req)
    }
}

impl axum::extract::FromRequest<AppState> for Upload {
    type Rejection = ApiError;

    async fn from_request(req: axum::extract::Request, st: &AppState) -> Result<Upload, ApiError> {
        let (limit, declared) = upload_budget(st, req.headers())?;
        Ok(Upload {
            limit,
            declared,
            req,
        })
    }
}

/// The upload byte limit and the body's declared length; 413 or 507 before a byte is read.
fn upload_budget(st: &AppState, headers: &HeaderMap) -> Result<(u64, Option<u64>), ApiError> {
    let limit = st.cfg.max_upload_bytes;
    let declared = declared_length(headers, limit)?;
    st.store.space.check_write(declared.unwrap_or(0))?;
    Ok((limit, declared))
}

/// The body's Content-Length, when given; 413 up front when it is over `limit`.
fn declared_length(headers: &HeaderMap, limit: u64) -> Result<Option<u64>, ApiError> {
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit) {
        return Err(ApiError::too_large(limit));
    }
    Ok(declared)
}

/// 507 `over_quota` when `tenant`'s stored bytes plus `adding` would pass `--quota-bytes`. Uploads
/// check before (with their declared length) and again once stored, since a body's length is
/// known only then; concurrent uploads can so pass the quota by what they hold between the two.
pub(super) async fn check_quota(st: &AppState, tenant: &str, adding: u64) -> Result<(), ApiError> {
    let quota = st.cfg.quota_bytes;
    if quota == 0 {
        return Ok(());
    }
    let used = crate::store::usage::usage(&st.store.db, Some(tenant))
        .await?
        .used_bytes;
    if used.saturating_add(adding) > quota {
        return Err(ApiError::new(
            Code::OverQuota,
            format!(
                "this tenant stores {used} bytes, and its quota is {quota} (--quota-bytes){}; delete clouds, images or jobs (DELETE /v1/jobs/{{id}}?results=true) to make room",
                if adding > 0 { format!(" with {adding} more asked for") } else { String::new() }
            ),
        )
        .with_details(serde_json::json!({"usedBytes": used, "quotaBytes": quota, "addingBytes": adding})));
    }
    Ok(())
}

/// Most items a list page holds; the spec declares the same bounds on every `limit`.
pub const MAX_PAGE: u32 = 1000;

/// A list's `?limit=`: 100 when absent, else 1..=MAX_PAGE (400 `invalid_params` outside, since
/// the spec declares those bounds and a client that sends 0 or 10⁶ has a bug worth hearing of).
pub(super) fn page_limit(limit: Option<u32>) -> Result<u32, ApiError> {
    match limit {
        None => Ok(100),
        Some(n) if (1..=MAX_PAGE).contains(&n) => Ok(n),
        Some(n) => Err(ApiError::invalid_params(
            format!("limit must be between 1 and {MAX_PAGE}, got {n}"),
            "limit",
        )),
    }
}

pub(super) fn body_error(e: &axum::Error) -> ApiError {
    ApiError::new(Code::InvalidParams, format!("reading the body failed: {e}"))
}

/// `status` with a `Location` header and the record as JSON.
pub(super) fn located(status: StatusCode, location: String, record: impl Serialize) -> Response {
    (status, [(header::LOCATION, location)], axum::Json(record)).into_response()
}

/// A stored blob streamed under `parts`, with its length (and, given its SHA-256, an ETag) so
/// that clients can check what they got.
pub(super) fn blob_response(
    st: &AppState,
    parts: impl IntoResponseParts,
    blob_id: String,
    size_bytes: impl Display,
    sha256: Option<&str>,
) -> Response {
    let body = blob_body(st.store.blobs.clone(), blob_id);
    let mut resp = (parts, body).into_response();
    if let Ok(v) = size_bytes.to_string().parse() {
        resp.headers_mut().insert(header::CONTENT_LENGTH, v);
    }
    if let Some(sha) = sha256
        && let Ok(v) = format!("\"{sha}\"").parse()
    {
        resp.headers_mut().insert(header::ETAG, v);
    }
    resp
}

/// Streams a blob chunk by chunk; memory stays at one chunk whatever the blob's size.
fn blob_body(blobs: Arc<dyn crate::store::BlobStore>, blob: String) -> Body {
    let stream = futures_util::stream::unfold(Some((blobs, blob, 0u64)), |state| async move {
        let (blobs, blob, seq) = state?;
        match blobs.read_chunk(&blob, seq).await {
            Ok(Some(c)) => Some((Ok::<Bytes, std::io::Error>(c), Some((blobs, blob, seq + 1)))),
            Ok(None) => None,
            // Ends the stream after the error, so the client sees a truncated body, never a wrong one.
            Err(e) => Some((Err(std::io::Error::other(e.to_string())), None)),
        }
    });
    Body::from_stream(stream)
}

/// What deleting a cloud or an image answers (the OpenAPI responses both routes declare).
#[derive(utoipa::IntoResponses)]
#[allow(dead_code)] // only its OpenAPI declaration is used
pub enum DeleteResponses {
    /// Deleted
    #[response(status = 204)]
    Deleted,
    /// No such resource (not_found)
    #[response(status = 404)]
    NotFound(super::error::ErrorBody),
    /// A queued or running job reads it (conflict)
    #[response(status = 409)]
    Conflict(super::error::ErrorBody),
    /// Out of storage even after releasing the reserve (insufficient_storage)
    #[response(status = 507)]
    InsufficientStorage(super::error::ErrorBody),
}

/// Deletes a row with `delete`, which answers the row's blob, then the blob; 204.
pub(super) async fn delete_with_blob<F, Fut>(
    st: &AppState,
    delete: F,
) -> Result<StatusCode, ApiError>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<String, StoreError>>,
{
    let blob = st.store.critical(delete).await?;
    if let Err(e) = st.store.delete_blob(&blob).await {
        // The row is gone; the orphaned blob is swept at the next start.
        tracing::warn!(error = %e, blob, "deleting a blob failed");
    }
    Ok(StatusCode::NO_CONTENT)
}

/// Refuses a `type` filter that names no job kind (400 invalid_params on `type`).
pub(super) fn check_kind_filter(kind: Option<&str>) -> Result<(), ApiError> {
    match kind {
        Some(k) if !crate::jobs::KINDS.contains(&k) => Err(ApiError::from(
            crate::jobs::JobError::UnknownType(k.to_string()),
        )),
        _ => Ok(()),
    }
}
