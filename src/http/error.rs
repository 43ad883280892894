//! `ApiError`: the one error response of the API, `{"error":{"code","message","details"}}`.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde_json::{Value, json};
use utoipa::ToSchema;

use crate::io::FormatError;
use crate::jobs::JobError;
use crate::store::StoreError;

/// The body of every error response.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

/// A stable snake_case `code` (listed in docs/api.md), a human message, and optional details.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// invalid_params, invalid_json, not_found, conflict, payload_too_large, unsupported_format,
    /// malformed_cloud, queue_full, insufficient_storage, internal.
    pub code: String,
    pub message: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub details: Option<Value>,
}

/// An error on its way to becoming a response.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    pub details: Option<Value>,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError {
            status,
            code,
            message: message.into(),
            details: None,
        }
    }

    pub fn with_details(mut self, details: Value) -> ApiError {
        self.details = Some(details);
        self
    }

    pub fn invalid_params(message: impl Into<String>, field: &str) -> ApiError {
        ApiError::new(StatusCode::BAD_REQUEST, "invalid_params", message)
            .with_details(json!({"field": field}))
    }

    pub fn not_found(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::NOT_FOUND, "not_found", message)
    }

    pub fn too_large(limit: u64) -> ApiError {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload_too_large",
            format!("the upload exceeds the limit of {limit} bytes (POINTD_MAX_UPLOAD_BYTES)"),
        )
        .with_details(json!({"limitBytes": limit}))
    }

    /// A 500 that says nothing of internals; the cause is logged here instead.
    pub fn internal(context: &str, cause: &dyn std::fmt::Display) -> ApiError {
        tracing::error!(%cause, "{context}");
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "internal error; the server log has the details",
        )
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.to_string(),
                message: self.message,
                details: self.details,
            },
        };
        let mut resp = (self.status, axum::Json(body)).into_response();
        if self.status == StatusCode::TOO_MANY_REQUESTS
            || self.status == StatusCode::SERVICE_UNAVAILABLE
        {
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
        match e {
            StoreError::NotFound { what, id } => {
                ApiError::not_found(format!("{what} {id} not found"))
            }
            StoreError::Conflict(m) => ApiError::new(StatusCode::CONFLICT, "conflict", m),
            StoreError::QueueFull { limit } => ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                "queue_full",
                format!("the job queue is full ({limit} queued); retry later"),
            )
            .with_details(json!({"limit": limit})),
            StoreError::InsufficientStorage(m) => ApiError::new(
                StatusCode::INSUFFICIENT_STORAGE,
                "insufficient_storage",
                "the server is out of storage space",
            )
            .with_details(json!({"cause": m})),
            other => ApiError::internal("storage error", &other),
        }
    }
}

impl From<JobError> for ApiError {
    fn from(e: JobError) -> ApiError {
        match &e {
            JobError::InvalidParams { field, .. } => {
                let mut err =
                    ApiError::new(StatusCode::BAD_REQUEST, "invalid_params", e.to_string());
                if let Some(f) = field {
                    err = err.with_details(json!({"field": f}));
                }
                err
            }
            JobError::UnknownType(t) => {
                ApiError::new(StatusCode::BAD_REQUEST, "invalid_params", e.to_string())
                    .with_details(json!({"field": "type", "value": t, "known": crate::jobs::KINDS}))
            }
            JobError::InvalidInput(m) => {
                ApiError::new(StatusCode::BAD_REQUEST, "invalid_params", m.clone())
            }
            JobError::Canceled => ApiError::new(StatusCode::CONFLICT, "conflict", "canceled"),
            JobError::Failed { code, message } => {
                ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, code, message.clone())
            }
        }
    }
}

impl From<FormatError> for ApiError {
    fn from(e: FormatError) -> ApiError {
        match e {
            FormatError::Unsupported(m) => ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_format",
                format!("{m}; supported: ply (ascii, binary_little_endian, binary_big_endian)"),
            ),
            FormatError::Malformed {
                message,
                line,
                byte,
                expected,
            } => ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "malformed_cloud", message)
                .with_details(json!({"line": line, "byte": byte, "expected": expected})),
            FormatError::TooLarge(m) => {
                ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", m)
            }
            FormatError::Io(m) => ApiError::internal("reading an upload", &m),
        }
    }
}
