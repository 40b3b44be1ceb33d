//! A gRPC health probe: one `grpc.health.v1.Health/Check` call, the standard protocol every
//! drfsearch server answers (the coordinator registers the whole server and each of its
//! services). `drfsearch health`, container health checks and scripts use it instead of an
//! external tool; Kubernetes' native gRPC probes speak the same protocol.
//!
//! Every failure is one [`HealthError`] whose message is one line naming the address, so a
//! caller can print it as it is (a health check's output often ends up in a single log field).

use std::time::Duration;

use tonic::transport::Endpoint;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

pub use tonic_health::pb::health_check_response::ServingStatus;

/// Why a server is not healthy, or could not be asked.
#[derive(Debug, thiserror::Error)]
pub enum HealthError {
    /// The address does not parse as a URI.
    #[error("`{addr}` is not a gRPC address: {reason}")]
    BadAddress { addr: String, reason: String },
    /// Nothing answered: connection refused, unknown host, connect timeout.
    #[error("{addr}: unreachable: {cause}")]
    Unreachable { addr: String, cause: String },
    /// The server answered the call with an error (no health service, unknown service name,
    /// deadline exceeded).
    #[error("{addr}: health check failed: {code:?}: {message}")]
    Rpc {
        addr: String,
        code: tonic::Code,
        message: String,
    },
    /// The server answered with a status other than SERVING.
    #[error("{addr}: {what} is {}", .status.as_str_name())]
    NotServing {
        addr: String,
        /// `the server` or `service NAME`.
        what: String,
        status: ServingStatus,
    },
}

/// `addr` as a URI: `HOST:PORT` gets `http://` (the form grpcurl and Kubernetes use).
pub fn endpoint_url(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    }
}

/// Asks the server at `addr` whether `service` (empty: the server as a whole) is SERVING,
/// waiting at most `timeout` to connect and again at most `timeout` for the answer.
pub async fn check(addr: &str, service: &str, timeout: Duration) -> Result<(), HealthError> {
    let url = endpoint_url(addr);
    let endpoint = Endpoint::from_shared(url.clone())
        .map_err(|e| HealthError::BadAddress {
            addr: addr.to_string(),
            reason: one_line(&e),
        })?
        .connect_timeout(timeout)
        .timeout(timeout);
    let channel = endpoint
        .connect()
        .await
        .map_err(|e| HealthError::Unreachable {
            addr: url.clone(),
            cause: one_line(&e),
        })?;
    let reply = HealthClient::new(channel)
        .check(HealthCheckRequest {
            service: service.to_string(),
        })
        .await
        .map_err(|s| HealthError::Rpc {
            addr: url.clone(),
            code: s.code(),
            message: s.message().replace('\n', " "),
        })?
        .into_inner();
    match ServingStatus::try_from(reply.status) {
        Ok(ServingStatus::Serving) => Ok(()),
        other => Err(HealthError::NotServing {
            addr: url,
            what: if service.is_empty() {
                "the server".to_string()
            } else {
                format!("service {service}")
            },
            status: other.unwrap_or(ServingStatus::Unknown),
        }),
    }
}

/// `e` and its causes on one line, each message once (transport errors repeat their sources'
/// text, and some of those span lines).
fn one_line(e: &(dyn std::error::Error + 'static)) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut next = Some(e);
    while let Some(err) = next {
        let msg = err.to_string().replace('\n', " ");
        if !msg.is_empty() && !parts.iter().any(|p| p.contains(&msg)) {
            parts.push(msg);
        }
        next = err.source();
    }
    parts.join(": ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_and_port_get_a_scheme() {
        assert_eq!(endpoint_url("127.0.0.1:50051"), "http://127.0.0.1:50051");
        assert_eq!(
            endpoint_url("http://coordinator:50051"),
            "http://coordinator:50051"
        );
    }

    #[test]
    fn messages_are_one_line() {
        let e = HealthError::NotServing {
            addr: "http://a:1".into(),
            what: "service drfsearch.v1.SearchService".into(),
            status: ServingStatus::NotServing,
        };
        assert_eq!(
            e.to_string(),
            "http://a:1: service drfsearch.v1.SearchService is NOT_SERVING"
        );
        let io = std::io::Error::other("refused\nreally");
        assert_eq!(one_line(&io), "refused really");
    }
}
