//! Where tests, benchmarks and examples find the real Lyft sample.
//!
//! The sample is licensed for non-commercial use and must never be copied into the repository:
//! it lives in `../shared/data/lyft-sample/` beside the checkout, and `DRFSEARCH_LYFT_SAMPLE`
//! can point anywhere else (the full dataset, for instance).

use std::path::PathBuf;

/// Environment variable that overrides the sample dataset's path.
pub const SAMPLE_ENV: &str = "DRFSEARCH_LYFT_SAMPLE";

/// The sample's path: `$DRFSEARCH_LYFT_SAMPLE`, or `../shared/data/lyft-sample/single_scene.zarr`
/// next to the workspace root.
pub fn lyft_sample_path() -> PathBuf {
    match std::env::var_os(SAMPLE_ENV) {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../shared/data/lyft-sample/single_scene.zarr"),
    }
}

/// The sample's path, or a panic that says exactly what is missing: tests that need the real
/// data must fail loudly, never skip.
pub fn require_lyft_sample() -> PathBuf {
    let p = lyft_sample_path();
    assert!(
        p.join(".zgroup").is_file() || p.join("scenes/.zarray").is_file(),
        "the Lyft sample is missing at {} (set {SAMPLE_ENV} to its single_scene.zarr folder)",
        p.display()
    );
    p
}
