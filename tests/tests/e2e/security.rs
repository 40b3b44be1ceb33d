//! Authentication and TLS over real gRPC on loopback: bearer tokens by role (no token, a
//! wrong token, a client token on WorkService and a worker token on SearchService are each
//! refused with the right code; the right tokens work, over TLS), mutual TLS refusing a worker
//! without a client certificate, health open to probes, and a real search worker completing a
//! batch through token, TLS and client certificate. Certificates are made here with rcgen:
//! nothing secret is committed.

use std::time::{Duration, Instant};

use drfsearch_coordinator::ServeOptions;
use drfsearch_coordinator::auth::{Role, ServerTls, Tokens};
use drfsearch_proto::client::{Channel, ClientSecurity, ClientTls, Token};
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use drfsearch_worker::service::{PolicyPackage, WorkerConfig};
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose,
};
use tonic::Code;

use super::coordinator_grpc::support::*;

const CLIENT: &str = "client-token-5d8c1f0a93b2";
const CLIENT_ROTATED: &str = "client-token-next-7e41aa90";
const WORKER: &str = "worker-token-0b6e2d7c44f1";
const ADMIN: &str = "admin-token-93c2e5a18b07";
const WRONG: &str = "not-a-configured-token-1234";

/// A certificate and its key, PEM.
struct Pem {
    cert: String,
    key: String,
}

/// A test CA that signs server and client certificates.
struct Ca {
    issuer: CertifiedIssuer<'static, KeyPair>,
}

impl Ca {
    fn new(name: &str) -> Ca {
        let mut p = CertificateParams::new(Vec::<String>::new()).expect("CA params");
        p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        p.distinguished_name.push(DnType::CommonName, name);
        p.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        let key = KeyPair::generate().expect("CA key");
        Ca {
            issuer: CertifiedIssuer::self_signed(p, key).expect("CA certificate"),
        }
    }

    fn pem(&self) -> String {
        self.issuer.pem()
    }

    fn sign(&self, names: &[&str], usage: ExtendedKeyUsagePurpose) -> Pem {
        let mut p = CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>())
            .expect("params");
        p.distinguished_name.push(
            DnType::CommonName,
            names.first().copied().unwrap_or("client"),
        );
        p.extended_key_usages = vec![usage];
        let key = KeyPair::generate().expect("key");
        let cert = p.signed_by(&key, &*self.issuer).expect("sign");
        Pem {
            cert: cert.pem(),
            key: key.serialize_pem(),
        }
    }
}

fn tokens() -> Tokens {
    let mut t = Tokens::default();
    t.add(Role::Client, CLIENT, "test").expect("client");
    t.add(Role::Client, CLIENT_ROTATED, "test")
        .expect("client 2");
    t.add(Role::Worker, WORKER, "test").expect("worker");
    t.add(Role::Admin, ADMIN, "test").expect("admin");
    t
}

fn server_tls(ca: &Ca, client_ca: Option<&Ca>) -> ServerTls {
    let server = ca.sign(
        &["127.0.0.1", "localhost"],
        ExtendedKeyUsagePurpose::ServerAuth,
    );
    ServerTls {
        cert_pem: server.cert.into_bytes(),
        key_pem: server.key.into_bytes(),
        client_ca_pem: client_ca.map(|c| c.pem().into_bytes()),
    }
}

fn security(token: Option<&str>, ca: &Ca, identity: Option<&Pem>) -> ClientSecurity {
    ClientSecurity {
        token: token.map(|t| Token::new(t, "test").expect("token")),
        tls: ClientTls {
            ca_pem: Some(ca.pem().into_bytes()),
            identity: identity.map(|p| (p.cert.clone().into_bytes(), p.key.clone().into_bytes())),
        },
    }
}

async fn channel(
    s: &Server,
    security: &ClientSecurity,
) -> Result<Channel, tonic::transport::Error> {
    let endpoint = security
        .endpoint(&format!("https://{}", s.addr))
        .expect("endpoint")
        .connect_timeout(Duration::from_secs(5));
    security.connect(endpoint).await
}

async fn clients(
    s: &Server,
    security: &ClientSecurity,
) -> (SearchServiceClient<Channel>, WorkServiceClient<Channel>) {
    let ch = channel(s, security).await.expect("connect over TLS");
    (
        SearchServiceClient::new(ch.clone()),
        WorkServiceClient::new(ch),
    )
}

fn register_request() -> pb::RegisterWorkerRequest {
    pb::RegisterWorkerRequest {
        protocol_version: drfsearch_proto::PROTOCOL_VERSION,
        role: pb::WorkerRole::Search as i32,
        capacity: 1,
        name: "secure".into(),
    }
}

