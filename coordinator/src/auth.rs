//! Who may call what: bearer tokens in three roles, checked by a tonic interceptor in front of
//! each service ([`Guard`]), and the server's TLS settings ([`ServerTls`]).
//!
//! Without it anyone who reaches the port can submit and cancel batches, register as a worker,
//! report results for any shard and publish the policy weights every worker then runs.
//!
//! - **client** tokens call `SearchService` (submit, watch, results, policies, rounds);
//! - **worker** tokens call `WorkService`: search workers and trainers, including
//!   `PublishPolicy` (a trainer publishes each round's child; a worker token already decides
//!   what every worker runs, through the results it reports, so publishing adds no power);
//! - **admin** tokens call both (`drfsearch publish`, which reads the registry on
//!   `SearchService` and publishes on `WorkService`, and operators).
//!
//! A call without a token, or with one that matches no configured token, gets
//! `Unauthenticated`; a valid token of a role that may not call the service gets
//! `PermissionDenied`. Tokens are kept as SHA-256 digests and a presented token is compared
//! with every configured one in constant time (`subtle`), so neither timing nor a memory dump
//! gives one away, and no log line or error ever contains one. Several tokens per role let an
//! operator rotate them: add the new one, move clients over, remove the old one. With no token
//! configured at all the guard lets everything through (`up`, `cycle`, tests on loopback).
//!
//! With TLS and a client CA, `WorkService` also needs a client certificate signed by that CA
//! (mutual TLS for workers); `SearchService` clients may present one but need not. The health
//! service stays open in every case (probes carry no token).

use std::path::Path;
use std::sync::Arc;

use sha2::{Digest, Sha256};
use subtle::{Choice, ConstantTimeEq};
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};
use tonic::{Request, Status};

pub use drfsearch_proto::client::{MIN_TOKEN_CHARS, check_token, tokens_in};

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    Client,
    Worker,
    Admin,
}

impl Role {
    pub const ALL: [Role; 3] = [Role::Client, Role::Worker, Role::Admin];

    pub fn as_str(&self) -> &'static str {
        match self {
            Role::Client => "client",
            Role::Worker => "worker",
            Role::Admin => "admin",
        }
    }
}

/// Why tokens or TLS settings could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    #[error("reading {what} {path}")]
    Read {
        what: &'static str,
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Token(#[from] drfsearch_proto::client::ClientError),
    #[error("the {role} token file {path} holds no token")]
    Empty { role: &'static str, path: String },
}

/// The configured tokens, as SHA-256 digests with their role. `Debug` shows counts only.
#[derive(Clone, Default)]
pub struct Tokens {
    entries: Vec<([u8; 32], Role)>,
}

impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = |r| self.entries.iter().filter(|(_, x)| *x == r).count();
        write!(
            f,
            "Tokens(client: {}, worker: {}, admin: {})",
            n(Role::Client),
            n(Role::Worker),
            n(Role::Admin)
        )
    }
}

fn digest(token: &[u8]) -> [u8; 32] {
    Sha256::digest(token).into()
}

impl Tokens {
    /// Adds one token of `role`; `from` names where it came from (for the error, which never
    /// contains the token).
    pub fn add(&mut self, role: Role, token: &str, from: &str) -> Result<(), AuthError> {
        check_token(token, from)?;
        self.entries.push((digest(token.as_bytes()), role));
        Ok(())
    }

    /// Adds every token of a file (one per line, blank lines and `#` comments skipped); a
    /// file without any is an error (a typo would otherwise lock everybody out).
    pub fn add_file(&mut self, role: Role, path: &Path) -> Result<(), AuthError> {
        let text = std::fs::read_to_string(path).map_err(|source| AuthError::Read {
            what: "the token file",
            path: path.to_path_buf(),
            source,
        })?;
        #[cfg(unix)]
        if let Ok(meta) = std::fs::metadata(path) {
            use std::os::unix::fs::PermissionsExt;
            let mode = meta.permissions().mode();
            if mode & 0o077 != 0 {
                tracing::warn!(path = %path.display(), mode = format!("{:o}", mode & 0o777),
                    "the token file is readable or writable by other users than its owner (chmod 600 it)");
            }
        }
        let from = format!("the {} token file {}", role.as_str(), path.display());
        let mut n = 0;
        for t in tokens_in(&text) {
            self.add(role, t, &from)?;
            n += 1;
        }
        if n == 0 {
            return Err(AuthError::Empty {
                role: role.as_str(),
                path: path.display().to_string(),
            });
        }
        Ok(())
    }

