//! The per-client quota on unfinished combinations, over real gRPC on loopback with bearer
//! tokens and a real SQLite file: a client over it is refused with `ResourceExhausted` naming
//! the limit, what it holds and the flag; another client's quota is its own; a repeated
//! idempotency key still answers; a cancelled batch and a finished one free their share.

use drfsearch_coordinator::ServeOptions;
use drfsearch_coordinator::auth::{Role, Tokens};
use drfsearch_coordinator::{ClientKey, Config};
use drfsearch_proto::client::{ClientSecurity, Token};
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use tonic::Code;

use super::coordinator_grpc::support::*;

const ALICE: &str = "client-token-alice-40c7e19b";
const BOB: &str = "client-token-bob-8d21f3a6c0";
const WORKER: &str = "worker-token-quota-5b9e07d2";

async fn channel(s: &Server, token: &str) -> drfsearch_proto::client::Channel {
    let security = ClientSecurity {
        token: Some(Token::new(token, "test").expect("token")),
        ..Default::default()
    };
    let endpoint = security
        .endpoint(&format!("http://{}", s.addr))
        .expect("endpoint");
    security.connect(endpoint).await.expect("connect")
}

async fn search(s: &Server, token: &str) -> SearchServiceClient<drfsearch_proto::client::Channel> {
    SearchServiceClient::new(channel(s, token).await)
}

/// Every lease of every pending shard completed with fake results.
async fn finish_all(s: &Server) {
    let mut work = WorkServiceClient::new(channel(s, WORKER).await);
    let worker = Worker::of(
        work.register_worker(pb::RegisterWorkerRequest {
            protocol_version: drfsearch_proto::PROTOCOL_VERSION,
            role: pb::WorkerRole::Search as i32,
            capacity: 4,
            name: "quota".into(),
        })
        .await
        .expect("register")
        .into_inner(),
    );
    loop {
        let leases = poll(&mut work, &worker, 4).await;
        if leases.is_empty() {
            break;
        }
        for l in &leases {
            complete(&mut work, &worker, l).await;
        }
    }
}

async fn status(
    search: &mut SearchServiceClient<drfsearch_proto::client::Channel>,
    id: &str,
) -> i32 {
    search
        .get_batch(pb::GetBatchRequest {
            batch_id: id.into(),
        })
        .await
        .expect("get batch")
        .into_inner()
        .batch
        .expect("summary")
        .status
}

#[tokio::test]
async fn a_clients_unfinished_combinations_are_capped_until_its_batches_end() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut tokens = Tokens::default();
    tokens.add(Role::Client, ALICE, "test").expect("alice");
    tokens.add(Role::Client, BOB, "test").expect("bob");
    tokens.add(Role::Worker, WORKER, "test").expect("worker");
    let cfg = Config {
        max_client_pending_combinations: 16,
        ..test_config()
    };
    let s = start_server(
        &dir.path().join("r.db"),
        cfg,
        None,
        ServeOptions {
            tokens,
            ..Default::default()
        },
    )
    .await;
    let mut alice = search(&s, ALICE).await;
    let mut bob = search(&s, BOB).await;
    // Two batches of 2 scenes x 2^2: 16 combinations, the whole quota.
    let first = alice
        .submit_batch(request(2, 2, "alice-1"))
        .await
        .expect("first 8")
        .into_inner();
    let second = alice
        .submit_batch(request(2, 2, ""))
        .await
        .expect("second 8")
        .into_inner();
    let e = alice
        .submit_batch(request(1, 2, ""))
        .await
        .expect_err("4 more is over the quota");
    assert_eq!(e.code(), Code::ResourceExhausted, "{}", e.message());
    for part in [
        "this batch's 4 combinations",
        "16 combinations now",
        "the limit of 16 per client",
        "--max-client-pending-combinations",
        "DRFSEARCH_MAX_CLIENT_PENDING_COMBINATIONS",
    ] {
        assert!(
            e.message().contains(part),
            "{part:?} not in {}",
            e.message()
        );
    }
    let batches = |s: &Server| {
        let pool = s.coordinator.store.pool().clone();
        async move {
            sqlx::query_scalar::<_, i64>("SELECT COUNT(*) FROM batches")
                .fetch_one(&pool)
                .await
                .expect("count")
        }
    };
    assert_eq!(batches(&s).await, 2, "the refused batch wrote nothing");
    // A retry of a stored batch still answers with it.
    let again = alice
        .submit_batch(request(2, 2, "alice-1"))
        .await
        .expect("a retry at the quota")
        .into_inner();
    assert!(again.deduplicated);
    assert_eq!(again.batch_id, first.batch_id);
    // Another client's quota is its own.
    bob.submit_batch(request(4, 2, "")).await.expect("bob's 16");
    // A cancelled batch frees its share at once.
    alice
        .cancel_batch(pb::CancelBatchRequest {
            batch_id: second.batch_id.clone(),
        })
        .await
        .expect("cancel");
    let third = alice
        .submit_batch(request(1, 2, ""))
        .await
        .expect("4 fit after the cancellation")
        .into_inner();
    let alice_key = ClientKey::of_authorization(format!("Bearer {ALICE}").as_bytes());
    assert_eq!(
        s.coordinator
            .store
            .client_pending_combinations(&alice_key)
            .await
            .expect("pending"),
        12
    );
    // Finished batches free theirs: every batch done, the whole quota is there again.
    finish_all(&s).await;
    for id in [&first.batch_id, &third.batch_id] {
        assert_eq!(
            status(&mut alice, id).await,
            pb::BatchStatus::Succeeded as i32,
            "{id}"
        );
    }
    alice
        .submit_batch(request(4, 2, ""))
        .await
        .expect("16 fit once the batches finished");
    let e = alice
        .submit_batch(request(1, 2, ""))
        .await
        .expect_err("and no more");
    assert_eq!(e.code(), Code::ResourceExhausted, "{}", e.message());
    s.stop().await;
}
