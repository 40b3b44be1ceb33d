//! `drfsearch train --fine-tune`, seeded, publishes the same weights with 1 and 2 threads and
//! with every kernel choice this CPU has (`DRFSEARCH_KERNELS`: gemm, and the reference kernels
//! compiled for the baseline instruction set, AVX2 and AVX-512 where present), for both
//! presets, and those weights have the SHA-256 pinned here. The reference kernels are
//! CPU-independent by construction, so the default path agreeing with them here is the argument
//! that a Xeon (AVX-512) and an AMD EPYC (AVX2) publish the same child. The runs are tiny (two
//! iterations of a batch of 2 over 3 steps): the bits, not the learning, are under test.
//!
//! The same for the child version a small `drfsearch cycle` publishes, with every kernel choice:
//! a minute or more per choice, so it is ignored, run with
//! `cargo test -p drfsearch --test fine_tune -- --ignored`.

use std::path::Path;
use std::process::Command;

use drfsearch_sim::testdata::require_lyft_sample;

/// `weights_sha256` of the fine-tuned `small` and `urban-driver` checkpoints, pinned on an AMD
/// EPYC (AVX2, no AVX-512) with candle 0.11.1 and gemm 0.19.0; the same on an AVX-512 CPU (an
/// AMD EPYC of family 26) with every choice there, `avx512` included (docs/DETERMINISM.md).
const PINNED: [(&str, &str); 2] = [
    (
        "small",
        "205e74413eddef2bcf91eb260cc5777436dcf93dc8645439910630aad86e7999",
    ),
    (
        "urban-driver",
        "437a867294edfe8d9b3c638a191c66b2c5477dbd196b7f7e2c709eed09711fac",
    ),
];

/// The choices of `DRFSEARCH_KERNELS` this CPU can run.
fn kernel_choices() -> Vec<&'static str> {
    let mut k = vec!["gemm", "scalar"];
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            k.push("avx2");
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            k.push("avx512");
        }
    }
    k
}

/// Runs `drfsearch train` with `args` and the environment `env` (thread count and kernels set
/// explicitly, whatever the caller's environment says); returns the final checkpoint's weights
/// SHA-256 and the run's standard error.
fn train(out: &Path, args: &[&str], threads: &str, kernels: &str) -> (String, String) {
    let run = Command::new(env!("CARGO_BIN_EXE_drfsearch"))
        .arg("train")
        .arg("--data")
        .arg(require_lyft_sample())
        .arg("--out")
        .arg(out)
        .args(args)
        .args(["--batch-size", "2", "--unroll-steps", "2", "--horizon", "4"])
        .args(["--stride", "10", "--checkpoint-every", "0"])
        .env("RAYON_NUM_THREADS", threads)
        .env("DRFSEARCH_KERNELS", kernels)
        .env("DRFSEARCH_LOG", "warn")
        .output()
        .expect("run drfsearch train");
    let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
    assert!(run.status.success(), "drfsearch train {args:?}: {stderr}");
    let manifest = std::fs::read_to_string(out.join("final/manifest.json")).expect("manifest");
    let manifest: serde_json::Value = serde_json::from_str(&manifest).expect("manifest JSON");
    let sha = manifest["weights_sha256"].as_str().expect("weights_sha256");
    (sha.to_string(), stderr)
}

#[test]
fn seeded_fine_tunes_give_the_pinned_weights_with_every_thread_count_and_kernel_choice() {
    let dir = tempfile::tempdir().expect("tempdir");
    let kernels = kernel_choices();
    let mut got = Vec::new();
    for (preset, pinned) in PINNED {
        let parent = dir.path().join(format!("{preset}-parent"));
        train(
            &parent,
            &["--preset", preset, "--iterations", "1", "--seed", "3"],
            "2",
            "gemm",
        );
        let parent = parent.join("final");
        let fine_tune = [
            "--fine-tune",
            parent.to_str().expect("utf-8 path"),
            "--iterations",
            "2",
            "--seed",
            "4",
            "--lr",
            "1e-3",
        ];
        let runs = [("1", "gemm"), ("2", "gemm")]
            .into_iter()
            .chain(kernels[1..].iter().map(|&k| ("1", k)));
        for (threads, k) in runs {
            let out = dir.path().join(format!("{preset}-{k}-{threads}"));
            let (sha, stderr) = train(&out, &fine_tune, threads, k);
            // A forced choice says so (and is thus in effect); the default is silent.
            assert_eq!(
                stderr.contains(&format!("DRFSEARCH_KERNELS={k}")),
                k != "gemm",
                "{stderr}"
            );
            got.push((preset, threads, k, sha, pinned));
        }
    }
    for (preset, threads, k, sha, pinned) in &got {
        assert_eq!(
            sha, pinned,
            "{preset}, {threads} threads, {k} kernels: weights differ from the pinned ones \
             (all: {got:?})"
        );
    }
}

/// The child version of the small cycle below (DAgger fine-tuning, the default), pinned on an
/// AMD EPYC (AVX2, no AVX-512); the same on an AVX-512 AMD EPYC (family 26) with every choice.
const PINNED_CHILD: &str = "il-569daf8a4127b531";

#[test]
#[ignore = "a minute or more per kernel choice: cargo test -p drfsearch --test fine_tune -- --ignored"]
fn the_small_cycle_publishes_the_pinned_child_with_every_kernel_choice() {
    let dir = tempfile::tempdir().expect("tempdir");
    for k in kernel_choices() {
        let out = dir.path().join(k);
        let run = Command::new(env!("CARGO_BIN_EXE_drfsearch"))
            .arg("cycle")
            .arg("--out")
            .arg(&out)
            .args(["--synth-scenes", "4", "--scenes", "0-1", "--starts", "10"])
            .args(["--sample-starts", "10", "--agents", "3"])
            .args(["--train-iterations", "6"])
            .arg("--json")
            .env("DRFSEARCH_KERNELS", k)
            .env("DRFSEARCH_LOG", "warn")
            .output()
            .expect("run drfsearch cycle");
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(run.status.success(), "drfsearch cycle with {k}: {stderr}");
        let table = std::fs::read(out.join("table2.json")).expect("table2.json");
        let table: serde_json::Value = serde_json::from_slice(&table).expect("JSON");
        assert_eq!(
            table["round"]["child_version"], PINNED_CHILD,
            "{k} kernels: the cycle published another child"
        );
    }
}

#[test]
fn an_unknown_kernel_choice_is_refused_before_any_work() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = Command::new(env!("CARGO_BIN_EXE_drfsearch"))
        .arg("train")
        .arg("--data")
        .arg(require_lyft_sample())
        .arg("--out")
        .arg(dir.path().join("out"))
        .args(["--preset", "small", "--iterations", "1"])
        .env("DRFSEARCH_KERNELS", "sse9")
        .output()
        .expect("run drfsearch train");
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(
        stderr.contains("DRFSEARCH_KERNELS=sse9: expected gemm, scalar, avx2 or avx512"),
        "{stderr}"
    );
    assert!(!dir.path().join("out").exists(), "nothing written");
}