    /// Adds the tokens of an environment variable's value (separated by commas, spaces or
    /// newlines); `var` names it for the error.
    pub fn add_list(&mut self, role: Role, list: &str, var: &str) -> Result<(), AuthError> {
        for t in list
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|t| !t.is_empty())
        {
            self.add(role, t, var)?;
        }
        Ok(())
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The role of `presented`, comparing its digest with every configured one in constant
    /// time (all are compared, whichever matches).
    pub fn role_of(&self, presented: &[u8]) -> Option<Role> {
        let d = digest(presented);
        let mut found = [Choice::from(0); 3];
        for (t, role) in &self.entries {
            let i = Role::ALL.iter().position(|r| r == role).unwrap_or(0);
            found[i] |= t[..].ct_eq(&d[..]);
        }
        // Admin first: a token configured in several roles gets the widest.
        [Role::Admin, Role::Worker, Role::Client]
            .into_iter()
            .find(|r| bool::from(found[Role::ALL.iter().position(|x| x == r).unwrap_or(0)]))
    }
}

/// The server's certificate and key, and the CA whose client certificates workers must
/// present (mutual TLS), as PEM.
#[derive(Clone, PartialEq, Eq)]
pub struct ServerTls {
    pub cert_pem: Vec<u8>,
    pub key_pem: Vec<u8>,
    pub client_ca_pem: Option<Vec<u8>>,
}

impl std::fmt::Debug for ServerTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerTls")
            .field("cert_pem", &format_args!("<{} bytes>", self.cert_pem.len()))
            .field("key_pem", &"<redacted>")
            .field("client_ca", &self.client_ca_pem.is_some())
            .finish()
    }
}

impl ServerTls {
    /// Reads the certificate, its key and the optional client CA.
    pub fn from_files(
        cert: &Path,
        key: &Path,
        client_ca: Option<&Path>,
    ) -> Result<ServerTls, AuthError> {
        let read = |what, p: &Path| {
            std::fs::read(p).map_err(|source| AuthError::Read {
                what,
                path: p.to_path_buf(),
                source,
            })
        };
        Ok(ServerTls {
            cert_pem: read("the TLS certificate", cert)?,
            key_pem: read("the TLS key", key)?,
            client_ca_pem: client_ca.map(|p| read("the client CA", p)).transpose()?,
        })
    }

    /// tonic's (rustls) configuration. Client certificates are verified against the client
    /// CA when presented and optional at the TLS layer; [`Guard`] requires one on WorkService.
    pub fn config(&self) -> ServerTlsConfig {
        let mut c =
            ServerTlsConfig::new().identity(Identity::from_pem(&self.cert_pem, &self.key_pem));
        if let Some(ca) = &self.client_ca_pem {
            c = c
                .client_ca_root(Certificate::from_pem(ca))
                .client_auth_optional(true);
        }
        c
    }
}

/// Which service a [`Guard`] stands in front of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Service {
    /// `drfsearch.v1.SearchService`: client and admin tokens.
    Search,
    /// `drfsearch.v1.WorkService`: worker and admin tokens (and a client certificate under
    /// mutual TLS).
    Work,
}

impl Service {
    fn name(&self) -> &'static str {
        match self {
            Service::Search => "SearchService",
            Service::Work => "WorkService",
        }
    }

    fn allows(&self, role: Role) -> bool {
        matches!(
            (self, role),
            (_, Role::Admin) | (Service::Search, Role::Client) | (Service::Work, Role::Worker)
        )
    }
}

/// The interceptor in front of one service. Cheap to clone (the tokens are shared).
#[derive(Debug, Clone)]
pub struct Guard {
    service: Service,
    /// `None`: authentication is off (no token configured).
    tokens: Option<Arc<Tokens>>,
    /// Whether calls need a verified client certificate (mutual TLS, WorkService only).
    client_cert: bool,
}

impl Guard {
    /// The guard of `service`; `tokens` empty turns authentication off, `client_cert`
    /// requires a client certificate (verified by the TLS layer against the client CA).
    pub fn new(service: Service, tokens: &Tokens, client_cert: bool) -> Guard {
        Guard {
            service,
            tokens: (!tokens.is_empty()).then(|| Arc::new(tokens.clone())),
            client_cert,
        }
    }

    fn reject(
        &self,
        code: tonic::Code,
        why: &'static str,
        peer: Option<std::net::SocketAddr>,
    ) -> Status {
        metrics::counter!("drfsearch_auth_rejected_total",
            "service" => self.service.name(), "code" => format!("{code:?}"))
        .increment(1);
        // The token is never logged; the reason and the peer are.
        tracing::warn!(service = self.service.name(), code = ?code, peer = ?peer, "{why}");
        Status::new(code, why)
    }

