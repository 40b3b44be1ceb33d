//! Vectorised policy inputs (POLICY.md): every element is a short polyline of (x, y, yaw)
//! points in the ego's current frame, normalised with Urban Driver's constants, with masks.
//!
//! Elements per instance, in slot order: the ego's history (current + past frames), up to
//! `max_agents` nearest agents within `agent_radius` (current + past frames, points beyond the
//! radius masked) and the ego's route (the logged path ahead of the ego's projection onto it,
//! resampled by arc length, positions only: it says where to go, not how fast).
//!
//! [`FeatureBatch`] accumulates instances into flat preallocated buffers (cleared, never shrunk,
//! so steady-state planning allocates nothing per element) and [`FeatureBatch::pack`] turns them
//! into the packed layout the model wants: only valid points, as one `(N, 3)` matrix ordered
//! point-major over elements sorted by their valid-point count (longest first). With that order
//! the elements owning point `p` are a prefix of the element list, so the per-element max over
//! points is a handful of contiguous slices ([`ModelInputs::levels`]).

use candle_core::{Device, Tensor};
use drfsearch_sim::geometry::{Pose2, wrap_angle};
use drfsearch_sim::ids::TrackId;
use drfsearch_sim::rollout::StepView;
use drfsearch_sim::scene::AgentClass;
use serde::{Deserialize, Serialize};

use crate::policy::error::Error;

/// Urban Driver's normalisation of the ego's own features (x, y, yaw).
pub const EGO_NORM: [f64; 3] = [1.6919, 0.0365, 0.0218];
/// Urban Driver's normalisation of every other element's features (x, y, yaw).
pub const OTHER_NORM: [f64; 3] = [33.2631, 21.3976, 1.5490];

/// Number of element types with a learned embedding (see [`ElementType`]).
pub const NUM_ELEMENT_TYPES: usize = 15;

/// What an element is; its index selects the learned type embedding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ElementType {
    Ego,
    Agent(AgentClass),
    Route,
    /// Map lane centre line (only with a semantic map; none in our data).
    Lane,
    /// Map crosswalk (only with a semantic map; none in our data).
    Crosswalk,
}

impl ElementType {
    pub fn index(&self) -> usize {
        match self {
            ElementType::Ego => 0,
            ElementType::Agent(c) => 1 + *c as usize,
            ElementType::Route => 12,
            ElementType::Lane => 13,
            ElementType::Crosswalk => 14,
        }
    }
}

/// How inputs are built. Part of the model's architecture (stored in checkpoints).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FeatureConfig {
    /// Ego frames (current + past), default 2.
    pub ego_frames: usize,
    /// Nearest agents kept, default 30.
    pub max_agents: usize,
    /// Frames per agent (current + past), default 4.
    pub agent_frames: usize,
    /// Metres: agents farther than this from the ego now are dropped, and their points farther
    /// than this are masked. Default 35.
    pub agent_radius: f64,
    /// Route points, default 20.
    pub route_points: usize,
    /// Metres of route ahead of the ego, default 35.
    pub route_length: f64,
    /// Drop agents whose label is UNKNOWN (l5kit's `filter_agents_threshold = 0.5`), in every
    /// frame. Default true; false when absent from a stored config (checkpoints written before
    /// the option existed were trained on every agent).
    ///
    /// l5kit keeps an agent in a frame when its probability for some real class (CAR ... ANIMAL)
    /// exceeds 0.5. We test `class != AgentClass::Unknown` instead, where `class` is the argmax
    /// label: the two agree whenever the winning probability exceeds 0.5 (always for confident
    /// perception labels); they differ only for an agent whose best real class is the argmax
    /// with probability <= 0.5 (kept here, dropped by l5kit) or one whose argmax is UNKNOWN while
    /// a real class still exceeds 0.5 (impossible: probabilities sum to 1). One more
    /// difference: `AgentClass::from_label` maps TRAM, EMERGENCY_VEHICLE and ANIMAL to
    /// `Unknown`, so those rare agents are dropped here while l5kit keeps them.
    #[serde(default)]
    pub filter_unknown_agents: bool,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            ego_frames: 2,
            max_agents: 30,
            agent_frames: 4,
            agent_radius: 35.0,
            route_points: 20,
            route_length: 35.0,
            filter_unknown_agents: true,
        }
    }
}

impl FeatureConfig {
    /// Element slots per instance: ego, agents, route.
    pub fn slots(&self) -> usize {
        self.max_agents + 2
    }

    /// The longest polyline.
    pub fn max_points(&self) -> usize {
        self.ego_frames
            .max(self.agent_frames)
            .max(self.route_points)
    }

