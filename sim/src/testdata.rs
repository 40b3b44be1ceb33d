//! Where tests, benchmarks and examples find the real Lyft sample.
//!
//! The sample is licensed for non-commercial use and must never be copied into the repository:
//! it lives in `../shared/data/lyft-sample/` beside the checkout, and `DRFSEARCH_LYFT_SAMPLE`
//! can point anywhere else (the full dataset, for instance). Also the check that an error's
//! cause chain says each thing once ([`assert_chain_says_once`]).

use std::path::PathBuf;

/// Environment variable that overrides the sample dataset's path.
pub const SAMPLE_ENV: &str = "DRFSEARCH_LYFT_SAMPLE";

/// Where the sample sits relative to the folder that holds the checkout.
const SHARED_SAMPLE: &str = "shared/data/lyft-sample/single_scene.zarr";

/// The sample's path: `$DRFSEARCH_LYFT_SAMPLE`, or `shared/data/lyft-sample/single_scene.zarr`
/// in the nearest folder above the running crate that has one (`../shared` beside the checkout).
///
/// The search starts from `CARGO_MANIFEST_DIR` as cargo sets it when it runs a test or a
/// benchmark, else from the working directory: nothing about the machine that built the library
/// is compiled into it.
pub fn lyft_sample_path() -> PathBuf {
    if let Some(p) = std::env::var_os(SAMPLE_ENV) {
        return PathBuf::from(p);
    }
    let start = std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .or_else(|| std::env::current_dir().ok())
        .unwrap_or_default();
    start
        .ancestors()
        .map(|dir| dir.join(SHARED_SAMPLE))
        .find(|p| p.is_dir())
        .unwrap_or_else(|| start.join("../..").join(SHARED_SAMPLE))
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

/// The messages of `e` and of each of its sources, outermost first: what anyhow's `{:#}` joins
/// with `: `. Tests use it to check that an error chain says each thing once (a message that
/// embeds its cause must not also return it from `source()`).
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> Vec<String> {
    let mut out = vec![e.to_string()];
    let mut next = e.source();
    while let Some(s) = next {
        out.push(s.to_string());
        next = s.source();
    }
    out
}

/// Panics unless no message of `e`'s chain repeats one of its sources' messages, and `part`
/// appears exactly once in the whole chain.
pub fn assert_chain_says_once(e: &(dyn std::error::Error + 'static), part: &str) {
    let chain = error_chain(e);
    for (i, outer) in chain.iter().enumerate() {
        for inner in &chain[i + 1..] {
            assert!(
                !outer.contains(inner.as_str()),
                "`{outer}` repeats its cause `{inner}`: {chain:?}"
            );
        }
    }
    let all = chain.join(": ");
    assert_eq!(all.matches(part).count(), 1, "`{part}` in {chain:?}");
}
