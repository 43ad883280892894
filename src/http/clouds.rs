//! Cloud routes: upload (raw or multipart, streamed with the size limit), list, get, download, delete.

use axum::body::{Body, Bytes};
use axum::extract::{FromRequest, Multipart, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures_util::{Stream, StreamExt};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ErrorBody};
use super::extract::{Path, Query, empty_as_none};
use super::shared::{
    DeleteResponses, Upload, blob_response, body_error, check_quota, delete_with_blob, located,
    page_limit,
};
use crate::cloud::stats::CloudStats;
use crate::code::Code;
use crate::codec::{self, cloud_row, lower_thread_priority};
use crate::io::{self, DecodeLimits, Format};
use crate::store::BlobInfo;
use crate::store::blobs::BlockingBlobs;
use crate::store::clouds::{self, CloudFilter};
use crate::store::{BlobWriter, CloudRecord};

/// Upload options.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct UploadQuery {
    /// Name of the cloud (default: the multipart file name, or `cloud`).
    pub name: Option<String>,
    /// Overrides format sniffing: ply, ply-ascii, ply-be, pcd, pcd-ascii, pcd-compressed, las, laz,
    /// xyz, csv (any variant of a family reads every encoding of it). Empty: sniff.
    #[serde(default, deserialize_with = "empty_as_none")]
    #[param(value_type = Option<FormatName>)]
    pub format: Option<String>,
}

#[utoipa::path(post, path = "/v1/clouds", operation_id = "uploadCloud", tag = "clouds", params(UploadQuery),
    request_body(content = Vec<u8>, description = "The cloud file: a raw body, or multipart/form-data with a `file` part", content_type = "application/octet-stream"),
    responses((status = 201, description = "Stored; Location names the cloud", body = CloudRecord), (status = 400, description = "A malformed multipart body, one without a `file` part, or a query parameter given twice (invalid_params)", body = ErrorBody), (status = 413, description = "Over POINTD_MAX_UPLOAD_BYTES or POINTD_MAX_POINTS (payload_too_large)", body = ErrorBody), (status = 415, description = "Not a supported format (unsupported_format)", body = ErrorBody), (status = 422, description = "Malformed file; details name the line or byte (malformed_cloud)", body = ErrorBody), (status = 507, description = "Out of storage (insufficient_storage), or the tenant is at its --quota-bytes (over_quota)", body = ErrorBody)))]
pub async fn upload(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<UploadQuery>,
    body: Upload,
) -> Result<Response, ApiError> {
    let (limit, declared, req) = body.into_parts();
    let format = match q.format.as_deref() {
        Some(f) => Some(parse_format(f)?),
        None => None,
    };
    let is_multipart = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("multipart/form-data"));
    check_quota(&st, &caller.tenant, declared.unwrap_or(0)).await?;
    let rec = if is_multipart {
        let mut mp = Multipart::from_request(req, &st)
            .await
            .map_err(|e| ApiError::new(Code::InvalidParams, e.body_text()))?;
        loop {
            let field = mp.next_field().await.map_err(multipart_error(limit))?;
            let Some(field) = field else {
                return Err(ApiError::invalid_params(
                    "multipart upload has no `file` part",
                    "file",
                ));
            };
            if field.name() != Some("file") {
                continue;
            }
            let name = q
                .name
                .clone()
                .or_else(|| field.file_name().map(strip_extension))
                .unwrap_or_else(|| "cloud".into());
            let chunks = futures_util::stream::unfold(field, move |mut f| async move {
                match f.chunk().await {
                    Ok(Some(c)) => Some((Ok(c), f)),
                    Ok(None) => None,
                    Err(e) => Some((Err(multipart_error(limit)(e)), f)),
                }
            });
            break ingest(&st, &caller.tenant, Box::pin(chunks), name, format, None).await?;
        }
    } else {
        let name = q.name.clone().unwrap_or_else(|| "cloud".into());
        let chunks = req
            .into_body()
            .into_data_stream()
            .map(|r| r.map_err(|e| body_error(&e)));
        ingest(
            &st,
            &caller.tenant,
            Box::pin(chunks),
            name,
            format,
            declared,
        )
        .await?
    };
    if let Err(e) = check_quota(&st, &caller.tenant, 0).await {
        // Stored past the quota by a body longer than declared (or undeclared): undone.
        delete_with_blob(&st, || {
            clouds::delete(&st.store.db, &caller.tenant, &rec.id)
        })
        .await?;
        return Err(e);
    }
    let location = format!("/v1/clouds/{}", rec.id);
    Ok(located(StatusCode::CREATED, location, rec))
}

