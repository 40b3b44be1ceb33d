//! Building `ShardLease` messages: the per-scene part (scenario window, agents, palette,
//! weights, metrics config, policy) is read from the database once and cached. The stored
//! window is the encoded wire message itself, and a lease carries it encoded: a lease of an
//! inline window sends the stored bytes as they are, never decoded here (a window is a few
//! hundred kB: decoding, copying and encoding it for every lease would be most of what a
//! lease costs the coordinator). A window stored as its dataset reference is cut from the
//! dataset again and encoded once ([`crate::windows`]), and a scene whose window cannot be
//! (its dataset gone or changed) fails with the reason. The stored settings are decoded with
//! prost, with no domain types in between.

use std::ops::Range;
use std::sync::Arc;

use drfsearch_proto::v1 as pb;
use prost::Message;
use prost::bytes::Bytes;

use crate::error::{Error, Result};
use crate::ids::SceneId;
use crate::state::Coordinator;
use crate::store::corrupt;
use crate::store::leases::{Lease, ScenePayload};
use crate::windows::WindowSource;

/// The scene-level part of every lease of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaseTemplate {
    pub batch_id: String,
    /// The window: an encoded `pb::Scenario`, as a lease carries it (cloning it is a
    /// reference count). Its length is what the payload cache and a poll's response budget
    /// count.
    pub scenario: Bytes,
    /// The window's steps (the batch's).
    pub steps: u32,
    pub agents: Vec<u64>,
    pub aggressive: pb::DrfParams,
    pub cautious: pb::DrfParams,
    pub weights: pb::CostWeights,
    pub metrics: pb::MetricsConfig,
    pub policy_version: String,
    pub policy_sha256: String,
    /// The batch's `keep_series` (`None`: every combination's series).
    pub keep_series: Option<u32>,
}

/// A scene's lease template, cached by the coordinator ([`Coordinator::payload`]).
pub(crate) async fn template(c: &Coordinator, scene: SceneId) -> Result<Arc<LeaseTemplate>> {
    c.payload(scene, || build(c, scene)).await
}

/// A scene's lease template, read from the database; a scene whose window cannot be cut any
/// more is failed.
async fn build(c: &Coordinator, scene: SceneId) -> Result<LeaseTemplate> {
    let p = c.store.scene_payload(scene).await?;
    // Decoding a window (a few hundred kB), or cutting it from its dataset, is CPU and disk
    // work: off the runtime that serves polls.
    let windows = c.windows.clone();
    let t = tokio::task::spawn_blocking(move || build_template(p, scene, &windows))
        .await
        .map_err(|e| Error::Internal(format!("building a lease template: {e}")))?;
    match t {
        Err(e @ Error::FailedPrecondition(_)) => {
            // The window's dataset is gone or changed: no lease of this scene can be built.
            tracing::warn!(scene = %scene, error = %e, "failing a scene whose window is unavailable");
            c.store.fail_scene(scene, &e.to_string(), c.now()).await?;
            c.notify();
            Err(e)
        }
        t => t,
    }
}

