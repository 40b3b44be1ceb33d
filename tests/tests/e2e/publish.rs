//! The publish client (`drfsearch_worker::policy::publish`, what `drfsearch publish` and a
//! trainer call) over real gRPC and SQLite: checkpoints are verified before anything is sent,
//! registered once under `il-<manifest version>`, with the manifest's parent when the
//! coordinator has it, and a version taken by other weights shows the coordinator's refusal.

use std::net::SocketAddr;

use drfsearch_coordinator::Config;
use drfsearch_proto::MAX_MESSAGE_BYTES;
use drfsearch_proto::client::{Channel, without_token};
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use drfsearch_sim::zarr::ZarrDataset;
use drfsearch_worker::policy::publish::{Published, list_policies, publish, read_checkpoint};
use drfsearch_worker::policy::train::windows_from_scene;
use drfsearch_worker::policy::{
    Device, HeadKind, Manifest, ModelConfig, Preset, TrainConfig, Trainer,
};

use super::distributed::{RunningCoordinator, loopback};

/// Both clients of the coordinator at `addr`, with the drfsearch message limit.
async fn clients(addr: SocketAddr) -> (SearchServiceClient<Channel>, WorkServiceClient<Channel>) {
    let ch = tonic::transport::Channel::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    let ch = without_token(ch);
    (
        SearchServiceClient::new(ch.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
        WorkServiceClient::new(ch)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
    )
}

/// A fresh (untrained, seeded) small-preset checkpoint in `dir`, from the real sample.
fn fresh_checkpoint(dir: &std::path::Path, seed: u64) -> Manifest {
    let path = drfsearch_sim::testdata::require_lyft_sample();
    let scene = ZarrDataset::open(&path)
        .and_then(|d| d.load_scene(0))
        .expect("the Lyft sample");
    let cfg = TrainConfig {
        seed,
        ..TrainConfig::default()
    };
    let windows = windows_from_scene(&scene, &cfg, 50);
    let model = ModelConfig::preset(Preset::Small, HeadKind::Spline);
    Trainer::new(&model, &cfg, windows, vec![], &Device::Cpu)
        .expect("trainer")
        .save(dir)
        .expect("save")
}

/// The `publish` path over real gRPC and SQLite: a checkpoint is listed after publishing,
/// publishing it again is a no-op, its child gets it as parent from the manifest, a
/// version taken by other weights shows the coordinator's refusal, and a damaged folder
/// is refused before anything is sent.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn publish_registers_verified_checkpoints_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let c =
        RunningCoordinator::start(&dir.path().join("p.db"), Config::default(), loopback()).await;
    let (mut search, mut work) = clients(c.addr).await;

    let m = fresh_checkpoint(&dir.path().join("a"), 3);
    let ck = read_checkpoint(&dir.path().join("a")).expect("verified");
    assert_eq!(ck.version, format!("il-{}", m.version));
    let first = publish(&mut search, &mut work, &ck, None)
        .await
        .expect("publish");
    assert_eq!(
        first,
        Published::Registered {
            version: ck.version.clone(),
            parent: None
        }
    );
    let listed = list_policies(&mut search).await.expect("list");
    let row = listed
        .iter()
        .find(|p| p.version == ck.version)
        .expect("listed");
    assert_eq!(row.weights_sha256, m.weights_sha256);
    assert_eq!(row.weights_bytes, ck.package.weights.len() as u64);
    assert_eq!(row.manifest_json, ck.package.manifest_json);
    let again = publish(&mut search, &mut work, &ck, None)
        .await
        .expect("idempotent");
    assert_eq!(
        again,
        Published::AlreadyRegistered {
            version: ck.version.clone()
        }
    );

    // A child whose manifest names the first as parent.
    let child_dir = dir.path().join("b");
    fresh_checkpoint(&child_dir, 4);
    let mpath = child_dir.join("manifest.json");
    let mut child: Manifest =
        serde_json::from_slice(&std::fs::read(&mpath).expect("read")).expect("json");
    child.parent = Some(m.version.clone());
    std::fs::write(&mpath, serde_json::to_vec(&child).expect("json")).expect("write");
    let ck_child = read_checkpoint(&child_dir).expect("child verified");
    let r = publish(&mut search, &mut work, &ck_child, None)
        .await
        .expect("child");
    assert_eq!(
        r,
        Published::Registered {
            version: ck_child.version.clone(),
            parent: Some(ck.version.clone())
        }
    );

    // The same version name with other weights: the coordinator's refusal is shown (an
    // `il-<hex>` name is the weights' hash, so it names the weights' own name).
    let mut impostor = read_checkpoint(&child_dir).expect("verified");
    impostor.version = ck.version.clone();
    let e = publish(&mut search, &mut work, &impostor, None)
        .await
        .expect_err("taken");
    let msg = format!("{e:#}");
    assert!(msg.contains(&ck_child.version), "{msg}");
    // An unknown parent given by flag: the coordinator says so.
    let mut orphan = read_checkpoint(&child_dir).expect("verified");
    orphan.version = "il-orphan".into();
    let e = publish(&mut search, &mut work, &orphan, Some("il-missing"))
        .await
        .expect_err("unknown parent");
    assert!(format!("{e:#}").contains("il-missing"), "{e:#}");

    // A flipped weight byte, a missing folder: refused locally.
    let wpath = child_dir.join("weights.safetensors");
    let mut bytes = std::fs::read(&wpath).expect("read");
    let at = bytes.len() - 5;
    bytes[at] ^= 0x10;
    std::fs::write(&wpath, &bytes).expect("write");
    let e = read_checkpoint(&child_dir).expect_err("corrupt");
    assert!(format!("{e:#}").contains("does not load"), "{e:#}");
    let e = read_checkpoint(&dir.path().join("nowhere")).expect_err("missing");
    assert!(format!("{e:#}").contains("does not exist"), "{e:#}");

    assert_eq!(
        list_policies(&mut search).await.expect("list").len(),
        1 + 2,
        "replay + a + b"
    );
    c.stop().await;
}
