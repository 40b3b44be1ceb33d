//! The coordinator's one error type and its one mapping to gRPC status codes.
//!
//! Every service method returns [`Error`]; `From<Error> for tonic::Status` is the only place
//! codes are chosen (as quickwit-proto does). Bad input becomes `InvalidArgument` with
//! field-level details (`google.rpc.BadRequest` through tonic-types); database and other
//! internal failures are logged with their cause and reach clients only as a bare `Internal`.
//!
//! A variant either states its cause in its message or returns it from `source()`, never both,
//! so a cause chain (anyhow's `{:#}`, [`Chain`]) says each thing once. `Database` and `Migrate`
//! return theirs (sqlx's errors keep details in their own sources); log them with [`Chain`].

use tonic::{Code, Status};
use tonic_types::{ErrorDetails, StatusExt};

/// One bad field of a request (shared with the wire conversions, which report them).
pub use drfsearch_proto::convert::FieldViolation;
use drfsearch_proto::convert::Violations;

/// An error followed by each of its sources, `: `-separated (what anyhow's `{:#}` prints),
/// for log fields: `error!(cause = %Chain(&e), ...)`.
#[derive(Debug, Clone, Copy)]
pub struct Chain<'a>(pub &'a (dyn std::error::Error + 'static));

impl std::fmt::Display for Chain<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)?;
        let mut next = self.0.source();
        while let Some(e) = next {
            write!(f, ": {e}")?;
            next = e.source();
        }
        Ok(())
    }
}

/// Everything that can go wrong in the coordinator.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("invalid request: {0}")]
    InvalidArgument(Violations),
    #[error("{kind} `{id}` not found")]
    NotFound { kind: &'static str, id: String },
    /// A retrained child was asked for by a version that rounds only retrained: the message
    /// names its children, the versions the caller most likely meant.
    #[error(
        "policy version `{version}` was published by no training round: it is the parent of \
         {children} (ask for a child's table)"
    )]
    NotAChild { version: String, children: String },
    #[error("{kind} `{id}` already exists: {reason}")]
    AlreadyExists {
        kind: &'static str,
        id: String,
        reason: String,
    },
    #[error("{0}")]
    FailedPrecondition(String),
    /// The caller may not do this (for example a search worker polling training rounds).
    #[error("{0}")]
    PermissionDenied(String),
    /// The caller's credentials do not prove who it says it is (a worker id without its
    /// registration's secret).
    #[error("{0}")]
    Unauthenticated(String),
    #[error("database error while {operation}")]
    Database {
        operation: &'static str,
        #[source]
        source: sqlx::Error,
    },
    #[error("database migration failed")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A stored value that does not decode (a database edited by hand or by another
    /// program): names the table and column, and the row when it is known.
    #[error("stored {table}.{column}{} is unreadable: {reason}", of_row(.row))]
    Corrupt {
        table: &'static str,
        column: &'static str,
        row: Option<String>,
        reason: String,
    },
    /// The caller went away before the work finished (its result would reach nobody).
    #[error("the request was cancelled")]
    Cancelled,
    /// A limit of this coordinator's (a quota, a rate) or of its disk was reached.
    #[error("{0}")]
    ResourceExhausted(String),
    #[error("internal error: {0}")]
    Internal(String),
}

/// The coordinator's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

fn of_row(row: &Option<String>) -> String {
    row.as_ref()
        .map(|r| format!(" of `{r}`"))
        .unwrap_or_default()
}

/// Most bytes of a status message a client is sent: a message naming thousands of fields (or
/// quoting a long value) would otherwise travel in one HTTP/2 trailer, which clients refuse
/// past 16 KiB and which the server must build in memory first.
pub const MAX_STATUS_MESSAGE_BYTES: usize = 2048;

/// Most bytes of `google.rpc.BadRequest` field violations in a status's details (before
/// base64; the details also repeat the message): violations past it are only counted in the
/// message. With the message, the trailer stays well inside the 16 KiB clients accept.
pub const MAX_STATUS_DETAILS_BYTES: usize = 6144;

/// Most bytes of one violation's field path or description in the details.
const MAX_DETAIL_FIELD_BYTES: usize = 256;

/// `s` cut to at most `max` bytes on a character boundary, with `...` when cut.
pub fn truncated(s: &str, max: usize) -> std::borrow::Cow<'_, str> {
    if s.len() <= max {
        return s.into();
    }
    let mut end = max.saturating_sub(3);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}...", &s[..end]).into()
}

/// Every bad field of a request: `InvalidArgument`.
impl From<Violations> for Error {
    fn from(v: Violations) -> Self {
        Error::InvalidArgument(v)
    }
}

impl Error {
    /// A single-field `InvalidArgument`.
    pub fn invalid(field: impl Into<String>, description: impl Into<String>) -> Self {
        Error::InvalidArgument(Violations::one(field, description))
    }

    /// Wraps a sqlx error with what the store was doing.
    pub fn db(operation: &'static str) -> impl FnOnce(sqlx::Error) -> Error {
        move |source| Error::Database { operation, source }
    }

    /// The gRPC code this error maps to.
    pub fn code(&self) -> Code {
        match self {
            Error::InvalidArgument(_) => Code::InvalidArgument,
            Error::NotFound { .. } | Error::NotAChild { .. } => Code::NotFound,
            Error::AlreadyExists { .. } => Code::AlreadyExists,
            Error::FailedPrecondition(_) => Code::FailedPrecondition,
            Error::PermissionDenied(_) => Code::PermissionDenied,
            Error::Unauthenticated(_) => Code::Unauthenticated,
            Error::Cancelled => Code::Cancelled,
            Error::ResourceExhausted(_) => Code::ResourceExhausted,
            Error::Database { source, .. } if is_busy(source) => Code::Unavailable,
            Error::Database { source, .. } if is_full(source) => Code::ResourceExhausted,
            Error::Database { .. }
            | Error::Migrate(_)
            | Error::Corrupt { .. }
            | Error::Internal(_) => Code::Internal,
        }
    }
}