/// A scene's lease template from its stored payload; a window stored as a dataset reference
/// is cut again by `windows` (blocking).
pub(crate) fn build_template(
    p: ScenePayload,
    scene: SceneId,
    windows: &WindowSource,
) -> Result<LeaseTemplate> {
    let agents: Vec<u64> = serde_json::from_str(&p.agents_json)
        .map_err(|e| corrupt("scenes", "agent_track_ids", scene, e))?;
    let settings = pb::SearchSettings::decode(p.settings_pb.as_slice())
        .map_err(|e| corrupt("batches", "settings_pb", &p.batch.0, e))?;
    let batch = p.batch.0.clone();
    let (policy_version, policy_sha256) = (p.policy_version.clone(), p.weights_sha256.clone());
    let scenario = windows.scenario(p, &settings, scene)?;
    // Stored settings state every field (`From<&BatchSettings>`): the behaviours' overrides
    // are the complete DRF parameters a lease carries.
    let missing =
        |what: &str| corrupt("batches", "settings_pb", &batch, format!("{what} is unset"));
    let palette = settings.palette.ok_or_else(|| missing("palette"))?;
    let behaviour = |b: Option<pb::Behaviour>, path: &str| {
        b.and_then(|b| b.overrides)
            .ok_or_else(|| missing(&format!("palette.{path}.overrides")))
    };
    let template = LeaseTemplate {
        batch_id: String::new(),
        scenario,
        steps: settings.steps,
        agents,
        aggressive: behaviour(palette.aggressive, "aggressive")?,
        cautious: behaviour(palette.cautious, "cautious")?,
        weights: settings
            .cost_weights
            .ok_or_else(|| missing("cost_weights"))?,
        metrics: settings.metrics.ok_or_else(|| missing("metrics"))?,
        policy_version,
        policy_sha256,
        keep_series: settings.keep_series,
    };
    Ok(LeaseTemplate {
        batch_id: batch,
        ..template
    })
}

/// The wire lease for a granted shard; `with_scenario: false` leaves out the scenario window
/// (the worker said it holds it).
pub async fn lease_to_pb(
    c: &Coordinator,
    l: &Lease,
    with_scenario: bool,
) -> Result<pb::ShardLease> {
    let t = template(c, l.scene).await?;
    Ok(pb::ShardLease {
        shard_id: l.shard.to_string(),
        attempt: l.attempt,
        deadline_unix_ms: l.deadline_ms,
        ..scene_lease(&t, l.scene, l.start..l.end, with_scenario)
    })
}

/// A lease of `range` of `scene`'s combinations as a worker would receive it (window included),
/// with no shard, attempt or deadline: what a caller unrolls in process to check or compare
/// against the distributed search (the in-process reference, a round's before/after), decoded by
/// the worker's own lease decoding so that both read the stored settings identically.
pub async fn in_process_lease(
    c: &Coordinator,
    scene: SceneId,
    range: Range<u64>,
) -> Result<pb::ShardLease> {
    Ok(scene_lease(&*template(c, scene).await?, scene, range, true))
}

/// The scene's part of a lease of `range`, shard fields unset.
fn scene_lease(
    t: &LeaseTemplate,
    scene: SceneId,
    range: Range<u64>,
    with_scenario: bool,
) -> pb::ShardLease {
    pb::ShardLease {
        shard_id: String::new(),
        attempt: 0,
        deadline_unix_ms: 0,
        batch_id: t.batch_id.clone(),
        scene_id: scene.to_string(),
        scenario: with_scenario.then(|| t.scenario.clone()),
        agent_track_ids: t.agents.clone(),
        aggressive: Some(t.aggressive.clone()),
        cautious: Some(t.cautious.clone()),
        cost_weights: Some(t.weights),
        metrics: Some(t.metrics),
        policy_version: t.policy_version.clone(),
        policy_sha256: t.policy_sha256.clone(),
        combination_start: range.start,
        combination_end: range.end,
        keep_series: t.keep_series,
    }
}

/// The bytes a poll's response may hold, and what it holds so far: leases are added while they
/// fit, the first always (a scene's window is at most `max_scene_bytes`, a quarter of the
/// message limit, so one lease always fits), and a scene's window is counted once when only
/// its first lease in the response carries it.
#[derive(Debug)]
pub struct ResponseBudget {
    left: usize,
    windows_once: bool,
    sent: std::collections::HashSet<SceneId>,
}

/// Bytes kept free in every response for the envelope and the lists beside the leases.
const RESPONSE_MARGIN: usize = 64 << 10;

impl ResponseBudget {
    /// The budget of a response of at most `max_message_bytes`; `windows_once`: the worker
    /// keeps a window for the later leases of the same response.
    pub fn new(max_message_bytes: usize, windows_once: bool) -> Self {
        Self {
            left: max_message_bytes.saturating_sub(RESPONSE_MARGIN),
            windows_once,
            sent: Default::default(),
        }
    }

