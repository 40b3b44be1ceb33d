//! How every drfsearch client reaches the coordinator: the CLI's client commands, search
//! workers and trainers all connect through [`ClientSecurity::connect_lazy`], so a bearer token
//! and TLS mean the same thing for each of them.
//!
//! It lives with the wire contract because both the worker (which never links the coordinator)
//! and the CLI need it, and what it sends is part of the contract: an `authorization: Bearer
//! <token>` header on every call ([`Bearer`]) and, for `https://` URLs, TLS with rustls (the
//! coordinator's CA from a file, else the system's roots; a client certificate for mutual TLS).
//! A token is never printed: [`Token`]'s `Debug` shows its length only and the header value is
//! marked sensitive.

use std::path::{Path, PathBuf};

use tonic::metadata::AsciiMetadataValue;
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};

/// The environment variable a client's token can come from when no token file is named (the
/// token itself, not a path). Tokens never travel as command-line arguments: every user of
/// the machine can read those.
pub const TOKEN_ENV: &str = "DRFSEARCH_TOKEN";

/// Shortest token accepted: a guessable token is no authentication.
pub const MIN_TOKEN_CHARS: usize = 16;

/// Why a client's security settings could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("reading {what} {path}")]
    Read {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The token itself is never part of the message.
    #[error("bad token from {from}: {reason}")]
    BadToken { from: String, reason: &'static str },
    #[error("coordinator address `{url}`: {reason}")]
    Url { url: String, reason: String },
    #[error("a client certificate needs its key, and a key its certificate")]
    Identity,
    #[error("TLS settings for {url}")]
    Tls {
        url: String,
        #[source]
        source: tonic::transport::Error,
    },
}

/// A bearer token. `Debug` never shows it.
#[derive(Clone, PartialEq, Eq)]
pub struct Token(String);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Token(<{} characters>)", self.0.len())
    }
}

/// Checks a token's shape: at least [`MIN_TOKEN_CHARS`] visible ASCII characters, no spaces
/// (it travels in an HTTP header). `from` names where it came from, for the error.
pub fn check_token(token: &str, from: &str) -> Result<(), ClientError> {
    let bad = |reason| {
        Err(ClientError::BadToken {
            from: from.to_string(),
            reason,
        })
    };
    if token.len() < MIN_TOKEN_CHARS {
        return bad("shorter than 16 characters");
    }
    if token.len() > 4096 {
        return bad("longer than 4096 characters");
    }
    if !token.bytes().all(|b| b.is_ascii_graphic()) {
        return bad("only visible ASCII characters without spaces are allowed");
    }
    Ok(())
}

/// The tokens of a token file's text: one per line, blank lines and `#` comments skipped.
pub fn tokens_in(text: &str) -> impl Iterator<Item = &str> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
}

impl Token {
    /// A checked token; `from` names where it came from, for the error.
    pub fn new(token: &str, from: &str) -> Result<Token, ClientError> {
        check_token(token, from)?;
        Ok(Token(token.to_string()))
    }

    /// The first token of a token file (one per line, `#` comments).
    pub fn from_file(path: &Path) -> Result<Token, ClientError> {
        let text = std::fs::read_to_string(path).map_err(|source| ClientError::Read {
            what: "the token file",
            path: path.to_path_buf(),
            source,
        })?;
        let from = format!("the token file {}", path.display());
        match tokens_in(&text).next() {
            Some(t) => Token::new(t, &from),
            None => Err(ClientError::BadToken {
                from,
                reason: "the file holds no token",
            }),
        }
    }

    /// `token_file`'s token, else [`TOKEN_ENV`]'s when it is set and not empty, else none.
    pub fn from_file_or_env(token_file: Option<&Path>) -> Result<Option<Token>, ClientError> {
        if let Some(p) = token_file {
            return Token::from_file(p).map(Some);
        }
        match std::env::var(TOKEN_ENV) {
            Ok(t) if !t.trim().is_empty() => Token::new(t.trim(), TOKEN_ENV).map(Some),
            _ => Ok(None),
        }
    }

    /// The token itself (to put in a header; never log it).
    pub fn secret(&self) -> &str {
        &self.0
    }
}

/// TLS settings of a client, as PEM bytes read once at start-up.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ClientTls {
    /// The CA that signed the coordinator's certificate; `None`: the system's roots.
    pub ca_pem: Option<Vec<u8>>,
    /// A client certificate and its key (PEM), for a coordinator that asks workers for one
    /// (mutual TLS).
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
}

impl ClientTls {
    /// Reads the files named (any may be absent; a certificate needs its key).
    pub fn from_files(
        ca: Option<&Path>,
        cert: Option<&Path>,
        key: Option<&Path>,
    ) -> Result<ClientTls, ClientError> {
        let read = |what, p: &Path| {
            std::fs::read(p).map_err(|source| ClientError::Read {
                what,
                path: p.to_path_buf(),
                source,
            })
        };
        let identity = match (cert, key) {
            (Some(c), Some(k)) => Some((
                read("the client certificate", c)?,
                read("the client key", k)?,
            )),
            (None, None) => None,
            _ => return Err(ClientError::Identity),
        };
        Ok(ClientTls {
            ca_pem: ca.map(|p| read("the CA file", p)).transpose()?,
            identity,
        })
    }

