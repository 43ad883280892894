//! Image routes: upload (raw body, size limit enforced while streaming), list, get, download, delete.
//! Images are job inputs (depth maps, colour, stereo views), kept apart from clouds.

use axum::body::Bytes;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::Response;
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ErrorBody};
use super::extract::{Path, Query};
use super::shared::{
    DeleteResponses, Upload, blob_response, body_error, check_quota, delete_with_blob, located,
    page_limit,
};
use crate::code::Code;
use crate::io::image as imageio;
use crate::store::images::{self, ImageRecord};
use crate::store::new_id;

/// Images are decoded from memory, so their bodies have a cap of their own below the cloud limit.
pub const MAX_IMAGE_BYTES: u64 = 1 << 30;

/// Upload options.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ImageUploadQuery {
    /// Name of the image (default `image`).
    pub name: Option<String>,
}

#[utoipa::path(post, path = "/v1/images", operation_id = "uploadImage", tag = "images", params(ImageUploadQuery),
    request_body(content = Vec<u8>, description = "The image file as a raw body: PNG (8/16-bit grey, grey+alpha, RGB, RGBA), TIFF (8/16-bit or 32-bit float greyscale) or PFM", content_type = "application/octet-stream"),
    responses((status = 201, description = "Stored; Location names the image", body = ImageRecord), (status = 400, description = "The body could not be read, or a query parameter given twice (invalid_params)", body = ErrorBody), (status = 413, description = "Over POINTD_MAX_UPLOAD_BYTES or 1 GiB, or more pixels than POINTD_MAX_JOB_POINTS (payload_too_large)", body = ErrorBody), (status = 415, description = "Not a supported image format (unsupported_format)", body = ErrorBody), (status = 422, description = "Malformed image (malformed_image)", body = ErrorBody), (status = 507, description = "Out of storage (insufficient_storage), or the tenant is at its --quota-bytes (over_quota)", body = ErrorBody)))]
pub async fn upload(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<ImageUploadQuery>,
    body: Upload,
) -> Result<Response, ApiError> {
    let (limit, declared, req) = body.into_parts();
    let limit = limit.min(MAX_IMAGE_BYTES);
    if declared.is_some_and(|n| n > limit) {
        return Err(ApiError::too_large(limit));
    }
    // Images are decoded from memory, so the body is gathered first, counting bytes as they arrive.
    // A declared length only sizes the first allocation, capped: the header is the client's word.
    let mut body = Vec::with_capacity(declared.unwrap_or(0).min(64 << 20) as usize);
    let mut chunks = req.into_body().into_data_stream();
    while let Some(chunk) = chunks.next().await {
        let chunk = chunk.map_err(|e| body_error(&e))?;
        if (body.len() + chunk.len()) as u64 > limit {
            return Err(ApiError::too_large(limit));
        }
        body.extend_from_slice(&chunk);
    }
    if body.is_empty() {
        return Err(ApiError::new(
            Code::MalformedImage,
            format!(
                "the body is empty; expected an image file: {}",
                imageio::SUPPORTED
            ),
        ));
    }
    let max_pixels = st.cfg.max_job_points;
    let body = Bytes::from(body);
    let decoded = body.clone();
    let (format, img) = tokio::task::spawn_blocking(move || {
        crate::codec::lower_thread_priority();
        imageio::decode(&decoded, max_pixels)
    })
    .await
    .map_err(|e| ApiError::internal("image decoder task", &e))??;
    st.store.space.check_write(body.len() as u64)?;
    check_quota(&st, &caller.tenant, body.len() as u64).await?;
    let mut writer = st.store.blobs.create().await?;
    if let Err(e) = writer.write(&body).await {
        writer.abort().await;
        return Err(e.into());
    }
    let info = writer.finish().await?;
    let row = ImageRecord {
        id: new_id("img"),
        name: q.name.unwrap_or_else(|| "image".into()),
        format: format.as_str().into(),
        width: img.width as i64,
        height: img.height as i64,
        channels: img.channels as i64,
        bit_depth: img.bit_depth() as i64,
        size_bytes: info.size_bytes as i64,
        sha256: info.sha256,
        blob_id: info.id,
        created_at: String::new(),
        tenant: caller.tenant.clone(),
    };
    let rec = match images::insert(&st.store.db, &row).await {
        Ok(r) => r,
        Err(e) => {
            let _ = st.store.delete_blob(&row.blob_id).await;
            return Err(e.into());
        }
    };
    if let Err(e) = check_quota(&st, &caller.tenant, 0).await {
        delete_with_blob(&st, || {
            images::delete(&st.store.db, &caller.tenant, &rec.id)
        })
        .await?;
        return Err(e);
    }
    let location = format!("/v1/images/{}", rec.id);
    Ok(located(StatusCode::CREATED, location, rec))
}

/// Listing options.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListImagesQuery {
    /// Page size (default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<u32>,
    /// The `nextCursor` of the previous page.
    pub cursor: Option<String>,
}

/// A page of images.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct ImagePage {
    pub items: Vec<ImageRecord>,
    /// Pass as `cursor` to get the next page; null on the last page.
    pub next_cursor: Option<String>,
}

#[utoipa::path(get, path = "/v1/images", operation_id = "listImages", tag = "images", params(ListImagesQuery),
    responses((status = 200, description = "A page of images, in id order", body = ImagePage), (status = 400, description = "A query parameter does not parse or is out of its range (invalid_params; details.field names it)", body = ErrorBody)))]
pub async fn list(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<ListImagesQuery>,
) -> Result<axum::Json<ImagePage>, ApiError> {
    let (items, next_cursor) = images::list(
        &st.store.db,
        &caller.tenant,
        page_limit(q.limit)?,
        q.cursor.as_deref(),
    )
    .await?;
    Ok(axum::Json(ImagePage { items, next_cursor }))
}

#[utoipa::path(get, path = "/v1/images/{id}", operation_id = "getImage", tag = "images", params(("id" = String, Path)),
    responses((status = 200, description = "The image's metadata", body = ImageRecord), (status = 404, description = "No such image (not_found)", body = ErrorBody)))]
pub async fn get(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<axum::Json<ImageRecord>, ApiError> {
    Ok(axum::Json(
        images::get(&st.store.db, &caller.tenant, &id).await?,
    ))
}

#[utoipa::path(get, path = "/v1/images/{id}/data", operation_id = "downloadImage", tag = "images", params(("id" = String, Path)),
    responses(
        (status = 200, description = "The uploaded file, byte for byte", content_type = "application/octet-stream", body = Vec<u8>),
        (status = 404, description = "No such image (not_found)", body = ErrorBody)))]
pub async fn download(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let rec = images::get(&st.store.db, &caller.tenant, &id).await?;
    let media = match rec.format.as_str() {
        "png" => imageio::ImageFormat::Png.media_type(),
        "tiff" => imageio::ImageFormat::Tiff.media_type(),
        _ => imageio::ImageFormat::Pfm.media_type(),
    };
    Ok(blob_response(
        &st,
        [(header::CONTENT_TYPE, media)],
        rec.blob_id.clone(),
        rec.size_bytes,
        Some(&rec.sha256),
    ))
}

#[utoipa::path(delete, path = "/v1/images/{id}", operation_id = "deleteImage", tag = "images", params(("id" = String, Path)),
    responses(DeleteResponses))]
pub async fn delete(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    delete_with_blob(&st, || images::delete(&st.store.db, &caller.tenant, &id)).await
}
