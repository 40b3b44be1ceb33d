//! The scenario windows a worker holds between leases. Every shard of a scene unrolls the same
//! window, a few hundred kB on the wire, and a scene has several shards: so each poll lists the
//! scenes held here (`cached_scenes`), the coordinator leaves the window out of their leases,
//! and the window is decoded once per scene instead of once per shard.
//!
//! Keys are (batch id, scene id): batch ids are UUIDs, so a key never names two different
//! windows, even when the worker outlives its coordinator's database. Eviction (least recently
//! used) happens only while a poll request is built, never while its response is processed:
//! every scene a poll listed is still here when its window-less leases arrive.

use std::sync::Arc;

use drfsearch_proto::v1 as pb;
use drfsearch_sim::scenario::Scenario;
use lru::LruCache;

use super::error::ShardError;
use super::ids::SceneRef;
use super::task::decode_scenario;

/// Decoded scenario windows by scene, least recently used evicted first.
#[derive(Debug)]
pub struct ScenarioCache {
    capacity: usize,
    /// Unbounded between polls: only [`ScenarioCache::advertise`] trims it to `capacity`.
    entries: LruCache<SceneRef, Arc<Scenario>>,
}

impl ScenarioCache {
    /// A cache keeping at most `capacity` windows between polls (0 keeps none: every lease
    /// then carries its window).
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            entries: LruCache::unbounded(),
        }
    }

    /// Trims the cache to its capacity and lists what it holds, for a poll request.
    pub fn advertise(&mut self) -> Vec<pb::SceneRef> {
        while self.entries.len() > self.capacity {
            self.entries.pop_lru();
        }
        self.entries
            .iter()
            .map(|(k, _)| pb::SceneRef::from(k))
            .collect()
    }

    /// The window to unroll for `lease`: decoded from the lease when it carries one (the
    /// decoded window is kept, and the wire copy dropped), else the one held for its scene.
    pub fn resolve(&mut self, lease: &mut pb::ShardLease) -> Result<Arc<Scenario>, ShardError> {
        let key = SceneRef {
            batch: lease.batch_id.clone().into(),
            scene: lease.scene_id.clone().into(),
        };
        match lease.scenario.take() {
            Some(wire) => {
                let scenario = Arc::new(decode_scenario(&wire)?);
                metrics::counter!("drfsearch_worker_scenario_windows_decoded_total").increment(1);
                if self.capacity > 0 {
                    self.entries.put(key, scenario.clone());
                }
                Ok(scenario)
            }
            None => {
                let held =
                    self.entries
                        .get(&key)
                        .cloned()
                        .ok_or_else(|| ShardError::ScenarioNotHeld {
                            batch: key.batch.clone(),
                            scene: key.scene.clone(),
                        })?;
                metrics::counter!("drfsearch_worker_scenario_cache_hits_total").increment(1);
                Ok(held)
            }
        }
    }

    /// Whether a window decoded from one lease is kept for the next leases of its scene (a
    /// poll may then ask for each window once per response).
    pub fn keeps_windows(&self) -> bool {
        self.capacity > 0
    }

    /// Windows held now.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use drfsearch_sim::geometry::Pose2;
    use drfsearch_sim::scene::LoggedFrame;
    use prost::Message;

    use super::*;

    fn lease(batch: &str, scene: &str, window: Option<&Scenario>) -> pb::ShardLease {
        pb::ShardLease {
            batch_id: batch.into(),
            scene_id: scene.into(),
            scenario: window.map(|w| pb::Scenario::from(w).encode_to_vec().into()),
            ..Default::default()
        }
    }

    /// A two-frame window of an ego alone at `x`.
    fn window(x: u32) -> Scenario {
        let frames = (0..2)
            .map(|i| LoggedFrame {
                frame_index: i,
                timestamp_ns: i as i64 * 100_000_000,
                ego: Pose2 {
                    x: f64::from(x) + i as f64,
                    y: 0.0,
                    yaw: 0.0,
                },
                ego_speed: 10.0,
                agents: vec![],
            })
            .collect();
        Scenario::from_frames(0, frames, 0, 1).expect("window")
    }

    #[test]
    fn windows_are_reused_by_scene_and_evicted_least_recently_used_at_advertise_time() {
        let (a, b, c) = (window(1), window(2), window(3));
        let mut cache = ScenarioCache::new(2);
        let got_a = cache.resolve(&mut lease("B", "1", Some(&a))).expect("a");
        assert_eq!(*got_a, a);
        cache.resolve(&mut lease("B", "2", Some(&b))).expect("b");
        // A window-less lease of a held scene gets the held window (and refreshes its use).
        let again = cache.resolve(&mut lease("B", "1", None)).expect("a again");
        assert!(Arc::ptr_eq(&again, &got_a));
        // Over capacity until the next advertise: nothing listed earlier goes missing now.
        cache.resolve(&mut lease("B", "3", Some(&c))).expect("c");
        assert_eq!(cache.len(), 3);
        cache
            .resolve(&mut lease("B", "2", None))
            .expect("b still held");
        cache
            .resolve(&mut lease("B", "1", None))
            .expect("a still held");
        // Advertising trims to 2: scene 3 is the least recently used now.
        let mut listed: Vec<String> = cache.advertise().into_iter().map(|r| r.scene_id).collect();
        listed.sort();
        assert_eq!(listed, ["1", "2"]);
        let miss = cache
            .resolve(&mut lease("B", "3", None))
            .expect_err("evicted");
        assert!(matches!(miss, ShardError::ScenarioNotHeld { .. }), "{miss}");
        assert!(miss.retryable());
        // The same scene id under another batch is another scene.
        assert!(cache.resolve(&mut lease("other", "1", None)).is_err());
    }

    #[test]
    fn a_window_that_is_not_an_encoded_scenario_is_refused_naming_the_field_and_kept_nowhere() {
        let mut cache = ScenarioCache::new(2);
        let mut bad = lease("B", "1", None);
        // A frame field (tag 4) whose length runs past the end of the bytes.
        bad.scenario = Some(vec![0x22, 0x40, 1, 2].into());
        let err = cache.resolve(&mut bad).expect_err("garbage");
        assert!(
            matches!(&err, ShardError::Lease { field, .. } if field == "scenario"),
            "{err}"
        );
        assert!(err.to_string().contains("not an encoded Scenario"), "{err}");
        assert!(!err.retryable(), "the same bytes fail every attempt");
        assert!(cache.is_empty());
    }

    #[test]
    fn a_zero_capacity_cache_keeps_nothing() {
        let mut cache = ScenarioCache::new(0);
        cache
            .resolve(&mut lease("B", "1", Some(&window(1))))
            .expect("a");
        assert!(cache.is_empty());
        assert!(cache.advertise().is_empty());
    }
}
