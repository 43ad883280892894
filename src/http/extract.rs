//! Extractors whose rejections are `ApiError`s, and the fallbacks for unknown routes and methods,
//! so that every refusal the router or an extractor makes has the one JSON error shape.

use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::StatusCode;
use axum::http::request::Parts;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer};
use serde_json::json;

use super::error::ApiError;
use crate::code::Code;

/// The query string deserialized as `T`; a value that does not fit is 400 `invalid_params` with
/// `details.field` naming the parameter.
pub struct Query<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for Query<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Query<T>, ApiError> {
        parse_query(parts.uri.query().unwrap_or("")).map(Query)
    }
}

/// Deserializes a raw query string, naming the parameter that failed.
pub fn parse_query<T: DeserializeOwned>(raw: &str) -> Result<T, ApiError> {
    let de = serde_urlencoded::Deserializer::new(form_urlencoded::parse(raw.as_bytes()));
    serde_path_to_error::deserialize(de).map_err(|e| {
        let field = match e.path().to_string() {
            p if p == "." => "query".to_string(),
            p => p,
        };
        ApiError::invalid_params(format!("query parameter {field}: {}", e.inner()), &field)
    })
}

/// Path segments deserialized as `T`. An id that does not even decode (invalid UTF-8) names no
/// resource, so it is 404 `not_found`, which every route with an id already answers.
pub struct Path<T>(pub T);

impl<T: DeserializeOwned + Send, S: Send + Sync> FromRequestParts<S> for Path<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Path<T>, ApiError> {
        match axum::extract::Path::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Path(v)) => Ok(Path(v)),
            Err(e) => Err(ApiError::not_found(format!(
                "no such resource: {}",
                e.body_text()
            ))),
        }
    }
}

/// A JSON request body deserialized as `T`: 413 `payload_too_large` over the body limit, 400
/// `invalid_json` (with the line and column) when it is not JSON or not a `T`.
pub struct Json<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for Json<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Json<T>, ApiError> {
        let body = Bytes::from_request(req, state).await.map_err(|e| {
            if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::new(
                    Code::PayloadTooLarge,
                    format!("the body is too large: {}", e.body_text()),
                )
                .with_details(json!({"limitBytes": JSON_BODY_LIMIT}))
            } else {
                ApiError::new(
                    Code::InvalidJson,
                    format!("reading the body failed: {}", e.body_text()),
                )
            }
        })?;
        serde_json::from_slice(&body).map(Json).map_err(|e| {
            ApiError::new(
                Code::InvalidJson,
                format!("the body is not a valid request: {e}"),
            )
            .with_details(json!({"line": e.line(), "column": e.column()}))
        })
    }
}

/// axum's default limit of a buffered body (`DefaultBodyLimit`), which JSON bodies keep.
pub const JSON_BODY_LIMIT: u64 = 2 << 20;

/// For query parameters where an empty value (`?status=`, as an HTML form sends an unset field)
/// means the parameter is absent.
pub fn empty_as_none<'de, D, T>(de: D) -> Result<Option<T>, D::Error>
where
    D: Deserializer<'de>,
    T: serde::de::DeserializeOwned,
{
    match Option::<String>::deserialize(de)? {
        None => Ok(None),
        Some(s) if s.is_empty() => Ok(None),
        Some(s) => {
            T::deserialize(serde::de::value::StringDeserializer::<D::Error>::new(s)).map(Some)
        }
    }
}

/// The fallback of unknown routes.
pub async fn not_found() -> ApiError {
    ApiError::not_found("no such route; see /v1/openapi.json or /docs")
}

/// The answer to a method a route does not have (axum adds the `Allow` header).
pub async fn method_not_allowed() -> ApiError {
    ApiError::new(
        Code::MethodNotAllowed,
        "this route does not take that method; the Allow header lists those it takes",
    )
}
