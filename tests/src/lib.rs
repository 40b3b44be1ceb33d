//! Shared helpers for the end-to-end tests: loading the real Lyft sample, reading the registry.

use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::Scene;
use drfsearch_sim::zarr::ZarrDataset;
use tonic::transport::Channel;

/// The real sample's only scene; panics with the path when the sample is missing.
pub fn sample_scene() -> Scene {
    let path = drfsearch_sim::testdata::require_lyft_sample();
    ZarrDataset::open(&path)
        .and_then(|d| d.load_scene(0))
        .unwrap_or_else(|e| panic!("cannot load the Lyft sample at {}: {e}", path.display()))
}

/// A window of the sample scene.
pub fn sample_scenario(start_frame: usize, steps: usize) -> Scenario {
    Scenario::from_scene(
        &sample_scene(),
        &ScenarioConfig {
            start_frame,
            steps,
            ..Default::default()
        },
    )
    .unwrap_or_else(|e| panic!("sample window {start_frame}+{steps}: {e}"))
}

/// A Python interpreter with `requirements` installed, in a virtualenv of its own under the
/// target directory (`target/python-envs/<name>`), made on first use so that `cargo test`
/// needs nothing installed by hand beyond `python3` itself. Each entry of `requirements` is
/// one `pip install` argument list (e.g. `&["--no-deps", "l5kit==1.5.0"]`). A ready env is
/// reused; one is built in a temporary folder and renamed, so concurrent tests never see half
/// of one.
pub fn python_env(name: &str, requirements: &[&[&str]]) -> std::path::PathBuf {
    use std::process::Command;
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target"));
    let envs = target.join("python-envs");
    let dir = envs.join(name);
    let spec = format!("{requirements:?}");
    let python = |d: &std::path::Path| d.join("bin/python");
    if std::fs::read_to_string(dir.join("drfsearch-requirements")).ok() == Some(spec.clone()) {
        return python(&dir);
    }
    std::fs::create_dir_all(&envs).unwrap_or_else(|e| panic!("{}: {e}", envs.display()));
    let tmp = envs.join(format!(".{name}.partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let made = Command::new("python3")
        .args(["-m", "venv"])
        .arg(&tmp)
        .output()
        .unwrap_or_else(|e| panic!("python3 must be on PATH to run this test: {e}"));
    assert!(
        made.status.success(),
        "python3 -m venv {} failed: {}",
        tmp.display(),
        String::from_utf8_lossy(&made.stderr)
    );
    for args in requirements {
        let out = Command::new(python(&tmp))
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
            ])
            .args(*args)
            .output()
            .expect("run pip");
        assert!(
            out.status.success(),
            "pip install {args:?} into {} failed (is PyPI reachable?): {}",
            tmp.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    std::fs::write(tmp.join("drfsearch-requirements"), &spec).expect("marker");
    let _ = std::fs::remove_dir_all(&dir);
    if std::fs::rename(&tmp, &dir).is_err() {
        // Another test process finished the same env first.
        let _ = std::fs::remove_dir_all(&tmp);
    }
    python(&dir)
}

/// Every registered version with its manifest (the first page: the tests register a handful).
pub async fn policies_with_manifests(c: &mut SearchServiceClient<Channel>) -> Vec<pb::PolicyInfo> {
    c.list_policies(pb::ListPoliciesRequest {
        with_manifests: true,
        ..Default::default()
    })
    .await
    .expect("list policies")
    .into_inner()
    .policies
}