    fn config(&self) -> ClientTlsConfig {
        let mut c = ClientTlsConfig::new();
        c = match &self.ca_pem {
            Some(ca) => c.ca_certificate(Certificate::from_pem(ca)),
            None => c.with_native_roots(),
        };
        if let Some((cert, key)) = &self.identity {
            c = c.identity(Identity::from_pem(cert, key));
        }
        c
    }
}

/// What a client presents to the coordinator: a bearer token and TLS settings, both optional
/// (`up` and `cycle` on loopback need neither).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ClientSecurity {
    pub token: Option<Token>,
    /// TLS settings for an `https://` URL (none given: the system's roots, no client
    /// certificate).
    pub tls: ClientTls,
}

impl ClientSecurity {
    /// The endpoint for `url`: TLS for `https://`, plaintext for `http://` (refused when a CA
    /// or a client certificate was given, which would otherwise be silently unused).
    pub fn endpoint(&self, url: &str) -> Result<Endpoint, ClientError> {
        let bad = |reason: String| ClientError::Url {
            url: url.to_string(),
            reason,
        };
        let endpoint =
            Endpoint::from_shared(url.to_string()).map_err(|e| bad(format!("not a URI: {e}")))?;
        if url.starts_with("https://") {
            return endpoint
                .tls_config(self.tls.config())
                .map_err(|source| ClientError::Tls {
                    url: url.to_string(),
                    source,
                });
        }
        if !url.starts_with("http://") {
            return Err(bad("must start with http:// or https://".into()));
        }
        if self.tls != ClientTls::default() {
            return Err(bad(
                "a CA file or client certificate was given for a plaintext http:// URL (use https://)"
                    .into(),
            ));
        }
        Ok(endpoint)
    }

    /// The header interceptor every client stub is wrapped in.
    pub fn bearer(&self) -> Bearer {
        Bearer::new(self.token.as_ref())
    }

    /// A channel to `url` that connects on first use (and again after a drop), carrying the
    /// token on every call.
    pub fn connect_lazy(&self, endpoint: Endpoint) -> Channel {
        InterceptedService::new(endpoint.connect_lazy(), self.bearer())
    }

    /// As [`ClientSecurity::connect_lazy`], connecting now (errors surface here).
    pub async fn connect(&self, endpoint: Endpoint) -> Result<Channel, tonic::transport::Error> {
        Ok(InterceptedService::new(
            endpoint.connect().await?,
            self.bearer(),
        ))
    }
}

/// Adds `authorization: Bearer <token>` to every request (nothing without a token).
#[derive(Clone, Default)]
pub struct Bearer(Option<AsciiMetadataValue>);

impl std::fmt::Debug for Bearer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "Bearer(<token>)"
        } else {
            "Bearer(none)"
        })
    }
}

impl Bearer {
    pub fn new(token: Option<&Token>) -> Bearer {
        Bearer(token.and_then(|t| {
            // A checked token is visible ASCII, always a valid header value.
            let mut v = AsciiMetadataValue::try_from(format!("Bearer {}", t.secret())).ok()?;
            v.set_sensitive(true);
            Some(v)
        }))
    }
}

impl Interceptor for Bearer {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// The channel every drfsearch client stub runs on: a tonic channel (plaintext or TLS) whose
/// requests carry the bearer token, if any.
pub type Channel = InterceptedService<tonic::transport::Channel, Bearer>;

/// A [`Channel`] without a token over an already built tonic channel (tests, loopback).
pub fn without_token(channel: tonic::transport::Channel) -> Channel {
    InterceptedService::new(channel, Bearer::default())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_checked_and_never_printed() {
        let t = Token::new("0123456789abcdef-secret", "test").expect("token");
        assert!(!format!("{t:?}").contains("secret"));
        assert!(!format!("{:?}", Bearer::new(Some(&t))).contains("secret"));
        for bad in ["tiny-x", "has a space in it, 16+", "tab\there-0123456789"] {
            let e = Token::new(bad, "the env").expect_err(bad);
            assert!(!e.to_string().contains(bad), "{e}");
        }
        let listed: Vec<_> =
            tokens_in("# rotated 2026-12\n\n  a-token-of-16-chars \nsecond\n").collect();
        assert_eq!(listed, ["a-token-of-16-chars", "second"]);
    }

    #[test]
    fn the_header_is_added_only_with_a_token() {
        let t = Token::new("0123456789abcdef", "test").expect("token");
        let req = Bearer::new(Some(&t))
            .call(tonic::Request::new(()))
            .expect("call");
        assert_eq!(
            req.metadata().get("authorization").map(|v| v.to_str().ok()),
            Some(Some("Bearer 0123456789abcdef"))
        );
        let req = Bearer::default()
            .call(tonic::Request::new(()))
            .expect("call");
        assert!(req.metadata().get("authorization").is_none());
    }

    #[test]
    fn a_ca_for_plaintext_is_refused() {
        let s = ClientSecurity {
            token: None,
            tls: ClientTls {
                ca_pem: Some(b"pem".to_vec()),
                identity: None,
            },
        };
        assert!(matches!(
            s.endpoint("http://127.0.0.1:1"),
            Err(ClientError::Url { .. })
        ));
        assert!(
            ClientSecurity::default()
                .endpoint("http://127.0.0.1:1")
                .is_ok()
        );
        assert!(ClientSecurity::default().endpoint("127.0.0.1:1").is_err());
    }
}