    pub fn validate(&self) -> Result<(), Error> {
        let bad = |field: &'static str, reason: &str| Error::InvalidConfig {
            field,
            reason: reason.to_string(),
        };
        if self.ego_frames == 0 {
            return Err(bad("features.ego_frames", "must be at least 1"));
        }
        if self.agent_frames == 0 {
            return Err(bad("features.agent_frames", "must be at least 1"));
        }
        if self.route_points < 2 {
            return Err(bad("features.route_points", "must be at least 2"));
        }
        if self.max_points() > 64 {
            return Err(bad("features", "polylines are limited to 64 points"));
        }
        if !(self.agent_radius.is_finite() && self.agent_radius > 0.0) {
            return Err(bad("features.agent_radius", "must be positive and finite"));
        }
        if !(self.route_length.is_finite() && self.route_length > 0.0) {
            return Err(bad("features.route_length", "must be positive and finite"));
        }
        Ok(())
    }
}

/// The packed model inputs of one batch (all on one device).
#[derive(Debug, Clone)]
pub struct ModelInputs {
    /// Instances in the batch.
    pub batch: usize,
    /// Element slots per instance.
    pub slots: usize,
    /// `(N, 3)` f32: the valid points, point-major (see the module doc).
    pub rows: Tensor,
    /// `(N,)` u32: each row's original point index (for the sinusoidal embedding).
    pub row_point: Tensor,
    /// `(N,)` u32: each row's element (row `i` of level `p` belongs to element `i - offset_p`).
    pub row_elem: Tensor,
    /// `levels[p]` = number of elements with more than `p` valid points; `levels[0]` is the
    /// number of valid elements `E`. Rows of level `p` are elements `0..levels[p]`.
    pub levels: Vec<usize>,
    /// `(E,)` u32: type index of each valid element.
    pub elem_type: Tensor,
    /// `(batch * slots,)` u32: the valid element in each slot, or `E` for an empty slot.
    pub slot_row: Tensor,
    /// `(batch,)` u32: the ego element of each instance.
    pub ego_row: Tensor,
    /// `(batch, slots, 1)` f32: 0 for valid slots, a large negative number for empty ones.
    pub attn_bias: Tensor,
}

impl ModelInputs {
    /// Number of valid points (rows).
    pub fn num_points(&self) -> usize {
        self.levels.iter().sum()
    }

    /// Number of valid elements.
    pub fn num_elements(&self) -> usize {
        self.levels.first().copied().unwrap_or(0)
    }
}

/// Score added to empty slots before the attention softmax.
const MASKED: f32 = -1e9;

/// Accumulates instances' features; see the module doc.
#[derive(Debug)]
pub struct FeatureBatch {
    cfg: FeatureConfig,
    slots: usize,
    points: usize,
    instances: usize,
    /// `instances * slots * points * 3`, compacted valid points first within each slot.
    feats: Vec<f32>,
    /// `instances * slots`: valid points per slot.
    counts: Vec<u8>,
    /// `instances * slots * points`: original point index of each compacted point.
    orig: Vec<u8>,
    /// `instances * slots`: element type index.
    types: Vec<u8>,
    // Scratch, reused.
    near: Vec<(f64, usize)>,
    selected: Vec<(TrackId, usize)>,
    order: Vec<u32>,
    rows: Vec<f32>,
    row_point: Vec<u32>,
    row_elem: Vec<u32>,
    elem_type: Vec<u32>,
    slot_row: Vec<u32>,
    ego_row: Vec<u32>,
    bias: Vec<f32>,
}

impl FeatureBatch {
    pub fn new(cfg: FeatureConfig) -> Self {
        Self {
            cfg,
            slots: cfg.slots(),
            points: cfg.max_points(),
            instances: 0,
            feats: Vec::new(),
            counts: Vec::new(),
            orig: Vec::new(),
            types: Vec::new(),
            near: Vec::new(),
            selected: Vec::new(),
            order: Vec::new(),
            rows: Vec::new(),
            row_point: Vec::new(),
            row_elem: Vec::new(),
            elem_type: Vec::new(),
            slot_row: Vec::new(),
            ego_row: Vec::new(),
            bias: Vec::new(),
        }
    }

    pub fn config(&self) -> &FeatureConfig {
        &self.cfg
    }

    /// Instances pushed since the last [`clear`](Self::clear).
    pub fn len(&self) -> usize {
        self.instances
    }

    pub fn is_empty(&self) -> bool {
        self.instances == 0
    }

    /// Forgets every instance, keeping the buffers' capacity.
    pub fn clear(&mut self) {
        self.instances = 0;
        self.feats.clear();
        self.counts.clear();
        self.orig.clear();
        self.types.clear();
    }

