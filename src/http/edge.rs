//! What wraps every route: the request id (echoed or made, on every response, in the request's
//! log line and in 5xx bodies) and CORS for browser clients (`--cors-origin`).

use std::time::Duration;

use axum::extract::Request;
use axum::http::{HeaderName, HeaderValue, Method, header};
use axum::middleware::Next;
use axum::response::Response;
use tower_http::cors::{AllowOrigin, CorsLayer};
use tracing::Instrument;

/// The request id header, read from the client and always answered.
pub const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

tokio::task_local! {
    /// The id of the request being served, for `ApiError` to quote in a 5xx body.
    static CURRENT: String;
}

/// The id of the request this task serves, if any.
pub fn current_request_id() -> Option<String> {
    CURRENT.try_with(Clone::clone).ok()
}

/// The client's id when it is a short token of visible ASCII (so it is safe in logs and headers),
/// else a new one.
fn request_id(req: &Request) -> String {
    req.headers()
        .get(&REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 128 && v.bytes().all(|b| b.is_ascii_graphic()))
        .map(str::to_string)
        .unwrap_or_else(|| crate::store::new_id("req"))
}

/// Middleware: tags the request with its id (a span around the handler, so every line it logs
/// carries it), logs one line when it is answered, and sets `X-Request-Id` on the response.
pub async fn with_request_id(req: Request, next: Next) -> Response {
    let id = request_id(&req);
    let method = req.method().clone();
    let path = req.uri().path().to_string();
    let span = tracing::info_span!("request", request_id = %id);
    let started = std::time::Instant::now();
    let mut resp = CURRENT
        .scope(id.clone(), next.run(req))
        .instrument(span.clone())
        .await;
    let status = resp.status().as_u16();
    span.in_scope(|| {
        tracing::info!(
            %method,
            path,
            status,
            ms = started.elapsed().as_secs_f64() * 1e3,
            "answered"
        )
    });
    if let Ok(v) = HeaderValue::from_str(&id) {
        resp.headers_mut().insert(REQUEST_ID, v);
    }
    resp
}

/// Headers a browser script may read beyond the CORS-safelisted ones.
const EXPOSED: [&str; 7] = [
    "location",
    "x-request-id",
    "x-pointd-dropped-fields",
    "x-pointd-dropped-points",
    "retry-after",
    "etag",
    "content-disposition",
];

/// The CORS layer for `--cors-origin` values, `None` when there are none (browsers then get no
/// `Access-Control-Allow-*`, so other origins cannot read answers). `*` allows any origin; it
/// must stand alone, and `Config::check_exposure` refuses it with `--auth keys`, since any page
/// could then use a key a browser holds.
pub fn cors(origins: &[String]) -> Result<Option<CorsLayer>, String> {
    if origins.is_empty() {
        return Ok(None);
    }
    let allow = if origins.iter().any(|o| o == "*") {
        if origins.len() > 1 {
            return Err("--cors-origin `*` allows every origin; give it alone".into());
        }
        AllowOrigin::any()
    } else {
        let mut list = Vec::new();
        for o in origins {
            let host = o
                .strip_prefix("http://")
                .or_else(|| o.strip_prefix("https://"));
            let well_formed = host.is_some_and(|h| !h.is_empty() && !h.contains('/'));
            let value = HeaderValue::from_str(o).ok().filter(|_| well_formed);
            match value {
                Some(v) => list.push(v),
                None => {
                    return Err(format!(
                        "--cors-origin `{o}` is not an origin (scheme://host[:port], no path), or `*`"
                    ));
                }
            }
        }
        AllowOrigin::list(list)
    };
    Ok(Some(
        CorsLayer::new()
            .allow_origin(allow)
            // The methods and request headers the API uses.
            .allow_methods([Method::GET, Method::POST, Method::DELETE])
            .allow_headers([header::CONTENT_TYPE, header::AUTHORIZATION, REQUEST_ID])
            .expose_headers(EXPOSED.map(HeaderName::from_static))
            .max_age(Duration::from_secs(3600)),
    ))
}
