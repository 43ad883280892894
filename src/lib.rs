//! pointd: a point-cloud processing service (upload, queue Open3D-compatible jobs, download results).

/// Declares `$name`, whose OpenAPI schema is a string enum of `$values` (a `&[&str]` known at
/// run time, such as the kind registry's `KINDS`), for `#[schema(value_type = $name)]`.
macro_rules! string_enum_schema {
    ($(#[$doc:meta])* $name:ident = $values:expr, $description:literal) => {
        $(#[$doc])*
        pub struct $name;

        impl utoipa::PartialSchema for $name {
            fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
                utoipa::openapi::ObjectBuilder::new()
                    .schema_type(utoipa::openapi::Type::String)
                    .enum_values(Some($values.iter().copied()))
                    .description(Some($description))
                    .into()
            }
        }

        impl utoipa::ToSchema for $name {
            fn name() -> std::borrow::Cow<'static, str> {
                stringify!($name).into()
            }
        }
    };
}

/// Pure algorithms (math crates only).
pub mod algo;
/// Wiring: pools, migrations, stores, scheduler, router, graceful shutdown.
pub mod app;
/// The benchmark harness behind `pointd bench`.
pub mod bench;
/// Webhooks: callback target checks (SSRF), signatures, and the outbox sender.
pub mod callback;
/// `pointd run`: one job on local files, without a server.
pub mod cli;
/// The data model: point clouds and meshes.
pub mod cloud;
/// The stable error codes and the `ErrorCode` mapping of domain errors.
pub mod code;
/// Clouds between blobs and memory, shared by the worker and the HTTP handlers.
pub mod codec;
/// Configuration from flags and `POINTD_*` environment variables.
pub mod config;
/// HTTP API (axum), the one error response type, and the OpenAPI document.
pub mod http;
/// File formats (PLY, PCD, LAS/LAZ, XYZ/CSV, images): sniffing, streaming decode and encode.
pub mod io;
/// Job kinds: params, validation, and running on in-memory inputs.
pub mod jobs;
/// All SQL and blob I/O.
pub mod store;
/// The scheduler: claiming, running on rayon, progress, cancel, crash recovery.
pub mod worker;
