//! Shared helpers for the end-to-end tests: loading the real Lyft sample.

use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::Scene;
use drfsearch_sim::zarr::ZarrDataset;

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