    /// Whether this lease's window must be sent, given that the worker does not hold it.
    pub fn needs_window(&self, scene: SceneId) -> bool {
        !(self.windows_once && self.sent.contains(&scene))
    }

    /// Takes `lease` when it fits (the first lease always does); false: it is left out.
    pub fn take(&mut self, lease: &pb::ShardLease, scene: SceneId) -> bool {
        let bytes = lease.encoded_len() + 8;
        let first = self.sent.is_empty();
        if bytes > self.left && !first {
            return false;
        }
        self.left = self.left.saturating_sub(bytes);
        if lease.scenario.is_some() || first {
            self.sent.insert(scene);
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::store::corruption_tests::{batch, replay_store, scene};

    /// Many polls that need a scene's template at once build it once and share it; once the
    /// scene's payload is let go (the scene completed), the next lease builds it again.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_polls_of_a_scene_build_its_template_once() {
        let dir = tempfile::tempdir().expect("tempdir");
        let db = dir.path().join("c.db");
        let (store, version) = replay_store(&db, 1_000).await;
        let inserted = store
            .insert_batch(&batch(&version, "k", vec![scene(2), scene(2)], None), 1_000)
            .await
            .expect("batch");
        store.close().await;
        let c = Coordinator::open(&db, Config::default())
            .await
            .expect("open");
        let (first, second) = (inserted.scene_ids[0], inserted.scene_ids[1]);
        let polls: Vec<_> = (0..16)
            .map(|k| {
                let c = c.clone();
                let scene = if k % 4 == 3 { second } else { first };
                tokio::spawn(async move { (scene, template(&c, scene).await.expect("template")) })
            })
            .collect();
        let mut shared: std::collections::HashMap<SceneId, Arc<LeaseTemplate>> = Default::default();
        for poll in polls {
            let (scene, t) = poll.await.expect("poll");
            let first = shared.entry(scene).or_insert_with(|| t.clone());
            assert!(Arc::ptr_eq(first, &t), "scene {scene}: one template shared");
        }
        assert_eq!(shared.len(), 2);
        assert_eq!(c.templates_built(), 2, "one build per scene");
        c.forget_payload(first);
        template(&c, first).await.expect("template");
        assert_eq!(c.templates_built(), 3, "a scene let go is built again");
        template(&c, second).await.expect("template");
        assert_eq!(c.templates_built(), 3, "the other one is still cached");
    }

    /// A lease whose window is about `window` bytes (none: 0).
    fn lease(window: usize) -> pb::ShardLease {
        pb::ShardLease {
            scenario: (window > 0).then(|| vec![0; window].into()),
            ..Default::default()
        }
    }

    #[test]
    fn a_response_takes_leases_while_they_fit_and_each_window_once() {
        let mut b = ResponseBudget::new((1 << 20) + RESPONSE_MARGIN, true);
        // The first lease always fits.
        assert!(b.take(&lease(700 << 10), SceneId(1)));
        assert!(
            !b.needs_window(SceneId(1)),
            "scene 1's window went with its first lease"
        );
        // Later leases of scene 1 carry no window: small, they fit.
        assert!(b.take(&lease(0), SceneId(1)));
        // Another scene's window does not fit any more.
        assert!(b.needs_window(SceneId(2)));
        assert!(!b.take(&lease(400 << 10), SceneId(2)));
        let mut b = ResponseBudget::new((1 << 20) + RESPONSE_MARGIN, false);
        assert!(b.take(&lease(400 << 10), SceneId(1)));
        assert!(
            b.needs_window(SceneId(1)),
            "without windows_once every lease carries it"
        );
        assert!(b.take(&lease(400 << 10), SceneId(1)));
        assert!(!b.take(&lease(400 << 10), SceneId(1)));
    }
}