    /// Valid points of slot `s` of instance `b` as normalised (x, y, yaw) features.
    pub fn element_points(&self, b: usize, s: usize) -> impl Iterator<Item = [f32; 3]> + '_ {
        let e = b * self.slots + s;
        let n = self.counts[e] as usize;
        (0..n).map(move |p| {
            let o = (e * self.points + p) * 3;
            [self.feats[o], self.feats[o + 1], self.feats[o + 2]]
        })
    }

    /// Appends one instance built from `view`.
    pub fn push(&mut self, view: &StepView<'_>) {
        let (slots, points) = (self.slots, self.points);
        let b = self.instances;
        self.instances += 1;
        self.feats.resize(self.instances * slots * points * 3, 0.0);
        self.counts.resize(self.instances * slots, 0);
        self.orig.resize(self.instances * slots * points, 0);
        self.types.resize(self.instances * slots, 0);
        let base = b * slots;
        let here = view.ego_pose();

        // Ego history.
        self.types[base] = ElementType::Ego.index() as u8;
        for k in 0..self.cfg.ego_frames {
            let p = here.relative(&view.ego_past(k));
            self.write_point(base, k, &p, &EGO_NORM);
        }

        // Nearest agents now.
        let r2 = self.cfg.agent_radius * self.cfg.agent_radius;
        self.near.clear();
        let filter = self.cfg.filter_unknown_agents;
        for (i, a) in view.agents.iter().enumerate() {
            if filter && a.class == AgentClass::Unknown {
                continue;
            }
            let d2 = (a.position - here.position()).norm_squared();
            if d2 <= r2 {
                self.near.push((d2, i));
            }
        }
        self.near
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        self.near.truncate(self.cfg.max_agents);
        self.selected.clear();
        for j in 0..self.near.len() {
            let a = &view.agents[self.near[j].1];
            let slot = base + 1 + j;
            self.types[slot] = ElementType::Agent(a.class).index() as u8;
            self.write_point(slot, 0, &here.relative(&a.pose()), &OTHER_NORM);
            self.selected.push((a.track_id, slot));
        }
        self.selected.sort_unstable_by_key(|s| s.0);
        let mut selected = std::mem::take(&mut self.selected);
        for k in 1..self.cfg.agent_frames {
            view.for_each_agent_past(k, |a| {
                if filter && a.class == AgentClass::Unknown {
                    return;
                }
                let Ok(i) = selected.binary_search_by_key(&a.track_id, |s| s.0) else {
                    return;
                };
                if (a.position - here.position()).norm_squared() > r2 {
                    return;
                }
                let slot = selected[i].1;
                // A track listed twice in one frame keeps its first appearance.
                let n = self.counts[slot] as usize;
                if n > 0 && self.orig[slot * points + n - 1] as usize >= k {
                    return;
                }
                self.write_point(slot, k, &here.relative(&a.pose()), &OTHER_NORM);
            });
        }
        selected.clear();
        self.selected = selected;

        // Route.
        let route_slot = base + slots - 1;
        self.types[route_slot] = ElementType::Route.index() as u8;
        self.push_route(view, &here, route_slot);
    }

    /// Writes the next compacted point of `slot`, with original index `k`.
    fn write_point(&mut self, slot: usize, k: usize, p: &Pose2, norm: &[f64; 3]) {
        let n = self.counts[slot] as usize;
        if n >= self.points {
            return;
        }
        let o = (slot * self.points + n) * 3;
        self.feats[o] = (p.x / norm[0]) as f32;
        self.feats[o + 1] = (p.y / norm[1]) as f32;
        self.feats[o + 2] = (p.yaw / norm[2]) as f32;
        self.orig[slot * self.points + n] = k as u8;
        self.counts[slot] = (n + 1) as u8;
    }

    /// The logged ego path from the ego's projection onto it, `route_length` metres ahead.
    fn push_route(&mut self, view: &StepView<'_>, here: &Pose2, slot: usize) {
        let frames = view.scenario.all_frames();
        let pos = here.position();
        // Nearest segment (first on ties).
        let mut best = (f64::INFINITY, 0usize, 0.0f64);
        for i in 0..frames.len().saturating_sub(1) {
            let (a, b) = (frames[i].ego.position(), frames[i + 1].ego.position());
            let ab = b - a;
            let len2 = ab.norm_squared();
            let t = if len2 > 0.0 {
                ((pos - a).dot(&ab) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let d2 = (a + ab * t - pos).norm_squared();
            if d2 < best.0 {
                best = (d2, i, t);
            }
        }
        let n = self.cfg.route_points;
        let ds = self.cfg.route_length / (n - 1) as f64;
        let lerp_pose = |i: usize, t: f64| -> Pose2 {
            let a = frames[i].ego;
            let Some(b) = frames.get(i + 1).map(|f| f.ego) else {
                return a;
            };
            Pose2::new(
                a.x + (b.x - a.x) * t,
                a.y + (b.y - a.y) * t,
                a.yaw + wrap_angle(b.yaw - a.yaw) * t,
            )
        };
        let (_, mut seg, mut t) = best;
        let mut j = 0usize;
        let mut walked = 0.0f64;
        // Distance still to walk to the next sample.
        let mut next = 0.0f64;
        loop {
            if j >= n {
                break;
            }
            if seg + 1 >= frames.len() {
                if j == 0 {
                    let p = here.relative(&lerp_pose(seg, t));
                    self.write_point(slot, 0, &p, &OTHER_NORM);
                }
                break;
            }
            let (a, b) = (frames[seg].ego.position(), frames[seg + 1].ego.position());
            let len = (b - a).norm();
            let left = len * (1.0 - t);
            if next <= left + 1e-12 || len == 0.0 && next == 0.0 {
                t = if len > 0.0 { t + next / len } else { t };
                walked += next;
                let p = here.relative(&lerp_pose(seg, t.min(1.0)));
                self.write_point(slot, j, &p, &OTHER_NORM);
                j += 1;
                next = ds;
                if walked + ds > self.cfg.route_length + 1e-9 {
                    break;
                }
            } else {
                next -= left;
                seg += 1;
                t = 0.0;
            }
        }
    }

    /// The model inputs of exactly `views` (what was accumulated before is dropped).
    pub fn pack_views(
        &mut self,
        views: &[StepView<'_>],
        device: &Device,
    ) -> Result<ModelInputs, Error> {
        self.clear();
        for v in views {
            self.push(v);
        }
        self.pack(device)
    }

    /// Packs the accumulated instances into model inputs on `device`.
    pub fn pack(&mut self, device: &Device) -> Result<ModelInputs, Error> {
        let (slots, points) = (self.slots, self.points);
        let total = self.instances * slots;
        // Counting sort of the valid elements by point count, longest first, slot order within.
        let mut hist = [0usize; 66];
        for &c in &self.counts {
            if c > 0 {
                hist[c as usize] += 1;
            }
        }
        let mut start = [0usize; 66];
        let mut acc = 0;
        for c in (1..=points).rev() {
            start[c] = acc;
            acc += hist[c];
        }
        let e_count = acc;
        self.order.clear();
        self.order.resize(e_count, 0);
        self.slot_row.clear();
        self.slot_row.resize(total, e_count as u32);
        self.elem_type.clear();
        self.elem_type.resize(e_count, 0);
        for (slot, &c) in self.counts.iter().enumerate() {
            if c > 0 {
                let e = start[c as usize];
                start[c as usize] += 1;
                self.order[e] = slot as u32;
                self.slot_row[slot] = e as u32;
                self.elem_type[e] = self.types[slot] as u32;
            }
        }
        let mut levels = Vec::with_capacity(points);
        for p in 0..points {
            // Elements are sorted by count descending: those with more than p points are a prefix.
            let c = self
                .order
                .partition_point(|&slot| self.counts[slot as usize] as usize > p);
            if c == 0 {
                break;
            }
            levels.push(c);
        }
        let n_rows: usize = levels.iter().sum();
        self.rows.clear();
        self.rows.reserve(n_rows * 3);
        self.row_point.clear();
        self.row_point.reserve(n_rows);
        self.row_elem.clear();
        self.row_elem.reserve(n_rows);
        for (p, &c) in levels.iter().enumerate() {
            self.row_elem.extend(0..c as u32);
            for &slot in &self.order[..c] {
                let o = (slot as usize * points + p) * 3;
                self.rows.extend_from_slice(&self.feats[o..o + 3]);
                self.row_point
                    .push(self.orig[slot as usize * points + p] as u32);
            }
        }
        self.ego_row.clear();
        self.ego_row
            .extend((0..self.instances).map(|b| self.slot_row[b * slots]));
        self.bias.clear();
        self.bias.extend(
            self.counts
                .iter()
                .map(|&c| if c > 0 { 0.0 } else { MASKED }),
        );
        let b = self.instances;
        Ok(ModelInputs {
            batch: b,
            slots,
            rows: Tensor::from_slice(&self.rows, (n_rows, 3), device)?,
            row_point: Tensor::from_slice(&self.row_point, n_rows, device)?,
            row_elem: Tensor::from_slice(&self.row_elem, n_rows, device)?,
            levels,
            elem_type: Tensor::from_slice(&self.elem_type, e_count, device)?,
            slot_row: Tensor::from_slice(&self.slot_row, total, device)?,
            ego_row: Tensor::from_slice(&self.ego_row, b, device)?,
            attn_bias: Tensor::from_slice(&self.bias, (b, slots, 1), device)?,
        })
    }
}