/// Every `?format=` name `Format::parse` takes (its aliases too), lowercase.
pub const FORMAT_PARAM_NAMES: &[&str] = &[
    "ply",
    "ply-binary",
    "ply-le",
    "ply-ascii",
    "ply-be",
    "pcd",
    "pcd-binary",
    "pcd-ascii",
    "pcd-compressed",
    "pcd-binary-compressed",
    "las",
    "laz",
    "xyz",
    "txt",
    "pts",
    "csv",
];

string_enum_schema! {
    /// A `?format=` value: in the OpenAPI document, the enum of `FORMAT_PARAM_NAMES`.
    FormatName = FORMAT_PARAM_NAMES, "A cloud file format (docs/formats.md)."
}

/// A `?format=` value, or 415 naming the formats there are.
fn parse_format(f: &str) -> Result<Format, ApiError> {
    Format::parse(f).ok_or_else(|| {
        ApiError::new(
            Code::UnsupportedFormat,
            format!("unknown format `{f}`; supported: {}", io::FORMAT_NAMES),
        )
        .with_details(serde_json::json!({"field": "format"}))
    })
}

fn strip_extension(file: &str) -> String {
    let base = file.rsplit(['/', '\\']).next().unwrap_or(file);
    match base.rsplit_once('.') {
        Some((stem, _)) if !stem.is_empty() => stem.to_string(),
        _ => base.to_string(),
    }
}

fn multipart_error(limit: u64) -> impl Fn(axum::extract::multipart::MultipartError) -> ApiError {
    move |e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::too_large(limit)
        } else {
            ApiError::new(
                Code::InvalidParams,
                format!("bad multipart body: {}", e.body_text()),
            )
        }
    }
}

/// Streamed bytes between two free-space checks of an upload.
const CHECK_SPACE_EVERY: u64 = 4 << 20;

/// Bytes of the upload kept for sniffing.
const SNIFF_BYTES: usize = 4096;

/// Streams an upload into a new blob while a decoder validates it on a blocking thread; commits the blob
/// and the cloud row only when both succeed. Any failure leaves nothing behind.
async fn ingest(
    st: &AppState,
    tenant: &str,
    mut chunks: std::pin::Pin<Box<dyn Stream<Item = Result<Bytes, ApiError>> + Send + '_>>,
    name: String,
    format: Option<Format>,
    body_len: Option<u64>,
) -> Result<CloudRecord, ApiError> {
    let limit = st.cfg.max_upload_bytes;
    // Sniff from the first bytes; a PCD header's DATA line (the exact encoding) fits in SNIFF_BYTES.
    let mut head = Vec::new();
    let mut first: Vec<Bytes> = Vec::new();
    while head.len() < SNIFF_BYTES {
        match chunks.next().await {
            Some(Ok(c)) => {
                head.extend_from_slice(&c[..c.len().min(SNIFF_BYTES - head.len())]);
                first.push(c);
            }
            Some(Err(e)) => return Err(e),
            None => break,
        }
    }
    if head.is_empty() {
        return Err(ApiError::new(
            Code::MalformedCloud,
            "the body is empty; expected a cloud file (ply, pcd, las, laz, xyz)",
        )
        .with_details(serde_json::json!({"byte": 0, "expected": "a file header"})));
    }
    let format = match format.or_else(|| io::sniff(&head)) {
        Some(f) => f,
        None => {
            return Err(ApiError::new(Code::UnsupportedFormat,
                format!(
                    "the body is not a recognised cloud format ({}); supported: PLY, PCD, LAS/LAZ, XYZ/CSV text (use ?format= to override sniffing)",
                    io::describe_head(&head)
                ),
            )
            .with_details(serde_json::json!({"seen": String::from_utf8_lossy(&head[..head.len().min(24)])})));
        }
    };
    // The stored name says which encoding the bytes are in (a same-format download returns them);
    // an override of another family wins, and its decoder judges the bytes.
    let stored_format = io::sniff_encoding(&head)
        .filter(|s| s.family() == format.family())
        .unwrap_or(format);
    let (tx, rx) = tokio::sync::mpsc::channel::<Bytes>(16);
    let limits = DecodeLimits {
        max_points: st.cfg.max_points,
        body_len,
    };
    let decoder = tokio::task::spawn_blocking(move || {
        lower_thread_priority();
        codec::scan_stream(rx, format, limits)
    });
    let mut writer = st.store.blobs.create().await?;
    let streamed = stream_into(st, &mut writer, &tx, first, &mut chunks, limit).await;
    drop(tx);
    let decoded = decoder.await;
    let result = match (streamed, decoded) {
        (Err(e), _) => Err(e),
        (Ok(()), Err(join)) => Err(ApiError::internal("decoder task", &join)),
        (Ok(()), Ok(Err(fe))) => Err(ApiError::from(fe)),
        (Ok(()), Ok(Ok(stats))) => Ok(stats),
    };
    let blob_id = writer.id().to_string();
    let stored = match result {
        Ok(stats) => match writer.finish().await {
            Ok(info) => match stats {
                Some(stats) => Ok((stats, info)),
                None => scan_stored(st, &info, format).await.map(|s| (s, info)),
            },
            Err(e) => Err(e.into()),
        },
        Err(e) => {
            writer.abort().await;
            Err(e)
        }
    };
    let stored = match stored {
        Ok((stats, info)) => {
            let row = cloud_row(&stats, &info, name, stored_format, None, tenant);
            clouds::insert(&st.store.db, &row)
                .await
                .map_err(ApiError::from)
        }
        Err(e) => Err(e),
    };
    if stored.is_err() {
        // abort() cannot commit on a full disk; this delete may use the reserve.
        let _ = st.store.delete_blob(&blob_id).await;
    }
    stored
}