/// SQLite's "database is locked/busy" after busy_timeout: a retryable overload, not a bug.
fn is_busy(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(d) => matches!(d.code().as_deref(), Some("5" | "6")),
        sqlx::Error::PoolTimedOut => true,
        _ => false,
    }
}

/// SQLite's "database or disk is full" (SQLITE_FULL, 13): an operator's problem the client can
/// only wait out, not a bug.
fn is_full(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(d) => d.code().as_deref() == Some("13"),
        sqlx::Error::Io(io) => io.raw_os_error() == Some(28),
        _ => false,
    }
}

impl From<Error> for Status {
    fn from(e: Error) -> Status {
        match e.code() {
            Code::InvalidArgument => {
                let Error::InvalidArgument(violations) = &e else {
                    return Status::invalid_argument(e.to_string());
                };
                let mut details = ErrorDetails::new();
                let mut budget = MAX_STATUS_DETAILS_BYTES;
                for v in &violations.0 {
                    let field = truncated(&v.field, MAX_DETAIL_FIELD_BYTES);
                    let description = truncated(&v.description, MAX_DETAIL_FIELD_BYTES);
                    let cost = field.len() + description.len() + 8;
                    if cost > budget {
                        break;
                    }
                    budget -= cost;
                    details.add_bad_request_violation(field, description);
                }
                Status::with_error_details(
                    Code::InvalidArgument,
                    truncated(&e.to_string(), MAX_STATUS_MESSAGE_BYTES),
                    details,
                )
            }
            Code::Internal | Code::Unavailable => {
                tracing::error!(cause = %Chain(&e), "request failed");
                let msg = if e.code() == Code::Unavailable {
                    "the coordinator is overloaded, retry later"
                } else {
                    "internal error"
                };
                Status::new(e.code(), msg)
            }
            Code::ResourceExhausted if matches!(e, Error::Database { .. }) => {
                tracing::error!(cause = %Chain(&e), "request failed: the database's disk is full");
                Status::new(
                    Code::ResourceExhausted,
                    "the coordinator's disk is full; retry once an operator has made room",
                )
            }
            code => Status::new(code, truncated(&e.to_string(), MAX_STATUS_MESSAGE_BYTES)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_argument_carries_field_violations() {
        let mut v = Violations::default();
        v.push("settings.agents", "13 is above the limit of 12");
        v.push("scenes", "at least one scene is required");
        let e = Error::InvalidArgument(v);
        let s = Status::from(e);
        assert_eq!(s.code(), Code::InvalidArgument);
        let br = s.get_details_bad_request().expect("bad request details");
        let fields: Vec<_> = br
            .field_violations
            .iter()
            .map(|f| f.field.as_str())
            .collect();
        assert_eq!(fields, ["settings.agents", "scenes"]);
    }

    /// Thousands of violations, or one enormous description, still make a status of a few
    /// kilobytes.
    #[test]
    fn statuses_are_bounded_whatever_the_error() {
        let mut v = Violations::default();
        for i in 0..100_000 {
            v.push(
                format!("scenes[0].inline.frames[0].agents[{i}].length"),
                "x".repeat(10_000),
            );
        }
        let s = Status::from(Error::InvalidArgument(v));
        assert!(
            s.message().len() <= MAX_STATUS_MESSAGE_BYTES,
            "{}",
            s.message().len()
        );
        assert!(
            s.details().len() <= MAX_STATUS_DETAILS_BYTES + MAX_STATUS_MESSAGE_BYTES + 128,
            "{}",
            s.details().len()
        );
        assert!(
            !s.get_details_bad_request()
                .expect("details")
                .field_violations
                .is_empty()
        );
        let s = Status::from(Error::FailedPrecondition("é".repeat(100_000)));
        assert!(s.message().len() <= MAX_STATUS_MESSAGE_BYTES);
    }

    /// The database's own message appears once in the logged chain, not in the error's.
    #[test]
    fn database_errors_state_their_cause_once() {
        let e = Error::Database {
            operation: "leasing shards",
            source: sqlx::Error::Protocol("disk I/O error".into()),
        };
        assert_eq!(e.to_string(), "database error while leasing shards");
        let chain = Chain(&e).to_string();
        assert_eq!(chain.matches("disk I/O error").count(), 1, "{chain}");
        assert!(
            chain.starts_with("database error while leasing shards: "),
            "{chain}"
        );
    }

    #[test]
    fn database_errors_do_not_leak() {
        let e = Error::Database {
            operation: "leasing shards",
            source: sqlx::Error::Protocol("secret table name shards_xyz".into()),
        };
        let s = Status::from(e);
        assert_eq!(s.code(), Code::Internal);
        assert!(!s.message().contains("shards_xyz"), "{}", s.message());
        let s = Status::from(Error::NotFound {
            kind: "batch",
            id: "b1".into(),
        });
        assert_eq!(
            (s.code(), s.message()),
            (Code::NotFound, "batch `b1` not found")
        );
        assert_eq!(
            Status::from(Error::FailedPrecondition("protocol 2".into())).code(),
            Code::FailedPrecondition
        );
    }
}
