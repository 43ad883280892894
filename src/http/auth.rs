//! Who is calling: `--auth keys` checks the bearer key and the role a route needs, and every
//! handler gets the caller's tenant, so that it only ever sees that tenant's rows.

use axum::extract::{FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::AppState;
use super::error::ApiError;
use crate::code::Code;
use crate::config::AuthMode;
use crate::store::keys::{self, DEFAULT_TENANT, Role};

/// The caller of a request: its tenant and role (and key id, in keys mode).
#[derive(Debug, Clone)]
pub struct Caller {
    pub tenant: String,
    pub role: Role,
    pub key: Option<String>,
}

impl Caller {
    /// The caller of `--auth none`: the default tenant, with every right.
    pub fn anonymous() -> Caller {
        Caller {
            tenant: DEFAULT_TENANT.to_string(),
            role: Role::Admin,
            key: None,
        }
    }
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &AppState) -> Result<Caller, ApiError> {
        // `require_key` puts it there on every routed request; a route without it is a wiring bug,
        // and answering it as nobody's is safer than as the default tenant's.
        parts
            .extensions
            .get::<Caller>()
            .cloned()
            .ok_or_else(|| ApiError::internal("no caller on the request", &"auth layer missing"))
    }
}

/// Paths anyone may read in every mode: liveness for load balancers, and the API's description.
pub fn is_public(path: &str) -> bool {
    path == "/v1/health"
        || path == "/v1/openapi.json"
        || path == "/docs"
        || path.starts_with("/docs/")
}

/// The least role a request needs: key management is admin's; anything but a read is a write.
pub fn required_role(method: &Method, path: &str) -> Role {
    if path == "/v1/keys" || path.starts_with("/v1/keys/") {
        Role::Admin
    } else if matches!(*method, Method::GET | Method::HEAD) {
        Role::Read
    } else {
        Role::Write
    }
}

/// The bearer token of a request, if it has a well-formed `Authorization: Bearer` header.
pub fn bearer(headers: &axum::http::HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = v.split_once(' ')?;
    let token = token.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

fn unauthorized(message: &str) -> Response {
    let mut resp = ApiError::new(Code::Unauthorized, message).into_response();
    resp.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        header::HeaderValue::from_static("Bearer realm=\"pointd\""),
    );
    resp
}

fn with_article(r: Role) -> &'static str {
    match r {
        Role::Read => "a read",
        Role::Write => "a write",
        Role::Admin => "an admin",
    }
}

/// Middleware: finds the caller (the anonymous one in `none` mode; the key's tenant and role in
/// `keys` mode, 401 without a working key), checks the route's role (403), and hands the caller on.
pub async fn require_key(State(st): State<AppState>, mut req: Request, next: Next) -> Response {
    let path = req.uri().path();
    if is_public(path) {
        return next.run(req).await;
    }
    let caller = match st.cfg.auth {
        AuthMode::None => Caller::anonymous(),
        AuthMode::Keys => {
            let Some(token) = bearer(req.headers()) else {
                return unauthorized(
                    "this service needs an API key: send `Authorization: Bearer <key>`",
                );
            };
            match keys::authenticate(&st.store.db, token).await {
                Ok(Some(k)) => Caller {
                    tenant: k.tenant,
                    role: k.role,
                    key: Some(k.id),
                },
                Ok(None) => return unauthorized("the API key is not valid, or was revoked"),
                Err(e) => return ApiError::from(e).into_response(),
            }
        }
    };
    let need = required_role(req.method(), path);
    if caller.role < need {
        return ApiError::new(
            Code::Forbidden,
            format!(
                "{} key may not do this; it needs {} key",
                with_article(caller.role),
                with_article(need)
            ),
        )
        .with_details(serde_json::json!({"role": caller.role, "required": need}))
        .into_response();
    }
    req.extensions_mut().insert(caller);
    next.run(req).await
}