/// The statistics of a stored upload read back from its blob (LAS/LAZ: the crate needs `Seek`).
async fn scan_stored(
    st: &AppState,
    info: &BlobInfo,
    format: Format,
) -> Result<CloudStats, ApiError> {
    let blobs = BlockingBlobs::current(st.store.blobs.clone());
    let info = info.clone();
    let max_points = st.cfg.max_points;
    tokio::task::spawn_blocking(move || {
        lower_thread_priority();
        codec::scan_blob(&blobs, &info, format, max_points)
    })
    .await
    .map_err(|e| ApiError::internal("decoder task", &e))?
    .map_err(ApiError::from)
}

/// Copies chunks into the blob and the decoder, enforcing the byte limit as they arrive. When the decoder
/// stops early (it found an error), stops reading the body: its error is the answer.
async fn stream_into(
    st: &AppState,
    writer: &mut Box<dyn BlobWriter>,
    tx: &tokio::sync::mpsc::Sender<Bytes>,
    first: Vec<Bytes>,
    chunks: &mut std::pin::Pin<Box<dyn Stream<Item = Result<Bytes, ApiError>> + Send + '_>>,
    limit: u64,
) -> Result<(), ApiError> {
    let mut total = 0u64;
    let mut pending = first.into_iter();
    loop {
        let chunk = match pending.next() {
            Some(c) => c,
            None => match chunks.next().await {
                Some(c) => c?,
                None => return Ok(()),
            },
        };
        let before = total;
        total += chunk.len() as u64;
        if total > limit {
            return Err(ApiError::too_large(limit));
        }
        // A body without a declared length is checked against the watermark as it grows.
        if before / CHECK_SPACE_EVERY != total / CHECK_SPACE_EVERY {
            st.store.space.check_write(0)?;
        }
        writer.write(&chunk).await?;
        if tx.send(chunk).await.is_err() {
            // The decoder only stops reading early when it has found an error; its verdict is the
            // answer, so the rest of the body is not read.
            return Ok(());
        }
    }
}

/// Listing filters.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(rename_all = "camelCase")]
pub struct ListCloudsQuery {
    /// Exact name.
    pub name: Option<String>,
    /// Only clouds produced by this job.
    pub source_job: Option<String>,
    /// true: only uploads; false: only job results.
    pub uploaded: Option<bool>,
    /// Page size (default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<u32>,
    /// The `nextCursor` of the previous page.
    pub cursor: Option<String>,
}

/// A page of clouds.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct CloudPage {
    pub items: Vec<CloudRecord>,
    /// Pass as `cursor` to get the next page; null on the last page.
    pub next_cursor: Option<String>,
}

#[utoipa::path(get, path = "/v1/clouds", operation_id = "listClouds", tag = "clouds", params(ListCloudsQuery),
    responses((status = 200, description = "A page of clouds, in id order", body = CloudPage), (status = 400, description = "A query parameter does not parse or is out of its range (invalid_params; details.field names it)", body = ErrorBody)))]
pub async fn list(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<ListCloudsQuery>,
) -> Result<axum::Json<CloudPage>, ApiError> {
    let (items, next_cursor) = clouds::list(
        &st.store.db,
        &caller.tenant,
        &CloudFilter {
            name: q.name,
            source_job: q.source_job,
            uploaded: q.uploaded,
            limit: page_limit(q.limit)?,
            cursor: q.cursor,
        },
    )
    .await?;
    Ok(axum::Json(CloudPage { items, next_cursor }))
}

#[utoipa::path(get, path = "/v1/clouds/{id}", operation_id = "getCloud", tag = "clouds", params(("id" = String, Path)),
    responses((status = 200, description = "The cloud's metadata", body = CloudRecord), (status = 404, description = "No such cloud (not_found)", body = ErrorBody)))]
