//! `ApiError`: the one error response of the API, `{"error":{"code","message","details"}}`.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde_json::{Value, json};
use utoipa::ToSchema;

use crate::code::{Code, ErrorCode};
use crate::io::FormatError;
use crate::io::image::ImageError;
use crate::jobs::JobError;
use crate::store::StoreError;

/// The body of every error response.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

/// A stable snake_case `code` (the `Code` schema lists them all), a human message, and optional
/// details.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    pub code: Code,
    pub message: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub details: Option<Value>,
    /// On a 5xx: the request's `X-Request-Id`, to quote when reporting it (the server log's
    /// line for the request carries the same id).
    #[serde(rename = "requestId", skip_serializing_if = "Option::is_none")]
    pub request_id: Option<String>,
}

/// An error on its way to becoming a response.
#[derive(Debug)]
pub struct ApiError {
    pub code: Code,
    pub message: String,
    pub details: Option<Value>,
}

impl ApiError {
    /// An error with `code`; its HTTP status is the code's (see `Code`).
    pub fn new(code: Code, message: impl Into<String>) -> ApiError {
        ApiError {
            code,
            message: message.into(),
            details: None,
        }
    }

    pub fn with_details(mut self, details: Value) -> ApiError {
        self.details = Some(details);
        self
    }

    /// The response status: the code's, or 500 for a code no response carries.
    pub fn status(&self) -> StatusCode {
        self.code
            .http_status()
            .and_then(|s| StatusCode::from_u16(s).ok())
            .unwrap_or(StatusCode::INTERNAL_SERVER_ERROR)
    }

    pub fn invalid_params(message: impl Into<String>, field: &str) -> ApiError {
        ApiError::new(Code::InvalidParams, message).with_details(json!({"field": field}))
    }

    pub fn not_found(message: impl Into<String>) -> ApiError {
        ApiError::new(Code::NotFound, message)
    }

    pub fn too_large(limit: u64) -> ApiError {
        ApiError::new(
            Code::PayloadTooLarge,
            format!("the upload exceeds the limit of {limit} bytes (POINTD_MAX_UPLOAD_BYTES)"),
        )
        .with_details(json!({"limitBytes": limit}))
    }

    /// A 500 that says nothing of internals; the cause is logged here instead.
    pub fn internal(context: &str, cause: &dyn std::fmt::Display) -> ApiError {
        tracing::error!(%cause, "{context}");
        ApiError::new(
            Code::Internal,
            "internal error; the server log has the details",
        )
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let request_id = if status.is_server_error() {
            super::edge::current_request_id()
        } else {
            None
        };
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code,
                message: self.message,
                details: self.details,
                request_id,
            },
        };
        let mut resp = (status, axum::Json(body)).into_response();
        if status == StatusCode::TOO_MANY_REQUESTS || status == StatusCode::SERVICE_UNAVAILABLE {
            resp.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from_static("5"),
            );
        }
        resp
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> ApiError {
        let code = e.code();
        match e {
            StoreError::NotFound { what, id } => {
                ApiError::not_found(format!("{what} {id} not found"))
            }
            StoreError::Conflict(m) => ApiError::new(code, m),
            StoreError::QueueFull { limit } => ApiError::new(
                code,
                format!("the job queue is full ({limit} queued); retry later"),
            )
            .with_details(json!({"limit": limit})),
            StoreError::TenantQueueFull { limit } => ApiError::new(
                code,
                format!("you have {limit} jobs queued, your quota (--quota-queued-jobs); retry when some have started"),
            )
            .with_details(json!({"limit": limit, "scope": "tenant"})),
            StoreError::InsufficientStorage(m) => {
                ApiError::new(code, "the server is out of storage space")
                    .with_details(json!({"cause": m}))
            }
            other => ApiError::internal("storage error", &other),
        }
    }
}

impl From<JobError> for ApiError {
    fn from(e: JobError) -> ApiError {
        match &e {
            JobError::InvalidParams { .. } => {
                let details = e.details();
                let mut err = ApiError::new(e.code(), e.to_string());
                err.details = details;
                err
            }
            JobError::UnknownType(t) => ApiError::new(e.code(), e.to_string())
                .with_details(json!({"field": "type", "value": t, "known": crate::jobs::KINDS})),
            // Before a job runs, unsuitable inputs are the request's fault.
            JobError::InvalidInput(m) => ApiError::new(Code::InvalidParams, m.clone()),
            JobError::Canceled => ApiError::new(Code::Conflict, "canceled"),
            JobError::Failed { code, message } => ApiError::new(*code, message.clone()),
        }
    }
}

impl From<FormatError> for ApiError {
    fn from(e: FormatError) -> ApiError {
        let code = e.code();
        match e {
            FormatError::Unsupported(m) => ApiError::new(
                code,
                format!("{m}; supported: ply (ascii, binary_little_endian, binary_big_endian)"),
            ),
            FormatError::Malformed {
                message,
                line,
                byte,
                expected,
            } => ApiError::new(code, message)
                .with_details(json!({"line": line, "byte": byte, "expected": expected})),
            FormatError::TooLarge(m) => ApiError::new(code, m),
            FormatError::Io(m) => ApiError::internal("reading an upload", &m),
        }
    }
}

impl From<ImageError> for ApiError {
    fn from(e: ImageError) -> ApiError {
        let code = e.code();
        match e {
            ImageError::Unsupported(m) | ImageError::Malformed(m) | ImageError::TooLarge(m) => {
                ApiError::new(code, m)
            }
        }
    }
}