/// A coordinator wanting tokens, TLS (server certificate from the first CA) and, on
/// WorkService, a client certificate from the second (the workers' CA).
async fn start_mutual_tls(dir: &std::path::Path) -> (Server, Ca, Ca) {
    let ca = Ca::new("drfsearch test CA");
    let workers_ca = Ca::new("drfsearch workers CA");
    let s = start_server(
        &dir.join("r.db"),
        test_config(),
        None,
        ServeOptions {
            tokens: tokens(),
            tls: Some(server_tls(&ca, Some(&workers_ca))),
            reflection: true,
            ..Default::default()
        },
    )
    .await;
    (s, ca, workers_ca)
}

async fn batches(s: &Server) -> i64 {
    sqlx::query_scalar("SELECT COUNT(*) FROM batches")
        .fetch_one(s.coordinator.store.pool())
        .await
        .expect("count")
}

#[tokio::test]
async fn tokens_decide_who_may_call_what_over_tls() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ca = Ca::new("drfsearch test CA");
    let s = start_server(
        &dir.path().join("r.db"),
        test_config(),
        None,
        ServeOptions {
            tokens: tokens(),
            tls: Some(server_tls(&ca, None)),
            reflection: false,
            ..Default::default()
        },
    )
    .await;

    // No token, a wrong token: Unauthenticated on both services; nothing is written.
    for token in [None, Some(WRONG)] {
        let (mut search, mut work) = clients(&s, &security(token, &ca, None)).await;
        let e = search
            .submit_batch(request(1, 1, "refused"))
            .await
            .expect_err("no valid token");
        assert_eq!(e.code(), Code::Unauthenticated, "{token:?}: {e:?}");
        assert!(!e.message().contains(WRONG), "{}", e.message());
        let e = work
            .register_worker(register_request())
            .await
            .expect_err("no valid token");
        assert_eq!(e.code(), Code::Unauthenticated, "{token:?}: {e:?}");
    }
    // The wrong role: PermissionDenied.
    let (mut search_as_worker, _) = clients(&s, &security(Some(WORKER), &ca, None)).await;
    let e = search_as_worker
        .submit_batch(request(1, 1, "refused"))
        .await
        .expect_err("a worker token on SearchService");
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    let e = search_as_worker
        .list_policies(pb::ListPoliciesRequest::default())
        .await
        .expect_err("a worker token on SearchService");
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    let (_, mut work_as_client) = clients(&s, &security(Some(CLIENT), &ca, None)).await;
    let e = work_as_client
        .register_worker(register_request())
        .await
        .expect_err("a client token on WorkService");
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    assert_eq!(batches(&s).await, 0, "a refused submit writes nothing");

    // The right tokens, over TLS: a client submits, a worker leases and completes.
    let (mut search, _) = clients(&s, &security(Some(CLIENT), &ca, None)).await;
    let b = search
        .submit_batch(request(1, 1, "accepted"))
        .await
        .expect("a client token submits")
        .into_inner();
    let (mut rotated, _) = clients(&s, &security(Some(CLIENT_ROTATED), &ca, None)).await;
    rotated
        .get_batch(pb::GetBatchRequest {
            batch_id: b.batch_id.clone(),
        })
        .await
        .expect("the rotated client token works too");
    let (_, mut work) = clients(&s, &security(Some(WORKER), &ca, None)).await;
    let w = Worker::of(
        work.register_worker(register_request())
            .await
            .expect("a worker token registers")
            .into_inner(),
    );
    let leases = poll(&mut work, &w, 1).await;
    assert_eq!(leases.len(), 1);
    let r = complete(&mut work, &w, &leases[0]).await;
    assert!(!r.discarded && !r.stale, "{r:?}");
    // An admin token calls both services.
    let (mut admin_search, mut admin_work) = clients(&s, &security(Some(ADMIN), &ca, None)).await;
    let got = admin_search
        .get_batch(pb::GetBatchRequest {
            batch_id: b.batch_id.clone(),
        })
        .await
        .expect("admin on SearchService")
        .into_inner();
    assert_eq!(
        got.batch.map(|b| b.status),
        Some(pb::BatchStatus::Succeeded as i32)
    );
    admin_work
        .register_worker(register_request())
        .await
        .expect("admin on WorkService");

    // Health stays open: a probe carries no token.
    let ch = channel(&s, &security(None, &ca, None))
        .await
        .expect("connect");
    let status = tonic_health::pb::health_client::HealthClient::new(ch)
        .check(tonic_health::pb::HealthCheckRequest {
            service: "drfsearch.v1.SearchService".into(),
        })
        .await
        .expect("health without a token")
        .into_inner();
    assert_eq!(
        status.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    // Reflection is off in this server.
    let ch = channel(&s, &security(None, &ca, None))
        .await
        .expect("connect");
    let mut grpc = tonic::client::Grpc::new(ch);
    grpc.ready().await.expect("ready");
    let e = grpc
        .unary::<pb::ListPoliciesRequest, pb::ListPoliciesResponse, _>(
            tonic::Request::new(pb::ListPoliciesRequest::default()),
            tonic::codegen::http::uri::PathAndQuery::from_static(
                "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
            ),
            tonic_prost::ProstCodec::default(),
        )
        .await
        .expect_err("reflection is off");
    assert_eq!(e.code(), Code::Unimplemented, "{e:?}");

    // A client that does not trust the server's CA, or speaks plaintext, gets nowhere.
    let stranger = Ca::new("another CA");
    assert!(
        channel(&s, &security(Some(CLIENT), &stranger, None))
            .await
            .is_err(),
        "the server's certificate is not signed by this CA"
    );
    let plain = tonic::transport::Endpoint::from_shared(format!("http://{}", s.addr))
        .expect("uri")
        .connect()
        .await;
    if let Ok(ch) = plain {
        let e = SearchServiceClient::new(drfsearch_proto::client::without_token(ch))
            .list_policies(pb::ListPoliciesRequest::default())
            .await
            .expect_err("plaintext to a TLS port");
        assert_ne!(e.code(), Code::Ok);
    }
    s.stop().await;
}

