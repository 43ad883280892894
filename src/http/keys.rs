//! Key routes (admin only): make a key for any tenant, list keys, revoke one.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::error::{ApiError, ErrorBody};
use super::extract::{Json, Path, Query, empty_as_none};
use super::shared::located;
use crate::store::keys::{self, KeyRecord, Role};

/// A key request.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateKey {
    /// The tenant the key acts for: 1–64 of `A-Z a-z 0-9 . _ -`. A new name makes a new tenant.
    #[schema(min_length = 1, max_length = 64, pattern = "^[A-Za-z0-9._-]{1,64}$")]
    pub tenant: String,
    pub role: Role,
    /// A label, e.g. who holds the key.
    #[serde(default)]
    #[schema(max_length = 200)]
    pub name: Option<String>,
}

/// A new key: its token is shown here once and never again.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct NewKey {
    #[serde(flatten)]
    pub key: KeyRecord,
    /// Send it as `Authorization: Bearer <token>`. Only its hash is kept.
    pub token: String,
}

/// Checks a tenant name and a key label (400 `invalid_params`).
pub fn check_key_request(tenant: &str, name: Option<&str>) -> Result<(), ApiError> {
    if !keys::valid_tenant(tenant) {
        return Err(ApiError::invalid_params(
            format!("tenant must be 1-64 of A-Z a-z 0-9 . _ -, got {tenant:?}"),
            "tenant",
        ));
    }
    if name.is_some_and(|n| n.chars().count() > 200) {
        return Err(ApiError::invalid_params(
            "name must be at most 200 characters",
            "name",
        ));
    }
    Ok(())
}

#[utoipa::path(post, path = "/v1/keys", operation_id = "createKey", tag = "keys", request_body = CreateKey,
    responses(
        (status = 201, description = "Made; the token is in this answer only", body = NewKey),
        (status = 400, description = "invalid_json or invalid_params (details.field names the field)", body = ErrorBody),
        (status = 413, description = "The request is over 2 MiB (payload_too_large)", body = ErrorBody)))]
pub async fn create(
    State(st): State<AppState>,
    Json(req): Json<CreateKey>,
) -> Result<Response, ApiError> {
    check_key_request(&req.tenant, req.name.as_deref())?;
    let (key, token) =
        keys::create(&st.store.db, &req.tenant, req.role, req.name.as_deref()).await?;
    let location = format!("/v1/keys/{}", key.id);
    Ok(located(
        StatusCode::CREATED,
        location,
        NewKey { key, token },
    ))
}

/// Listing filter.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListKeysQuery {
    /// Only this tenant's keys. Empty: every tenant's.
    #[serde(default, deserialize_with = "empty_as_none")]
    pub tenant: Option<String>,
}

/// Every key, revoked ones too.
#[derive(Debug, Serialize, ToSchema)]
pub struct KeyList {
    pub items: Vec<KeyRecord>,
}

#[utoipa::path(get, path = "/v1/keys", operation_id = "listKeys", tag = "keys", params(ListKeysQuery),
    responses((status = 200, description = "Every key, in creation order; never a token", body = KeyList),
        (status = 400, description = "A query parameter given twice (invalid_params)", body = ErrorBody)))]
pub async fn list(
    State(st): State<AppState>,
    Query(q): Query<ListKeysQuery>,
) -> Result<axum::Json<KeyList>, ApiError> {
    let items = keys::list(&st.store.db, q.tenant.as_deref()).await?;
    Ok(axum::Json(KeyList { items }))
}

#[utoipa::path(delete, path = "/v1/keys/{id}", operation_id = "revokeKey", tag = "keys", params(("id" = String, Path)),
    responses((status = 200, description = "Revoked at once (it stays listed, with revokedAt)", body = KeyRecord),
        (status = 404, description = "No such key (not_found)", body = ErrorBody)))]
pub async fn revoke(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<axum::Json<KeyRecord>, ApiError> {
    Ok(axum::Json(keys::revoke(&st.store.db, &id).await?))
}