pub async fn get(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<axum::Json<CloudRecord>, ApiError> {
    Ok(axum::Json(
        clouds::get(&st.store.db, &caller.tenant, &id).await?,
    ))
}

/// Download options.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct DownloadQuery {
    /// ply (binary little-endian), ply-ascii, ply-be, pcd (binary), pcd-ascii, pcd-compressed
    /// (binary_compressed, LZF), las, laz, xyz (space-separated with a header row), csv.
    /// Default: the stored format, byte for byte. Fields the format cannot carry are named in
    /// `X-Pointd-Dropped-Fields`; points LAS/LAZ cannot hold (non-finite coordinates) are counted
    /// in `X-Pointd-Dropped-Points`. Empty: the stored format.
    #[serde(default, deserialize_with = "empty_as_none")]
    #[param(value_type = Option<FormatName>)]
    pub format: Option<String>,
}

#[utoipa::path(get, path = "/v1/clouds/{id}/data", operation_id = "downloadCloud", tag = "clouds", params(("id" = String, Path), DownloadQuery),
    responses(
        (status = 200, description = "The cloud file, streamed", content_type = "application/octet-stream", body = Vec<u8>,
            headers(("X-Pointd-Dropped-Fields" = String, description = "Comma-separated fields the requested format cannot carry (absent when none)"),
                ("X-Pointd-Dropped-Points" = u64, description = "Points left out because the format cannot hold their non-finite coordinates (LAS/LAZ; absent when none)"))),
        (status = 404, description = "No such cloud (not_found)", body = ErrorBody),
        (status = 400, description = "A query parameter does not parse or is out of its range (invalid_params; details.field names it)", body = ErrorBody),
        (status = 413, description = "A conversion of a cloud over POINTD_MAX_JOB_POINTS (payload_too_large); the stored format always streams", body = ErrorBody),
        (status = 415, description = "An unknown `format` (unsupported_format)", body = ErrorBody)))]
pub async fn download(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<DownloadQuery>,
) -> Result<Response, ApiError> {
    let rec = clouds::get(&st.store.db, &caller.tenant, &id).await?;
    let stored = Format::parse(&rec.format);
    let wanted = match q.format.as_deref() {
        Some(f) => parse_format(f)?,
        None => stored.unwrap_or(Format::Ply),
    };
    let filename = format!("{}.{}", rec.name, wanted.extension());
    let dropped = if Some(wanted) == stored {
        Vec::new()
    } else {
        wanted.dropped_fields(rec.fields.iter().map(|f| f.name.as_str()))
    };
    let headers = [
        (header::CONTENT_TYPE, wanted.media_type().to_string()),
        (
            header::CONTENT_DISPOSITION,
            format!("attachment; filename=\"{}\"", filename.replace('"', "")),
        ),
    ];
    if Some(wanted) == stored {
        return Ok(blob_response(
            &st,
            headers,
            rec.blob_id.clone(),
            rec.size_bytes,
            Some(&rec.sha256),
        ));
    }
    // A conversion decodes the whole cloud; refuse it before the 200 goes out.
    if rec.point_count > st.cfg.max_job_points {
        return Err(ApiError::new(
            Code::PayloadTooLarge,
            format!(
                "converting cloud {id} ({} points) to {} needs it in memory, over POINTD_MAX_JOB_POINTS ({}); download it in its stored format ({}), which streams",
                rec.point_count,
                wanted.as_str(),
                st.cfg.max_job_points,
                rec.format
            ),
        ));
    }
    let mut headers = (headers, axum::http::HeaderMap::new());
    if !dropped.is_empty()
        && let Ok(v) = dropped.join(",").parse()
    {
        headers.1.insert(DROPPED_FIELDS, v);
    }
    if !wanted.carries_non_finite() && rec.nan_count > 0 {
        headers.1.insert(DROPPED_POINTS, rec.nan_count.into());
    }
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Bytes, std::io::Error>>(8);
    let blobs = BlockingBlobs::current(st.store.blobs.clone());
    let max_points = st.cfg.max_job_points;
    tokio::task::spawn_blocking(move || {
        lower_thread_priority();
        codec::transcode_to_channel(&blobs, &rec, max_points, wanted, tx);
    });
    let stream =
        futures_util::stream::unfold(rx, |mut rx| async move { rx.recv().await.map(|x| (x, rx)) });
    Ok((headers, Body::from_stream(stream)).into_response())
}

/// Response header naming the fields a download format could not carry (comma-separated).
const DROPPED_FIELDS: &str = "x-pointd-dropped-fields";

/// Response header counting the points a download format could not hold (NaN/inf coordinates in LAS).
const DROPPED_POINTS: &str = "x-pointd-dropped-points";

#[utoipa::path(delete, path = "/v1/clouds/{id}", operation_id = "deleteCloud", tag = "clouds", params(("id" = String, Path)),
    responses(DeleteResponses))]
pub async fn delete(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    delete_with_blob(&st, || clouds::delete(&st.store.db, &caller.tenant, &id)).await
}