#[tokio::test]
async fn mutual_tls_refuses_a_worker_without_a_client_certificate() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (s, ca, workers_ca) = start_mutual_tls(dir.path()).await;
    // A worker token but no client certificate: refused.
    let (_, mut work) = clients(&s, &security(Some(WORKER), &ca, None)).await;
    let e = work
        .register_worker(register_request())
        .await
        .expect_err("no client certificate");
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    assert!(
        e.message().contains("client certificate"),
        "{}",
        e.message()
    );
    // A certificate from another CA fails the handshake (or the first call).
    let foreign = ca.sign(&["intruder"], ExtendedKeyUsagePurpose::ClientAuth);
    match channel(&s, &security(Some(WORKER), &ca, Some(&foreign))).await {
        Err(_) => {}
        Ok(ch) => {
            let e = WorkServiceClient::new(ch)
                .register_worker(register_request())
                .await
                .expect_err("a client certificate from the wrong CA");
            assert_ne!(e.code(), Code::Ok);
        }
    }
    // With a certificate of the workers' CA: accepted.
    let good = workers_ca.sign(&["worker-1"], ExtendedKeyUsagePurpose::ClientAuth);
    let (_, mut work) = clients(&s, &security(Some(WORKER), &ca, Some(&good))).await;
    work.register_worker(register_request())
        .await
        .expect("a worker with its certificate");
    // Clients need no certificate on SearchService.
    let (mut search, _) = clients(&s, &security(Some(CLIENT), &ca, None)).await;
    search
        .list_policies(pb::ListPoliciesRequest::default())
        .await
        .expect("a client without a certificate");
    s.stop().await;
}

/// A real search worker (the library `drfsearch worker` runs) reaches a coordinator that wants
/// a worker token, TLS and a client certificate, and completes a batch.
#[tokio::test]
async fn a_real_worker_searches_through_token_tls_and_client_certificate() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (s, ca, workers_ca) = start_mutual_tls(dir.path()).await;
    let pkg = PolicyPackage::scripted("replay");
    s.coordinator
        .store
        .register_policy(
            &drfsearch_coordinator::PolicyVersion::parse("replay").expect("version"),
            &pkg.manifest_json,
            &pkg.weights,
            &pkg.sha256(),
            None,
            s.coordinator.now(),
        )
        .await
        .expect("register replay");
    let (mut search, _) = clients(&s, &security(Some(CLIENT), &ca, None)).await;
    let mut req = request(2, 2, "real-worker");
    req.policy_version = "replay".into();
    let b = search.submit_batch(req).await.expect("submit").into_inner();
    let cert = workers_ca.sign(&["worker-1"], ExtendedKeyUsagePurpose::ClientAuth);
    let cfg = WorkerConfig {
        coordinator: format!("https://{}", s.addr),
        name: "secure-worker".into(),
        poll_interval: Duration::from_millis(200),
        max_poll_wait: Duration::from_millis(50),
        policy_cache_dir: dir.path().join("cache"),
        rpc_timeout: Duration::from_secs(5),
        security: security(Some(WORKER), &ca, Some(&cert)),
        ..WorkerConfig::default()
    };
    let stop = tokio_util::sync::CancellationToken::new();
    let worker = tokio::spawn(drfsearch_worker::service::run(cfg, stop.clone()));
    let t0 = Instant::now();
    loop {
        let got = search
            .get_batch(pb::GetBatchRequest {
                batch_id: b.batch_id.clone(),
            })
            .await
            .expect("get")
            .into_inner();
        let status = got.batch.map(|b| b.status);
        if status == Some(pb::BatchStatus::Succeeded as i32) {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the batch did not finish: {status:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    stop.cancel();
    worker.await.expect("worker task").expect("worker run");
    s.stop().await;
}