    /// Checks one call's metadata and connection; returns the caller's role (`Admin` when
    /// authentication is off: anyone may do anything).
    pub fn check<T>(&self, req: &Request<T>) -> Result<Role, Status> {
        let peer = req.remote_addr();
        if self.client_cert && req.peer_certs().is_none_or(|c| c.is_empty()) {
            return Err(self.reject(
                tonic::Code::Unauthenticated,
                "WorkService needs a client certificate (mutual TLS)",
                peer,
            ));
        }
        let Some(tokens) = &self.tokens else {
            return Ok(Role::Admin);
        };
        let Some(header) = req.metadata().get("authorization") else {
            return Err(self.reject(
                tonic::Code::Unauthenticated,
                "missing bearer token (the `authorization: Bearer <token>` header)",
                peer,
            ));
        };
        let presented = header
            .as_bytes()
            .strip_prefix(b"Bearer ")
            .or_else(|| header.as_bytes().strip_prefix(b"bearer "));
        let Some(role) = presented.and_then(|t| tokens.role_of(t)) else {
            return Err(self.reject(tonic::Code::Unauthenticated, "invalid bearer token", peer));
        };
        if !self.service.allows(role) {
            return Err(self.reject(
                tonic::Code::PermissionDenied,
                match self.service {
                    Service::Search => {
                        "this token may not call SearchService (it needs a client or admin token)"
                    }
                    Service::Work => {
                        "this token may not call WorkService (it needs a worker or admin token)"
                    }
                },
                peer,
            ));
        }
        Ok(role)
    }
}

/// The caller's role, as the [`Guard`] found it, in every request's extensions: handlers that
/// allow more to an admin than to a worker read it ([`caller`]).
impl Interceptor for Guard {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        let role = self.check(&req)?;
        req.extensions_mut().insert(role);
        Ok(req)
    }
}

/// The role the [`Guard`] admitted `req` with; `Admin` for a request that never passed a guard
/// (in-process callers).
pub fn caller<T>(req: &Request<T>) -> Role {
    req.extensions()
        .get::<Role>()
        .copied()
        .unwrap_or(Role::Admin)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tokens() -> Tokens {
        let mut t = Tokens::default();
        t.add(Role::Client, "client-token-0123456789", "test")
            .expect("client");
        t.add(Role::Client, "client-token-rotated-99", "test")
            .expect("client 2");
        t.add(Role::Worker, "worker-token-0123456789", "test")
            .expect("worker");
        t.add(Role::Admin, "admin-token-01234567890", "test")
            .expect("admin");
        t
    }

    fn call(g: &Guard, header: Option<&str>) -> Result<(), tonic::Code> {
        let mut req = Request::new(());
        if let Some(h) = header {
            req.metadata_mut()
                .insert("authorization", h.parse().expect("header"));
        }
        g.check(&req).map(|_| ()).map_err(|s| s.code())
    }

    #[test]
    fn roles_decide_which_service_a_token_may_call() {
        let t = tokens();
        assert_eq!(t.role_of(b"client-token-rotated-99"), Some(Role::Client));
        assert_eq!(t.role_of(b"client-token-012345678"), None);
        let search = Guard::new(Service::Search, &t, false);
        let work = Guard::new(Service::Work, &t, false);
        use tonic::Code::{PermissionDenied, Unauthenticated};
        assert_eq!(call(&search, None), Err(Unauthenticated));
        assert_eq!(
            call(&search, Some("Bearer nope-nope-nope-nope")),
            Err(Unauthenticated)
        );
        assert_eq!(
            call(&search, Some("client-token-0123456789")),
            Err(Unauthenticated)
        );
        assert_eq!(
            call(&search, Some("Bearer client-token-0123456789")),
            Ok(())
        );
        assert_eq!(
            call(&search, Some("Bearer admin-token-01234567890")),
            Ok(())
        );
        assert_eq!(
            call(&search, Some("Bearer worker-token-0123456789")),
            Err(PermissionDenied)
        );
        assert_eq!(call(&work, Some("Bearer worker-token-0123456789")), Ok(()));
        assert_eq!(call(&work, Some("Bearer admin-token-01234567890")), Ok(()));
        assert_eq!(
            call(&work, Some("Bearer client-token-0123456789")),
            Err(PermissionDenied)
        );
        // No token configured: open.
        let open = Guard::new(Service::Work, &Tokens::default(), false);
        assert_eq!(call(&open, None), Ok(()));
        // Mutual TLS: no certificate on this (plaintext) request.
        let mtls = Guard::new(Service::Work, &Tokens::default(), true);
        assert_eq!(call(&mtls, None), Err(Unauthenticated));
    }

    #[test]
    fn tokens_are_never_printed() {
        let t = tokens();
        assert_eq!(format!("{t:?}"), "Tokens(client: 2, worker: 1, admin: 1)");
        let g = Guard::new(Service::Search, &t, false);
        assert!(!format!("{g:?}").contains("token-0123"));
        let mut e = Tokens::default();
        let err = e
            .add(Role::Worker, "short-secret", "the env")
            .expect_err("short");
        assert!(!err.to_string().contains("short-secret"), "{err}");
        let err = e
            .add_list(
                Role::Worker,
                "good-token-0123456789,bad secret",
                "DRFSEARCH_WORKER_TOKENS",
            )
            .expect_err("bad");
        assert!(err.to_string().contains("DRFSEARCH_WORKER_TOKENS"), "{err}");
    }
}
