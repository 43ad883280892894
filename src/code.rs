//! The stable error codes: one table gives each code its name, HTTP status and `pointd run` exit
//! code, and `ErrorCode` maps each domain error to its code once, for every front end.

use serde::Serialize;
use utoipa::ToSchema;

/// Declares `Code` from one row per code: `Variant = "name", HTTP status (0: only ever a failed
/// job's code, never a response), CLI exit code;`.
macro_rules! codes {
    ($( $(#[$doc:meta])* $variant:ident = $name:literal, $status:literal, $exit:literal; )*) => {
        /// A stable snake_case error code, as it appears in `error.code`.
        // utoipa ignores per-variant renames made by a macro, so the names follow `rename_all`;
        // the test `registry::the_spec_lists_exactly_the_codes` holds them equal to `$name`.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, ToSchema)]
        #[serde(rename_all = "snake_case")]
        pub enum Code {
            $( $(#[$doc])* $variant, )*
        }

        impl Code {
            /// Every code, in table order.
            pub const ALL: &'static [Code] = &[$(Code::$variant),*];

            /// The name written in `error.code`.
            pub const fn name(self) -> &'static str {
                match self { $(Code::$variant => $name,)* }
            }

            /// The HTTP status a response with this code has; `None` for codes that only a failed
            /// job carries (in `job.error`).
            pub const fn http_status(self) -> Option<u16> {
                match self { $(Code::$variant => if $status == 0 { None } else { Some($status) },)* }
            }

            /// The exit code of `pointd run` when this error stops it before the job runs (a job
            /// that runs and fails always exits 1).
            pub const fn exit_code(self) -> u8 {
                match self { $(Code::$variant => $exit,)* }
            }
        }
    };
}

codes! {
    /// The request body is not JSON.
    InvalidJson = "invalid_json", 400, 2;
    /// Unknown job type, bad or unknown parameter, missing or extra input.
    InvalidParams = "invalid_params", 400, 2;
    /// `--auth keys`: no `Authorization: Bearer` key, or not a working one.
    Unauthorized = "unauthorized", 401, 2;
    /// The key's role may not do this (a `read` key writing, a non-admin managing keys).
    Forbidden = "forbidden", 403, 2;
    /// No such cloud, image, job, artifact, route or input file.
    NotFound = "not_found", 404, 3;
    /// The route exists, but not with this method (the `Allow` header lists its methods).
    MethodNotAllowed = "method_not_allowed", 405, 2;
    /// The resource is in use.
    Conflict = "conflict", 409, 1;
    /// Over a byte or point limit.
    PayloadTooLarge = "payload_too_large", 413, 3;
    /// Not a format pointd reads.
    UnsupportedFormat = "unsupported_format", 415, 3;
    /// A malformed cloud file.
    MalformedCloud = "malformed_cloud", 422, 3;
    /// A malformed image file.
    MalformedImage = "malformed_image", 422, 3;
    /// The job queue is full.
    QueueFull = "queue_full", 429, 1;
    /// A bug, or a failure the log explains.
    Internal = "internal", 500, 1;
    /// The disk is full.
    InsufficientStorage = "insufficient_storage", 507, 1;
    /// The tenant stores `--quota-bytes` already (uploads and new jobs wait for deletes).
    OverQuota = "over_quota", 507, 1;
    /// The job's inputs do not suit it (e.g. an input vanished, an empty cloud).
    InvalidInput = "invalid_input", 0, 1;
    /// The job was canceled.
    Canceled = "canceled", 0, 1;
    /// The job ran over its wall-time limit.
    Timeout = "timeout", 0, 1;
    /// The service stopped while the job ran, too many times.
    Interrupted = "interrupted", 0, 1;
}

impl std::fmt::Display for Code {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A domain error's stable code.
pub trait ErrorCode {
    fn code(&self) -> Code;
}

impl ErrorCode for crate::io::FormatError {
    fn code(&self) -> Code {
        use crate::io::FormatError as E;
        match self {
            E::Unsupported(_) => Code::UnsupportedFormat,
            E::Malformed { .. } => Code::MalformedCloud,
            E::TooLarge(_) => Code::PayloadTooLarge,
            E::Io(_) => Code::Internal,
        }
    }
}

impl ErrorCode for crate::io::image::ImageError {
    fn code(&self) -> Code {
        use crate::io::image::ImageError as E;
        match self {
            E::Unsupported(_) => Code::UnsupportedFormat,
            E::Malformed(_) => Code::MalformedImage,
            E::TooLarge(_) => Code::PayloadTooLarge,
        }
    }
}

impl ErrorCode for crate::store::StoreError {
    fn code(&self) -> Code {
        use crate::store::StoreError as E;
        match self {
            E::NotFound { .. } => Code::NotFound,
            E::Conflict(_) => Code::Conflict,
            E::QueueFull { .. } | E::TenantQueueFull { .. } => Code::QueueFull,
            E::InsufficientStorage(_) => Code::InsufficientStorage,
            _ => Code::Internal,
        }
    }
}
