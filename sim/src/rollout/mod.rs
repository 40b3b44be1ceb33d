//! The closed-loop rollout engine.
//!
//! A batch of instances (a scenario plus the traffic model that drives some of its agents) is
//! stepped in lockstep: at every step the engine shows the policy one [`StepView`] per live
//! instance and gets one [`EgoAction`] each (one batched forward pass for a neural policy), lets
//! each traffic model move its agents from the same state, and advances. Agents that no model
//! controls replay their log. The engine records the ego's poses and the controlled agents'
//! states; everything else about the unroll can be read back from the scenario, which is what
//! [`crate::metrics`] does.
//!
//! Updates are simultaneous: both the ego and the agents see the state at step `t` when they
//! decide step `t + 1`, so the order of instances or agents never changes a result.

pub mod policy;
pub mod traffic;

pub use policy::{EgoAction, EgoPolicy, PlanTiming, PolicyError, ScriptedEgo};
pub use traffic::{LogReplay, TrafficModel};

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::DT;
use crate::geometry::Pose2;
use crate::ids::TrackId;
use crate::scenario::Scenario;
use crate::scene::AgentState;

/// What a policy or traffic model sees of one instance at one step.
#[derive(Debug, Clone, Copy)]
pub struct StepView<'a> {
    pub scenario: &'a Scenario,
    /// The current step, `0..steps`.
    pub step: usize,
    /// Simulated ego poses for steps `0..=step`.
    pub ego: &'a [Pose2],
    /// Every agent at this step in dataset order, controlled ones at their simulated state.
    pub agents: &'a [AgentState],
    /// Tracks whose states are simulated.
    pub controlled: &'a [TrackId],
    /// Simulated states of the controlled tracks for steps `0..=step`, `controlled.len()` per
    /// step.
    controlled_history: &'a [AgentState],
    /// Which world this is: views with equal ids at a step see the same bits in everything
    /// above (see [`WorldId`]).
    pub world: WorldId,
}

/// Names one distinct world at one step of one unroll: two views with the same id show the
/// same scenario, step, ego poses and controlled agents' histories, bit for bit, and no two
/// different worlds of any unroll share an id. A traffic model may therefore reuse a decision
/// it made for one view for every view of the same id (`DrfTraffic::sharing_decisions`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct WorldId {
    /// The unroll (a process-wide counter).
    pub unroll: u64,
    pub step: usize,
    /// The instance planned for this world (the lowest of its group).
    pub instance: usize,
}

impl WorldId {
    fn next_unroll() -> u64 {
        static UNROLLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        UNROLLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    }
}

impl<'a> StepView<'a> {
    /// The ego's current pose.
    #[inline]
    pub fn ego_pose(&self) -> Pose2 {
        self.ego[self.step]
    }

    /// The ego's pose `k` steps ago; before step 0 the logged history (clamped to what the
    /// scenario kept).
    pub fn ego_past(&self, k: usize) -> Pose2 {
        let t = self.step as isize - k as isize;
        if t >= 0 {
            self.ego[t as usize]
        } else {
            self.scenario.logged_ego(t)
        }
    }

    /// The ego's current speed (m/s) from its last displacement; at step 0 the logged speed.
    pub fn ego_speed(&self) -> f64 {
        if self.step == 0 {
            self.scenario.frame(0).ego_speed
        } else {
            (self.ego[self.step].position() - self.ego[self.step - 1].position()).norm() / DT
        }
    }

    /// Visits every agent present `k` steps ago, in dataset order, controlled tracks at their
    /// simulated states. Before step 0 everything is logged. Nothing is visited when the
    /// scenario did not keep that frame.
    pub fn for_each_agent_past(&self, k: usize, mut f: impl FnMut(&AgentState)) {
        if k == 0 {
            self.agents.iter().for_each(f);
            return;
        }
        let t = self.step as isize - k as isize;
        let Some(frame) = self.scenario.logged(t) else {
            return;
        };
        if t < 0 || self.controlled.is_empty() {
            frame.agents.iter().for_each(f);
            return;
        }
        let m = self.controlled.len();
        let sim = &self.controlled_history[t as usize * m..(t as usize + 1) * m];
        for_each_merged(&frame.agents, self.controlled, sim, |a, _| f(a));
    }
}

/// Visits the agents of a logged frame in dataset order with the controlled tracks at their
/// simulated states (`sim[i]` is the state of `controlled[i]`), then any controlled track the
/// frame lacks. The one place that decides what "every agent at this step" means.
fn for_each_merged(
    logged: &[AgentState],
    controlled: &[TrackId],
    sim: &[AgentState],
    mut f: impl FnMut(&AgentState, bool),
) {
    if controlled.is_empty() {
        logged.iter().for_each(|a| f(a, false));
        return;
    }
    let mut found = 0;
    for a in logged {
        match controlled.iter().position(|id| *id == a.track_id) {
            Some(i) => {
                found += 1;
                f(&sim[i], true)
            }
            None => f(a, false),
        }
    }
    // Selection only controls tracks present in every frame, so this is the rare path.
    if found < controlled.len() {
        for (id, s) in controlled.iter().zip(sim) {
            if !logged.iter().any(|a| a.track_id == *id) {
                f(s, true);
            }
        }
    }
}

/// One instance of a batch: a scenario and the model that drives its non-replayed agents.
pub struct Instance<'a> {
    pub scenario: &'a Scenario,
    pub traffic: Box<dyn TrafficModel + 'a>,
}

impl std::fmt::Debug for Instance<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Instance")
            .field("scene", &self.scenario.scene_index)
            .field("start_frame", &self.scenario.start_frame)
            .field("controlled", &self.traffic.controlled())
            .finish()
    }
}

impl<'a> Instance<'a> {
    pub fn new(scenario: &'a Scenario, traffic: impl TrafficModel + 'a) -> Self {
        Self {
            scenario,
            traffic: Box::new(traffic),
        }
    }

    /// The scenario with every agent replaying its log.
    pub fn log_replay(scenario: &'a Scenario) -> Self {
        Self::new(scenario, LogReplay)
    }
}

/// The record of one unroll.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    pub scene_index: usize,
    pub start_frame: usize,
    pub steps: usize,
    /// Ego poses for steps `0..=steps` (step 0 is the logged start pose).
    pub ego: Vec<Pose2>,
    /// Tracks whose states were simulated.
    pub controlled: Vec<TrackId>,
    /// Their states, `controlled.len()` per step for steps `0..=steps`.
    pub controlled_states: Vec<AgentState>,
}

impl Rollout {
    /// The controlled agents' states at step `t`.
    pub fn controlled_at(&self, t: usize) -> &[AgentState] {
        let m = self.controlled.len();
        &self.controlled_states[t * m..(t + 1) * m]
    }

    /// Visits every agent at step `t` in dataset order, controlled tracks at their simulated
    /// states (tracks missing from the logged frame are visited last).
    pub fn for_each_agent(&self, scenario: &Scenario, t: usize, f: impl FnMut(&AgentState, bool)) {
        for_each_merged(
            &scenario.frame(t).agents,
            &self.controlled,
            self.controlled_at(t),
            f,
        );
    }
}

/// Why an unroll could not run.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("scene {scene}: controlled track {track} is not in the start frame {frame}")]
    MissingTrack {
        scene: usize,
        frame: usize,
        track: TrackId,
    },
    #[error("scene {scene}: the ego policy produced a non-finite pose at step {step}")]
    NonFiniteEgo { scene: usize, step: usize },
    #[error("the unroll was cancelled at step {step}")]
    Cancelled { step: usize },
}

/// How far a running unroll has got, shared with whoever watches it from another thread (a
/// worker's heartbeats report it), and a way to stop it between two steps.
///
/// Counting is one relaxed atomic add per step of the whole batch, so watching costs the
/// unroll nothing measurable; the count is the instance steps simulated so far (each
/// instance's steps, summed: 2^M x steps for a whole search when it ends).
#[derive(Debug, Default)]
pub struct Progress {
    instance_steps: AtomicU64,
    cancelled: AtomicBool,
}

impl Progress {
    pub fn new() -> Self {
        Self::default()
    }

    /// Instance steps simulated so far, over every unroll that reported here.
    pub fn instance_steps(&self) -> u64 {
        self.instance_steps.load(Ordering::Relaxed)
    }

    /// Asks the unrolls watched by this to stop before their next step
    /// ([`RolloutError::Cancelled`]).
    pub fn cancel(&self) {
        self.cancelled.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelled(&self) -> bool {
        self.cancelled.load(Ordering::Relaxed)
    }

    fn add(&self, steps: u64) {
        self.instance_steps.fetch_add(steps, Ordering::Relaxed);
    }
}

/// Whether the engine unrolls instances whose worlds are bitwise identical once.
///
/// Combinations of one scenario start from the same world and stay in it until some DRF
/// agent's behaviour first makes a difference (and for good when an agent's behaviour never
/// matters in the window). Everything the policy sees at a step (the ego's poses so far, every
/// controlled agent's states so far, the scenario and the step) is then the same bits for all
/// of them, and a policy plans from nothing else ([`EgoPolicy::plan`] takes `&self`), so one
/// planned row serves the whole group. Each member still steps its own traffic model, whose
/// parameters differ, and a group splits the moment its members' next states differ in any
/// bit. The results are therefore bit for bit those of unrolling every instance alone, which
/// the tests check for scripted, replay and IL egos.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sharing {
    /// Plan every instance at every step.
    Off,
    /// Plan one representative of each group of identical worlds.
    #[default]
    Exact,
}

/// What one unroll did and where its time went (thread time, summed over calls).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UnrollProfile {
    /// Instance steps simulated: each instance's steps, summed (2^M x steps for a search).
    pub instance_steps: u64,
    /// Distinct worlds planned and stepped: the rows the policy was asked for. Equal to
    /// `instance_steps` without sharing.
    pub worlds_stepped: u64,
    /// Batched policy calls (one per step).
    pub policy_calls: u64,
    /// Seconds inside the policy's `plan`.
    pub plan_s: f64,
    /// Of `plan_s`: building the policy's inputs, where the policy reports it.
    pub features_s: f64,
    /// Of `plan_s`: forward passes, where the policy reports them.
    pub forward_s: f64,
    /// Seconds in the traffic models (DRF agents).
    pub traffic_s: f64,
    /// Seconds in the engine itself: merging frames, grouping, bookkeeping.
    pub engine_s: f64,
}

impl UnrollProfile {
    /// Adds `other`'s counts and times to these.
    pub fn add(&mut self, other: &UnrollProfile) {
        self.instance_steps += other.instance_steps;
        self.worlds_stepped += other.worlds_stepped;
        self.policy_calls += other.policy_calls;
        self.plan_s += other.plan_s;
        self.features_s += other.features_s;
        self.forward_s += other.forward_s;
        self.traffic_s += other.traffic_s;
        self.engine_s += other.engine_s;
    }
}

/// Which instances shared their world, frame by frame: `at(t, i)` is the first instance of the
/// group `i` was in with frames `0..=t` (after an instance's last step, its last group).
/// Instances with equal entries at frame `t` have the same bits in frames `0..=t`, so anything
/// computed from those frames (a collision check, the ego's risk) is computed once per world.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Worlds {
    instances: usize,
    /// `frames * instances` entries, frame-major.
    firsts: Vec<u32>,
}

impl Worlds {
    /// Every instance alone (what an unroll without sharing records).
    pub fn alone(instances: usize, frames: usize) -> Self {
        Self {
            instances,
            firsts: (0..frames).flat_map(|_| 0..instances as u32).collect(),
        }
    }

    /// The first instance of the world `i` was in at frame `t`.
    pub fn at(&self, t: usize, i: usize) -> usize {
        let frames = self.firsts.len() / self.instances.max(1);
        self.firsts[t.min(frames.saturating_sub(1)) * self.instances + i] as usize
    }

    /// Distinct worlds at frame `t`.
    pub fn count(&self, t: usize) -> usize {
        let row = &self.firsts[t * self.instances..(t + 1) * self.instances];
        row.iter()
            .enumerate()
            .filter(|&(i, &w)| w as usize == i)
            .count()
    }

    fn record(&mut self, groups: &[Group]) {
        let base = self.firsts.len();
        self.firsts.resize(base + self.instances, 0);
        for g in groups {
            for &i in g {
                self.firsts[base + i] = g[0] as u32;
            }
        }
    }
}

/// What [`unroll_with`] returns.
#[derive(Debug, Clone)]
pub struct Unrolled {
    /// One per instance, in input order.
    pub rollouts: Vec<Rollout>,
    /// Which instances shared their world at each frame.
    pub worlds: Worlds,
    pub profile: UnrollProfile,
}

/// Per-instance working state of the engine.
struct Live {
    ego: Vec<Pose2>,
    controlled: Vec<TrackId>,
    history: Vec<AgentState>,
    merged: Vec<AgentState>,
}

/// Bitwise equality of two agent states (`==` would call -0.0 and 0.0 equal, and a NaN
/// unequal to itself).
fn same_bits(a: &AgentState, b: &AgentState) -> bool {
    a.track_id == b.track_id
        && a.position.x.to_bits() == b.position.x.to_bits()
        && a.position.y.to_bits() == b.position.y.to_bits()
        && a.yaw.to_bits() == b.yaw.to_bits()
        && a.speed.to_bits() == b.speed.to_bits()
        && a.length.to_bits() == b.length.to_bits()
        && a.width.to_bits() == b.width.to_bits()
        && a.class == b.class
        && a.p_car.to_bits() == b.p_car.to_bits()
}

/// A cheap fingerprint of a slice of agent states (equal bits give equal fingerprints), so
/// splitting a group compares full states only between likely equals.
fn fingerprint(states: &[AgentState]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut mix = |v: u64| {
        h = (h ^ v).wrapping_mul(0x0000_0100_0000_01b3).rotate_left(29);
    };
    for s in states {
        mix(s.position.x.to_bits());
        mix(s.position.y.to_bits());
        mix(s.yaw.to_bits());
        mix(s.speed.to_bits());
    }
    h
}

/// The instances that share one world; the first is the one planned.
type Group = Vec<usize>;

/// The initial groups: with sharing, instances of the same scenario (the same object) that
/// control the same tracks start in the same world; without, every instance is alone.
fn initial_groups(instances: &[Instance<'_>], live: &[Live], sharing: Sharing) -> Vec<Group> {
    let mut groups: Vec<Group> = Vec::new();
    for i in 0..instances.len() {
        let joins = match sharing {
            Sharing::Off => None,
            Sharing::Exact => groups.iter().position(|g| {
                let r = g[0];
                std::ptr::eq(instances[r].scenario, instances[i].scenario)
                    && live[r].controlled == live[i].controlled
            }),
        };
        match joins {
            Some(g) => groups[g].push(i),
            None => groups.push(vec![i]),
        }
    }
    groups
}

/// Splits `group` by its members' next controlled states (bit for bit), appending the parts to
/// `out`. Members keep their order, so the first of each part is its lowest instance.
fn split(group: Group, nexts: &[Vec<AgentState>], out: &mut Vec<Group>) {
    if group.len() == 1 {
        out.push(group);
        return;
    }
    let first = out.len();
    let mut prints: Vec<u64> = Vec::new();
    for i in group {
        let f = fingerprint(&nexts[i]);
        let part = prints.iter().zip(&out[first..]).position(|(&p, g)| {
            p == f
                && nexts[g[0]].len() == nexts[i].len()
                && nexts[g[0]]
                    .iter()
                    .zip(&nexts[i])
                    .all(|(a, b)| same_bits(a, b))
        });
        match part {
            Some(k) => out[first + k].push(i),
            None => {
                prints.push(f);
                out.push(vec![i]);
            }
        }
    }
}

/// Unrolls every instance to the end of its scenario against `policy`, in lockstep, and
/// returns one [`Rollout`] per instance in input order. Every instance is planned at every
/// step: [`unroll_with`] shares identical worlds.
pub fn unroll(
    instances: &mut [Instance<'_>],
    policy: &dyn EgoPolicy,
) -> Result<Vec<Rollout>, RolloutError> {
    Ok(unroll_with(instances, policy, Sharing::Off)?.rollouts)
}

/// [`unroll`] with a choice of [`Sharing`], and what the unroll did. The rollouts are the same
/// bits whatever `sharing` is.
pub fn unroll_with(
    instances: &mut [Instance<'_>],
    policy: &dyn EgoPolicy,
    sharing: Sharing,
) -> Result<Unrolled, RolloutError> {
    unroll_watched(instances, policy, sharing, &Progress::new())
}

/// [`unroll_with`], counting its steps into `progress` as it goes and stopping before the next
/// step once `progress` is cancelled.
pub fn unroll_watched(
    instances: &mut [Instance<'_>],
    policy: &dyn EgoPolicy,
    sharing: Sharing,
    progress: &Progress,
) -> Result<Unrolled, RolloutError> {
    use std::time::Instant;
    let began = Instant::now();
    let unroll_id = WorldId::next_unroll();
    let mut profile = UnrollProfile::default();
    let mut live = Vec::with_capacity(instances.len());
    for inst in instances.iter() {
        let sc = inst.scenario;
        let controlled = inst.traffic.controlled().to_vec();
        let start = sc.frame(0);
        let mut history = Vec::with_capacity((sc.steps + 1) * controlled.len());
        for id in &controlled {
            let a = start.agents.iter().find(|a| a.track_id == *id).ok_or(
                RolloutError::MissingTrack {
                    scene: sc.scene_index,
                    frame: sc.start_frame,
                    track: *id,
                },
            )?;
            history.push(*a);
        }
        let mut ego = Vec::with_capacity(sc.steps + 1);
        ego.push(start.ego);
        live.push(Live {
            ego,
            controlled,
            history,
            merged: Vec::new(),
        });
    }
    // Scratch buffers for the controlled agents' next states, reused every step.
    let mut nexts: Vec<Vec<AgentState>> = live
        .iter()
        .map(|l| Vec::with_capacity(l.controlled.len()))
        .collect();
    let max_steps = instances
        .iter()
        .map(|i| i.scenario.steps)
        .max()
        .unwrap_or(0);
    let mut groups = initial_groups(instances, &live, sharing);
    let mut worlds = Worlds {
        instances: instances.len(),
        firsts: Vec::with_capacity((max_steps + 1) * instances.len()),
    };
    let mut next_groups: Vec<Group> = Vec::with_capacity(groups.len());
    let mut actions: Vec<EgoAction> = Vec::with_capacity(groups.len());
    // Indices into `groups` of those still running (all members share a scenario).
    let mut active: Vec<usize> = Vec::with_capacity(groups.len());
    let (mut plan_time, mut traffic_time) = (Duration::ZERO, Duration::ZERO);
    let mut timing = PlanTiming::default();
    for t in 0..max_steps {
        if progress.is_cancelled() {
            return Err(RolloutError::Cancelled { step: t });
        }
        let stepped_before = profile.instance_steps;
        worlds.record(&groups);
        active.clear();
        active.extend((0..groups.len()).filter(|&g| t < instances[groups[g][0]].scenario.steps));
        // Merge the controlled agents' current states into this step's logged frame, once per
        // world.
        for &g in &active {
            let i = groups[g][0];
            let l = &mut live[i];
            let m = l.controlled.len();
            if m == 0 {
                continue;
            }
            let frame = instances[i].scenario.frame(t);
            let Live {
                controlled,
                history,
                merged,
                ..
            } = l;
            merged.clear();
            for_each_merged(
                &frame.agents,
                controlled,
                &history[t * m..(t + 1) * m],
                |a, _| merged.push(*a),
            );
        }
        let views: Vec<StepView<'_>> = active
            .iter()
            .map(|&g| {
                let i = groups[g][0];
                let l = &live[i];
                let sc = instances[i].scenario;
                StepView {
                    scenario: sc,
                    step: t,
                    ego: &l.ego,
                    agents: if l.controlled.is_empty() {
                        &sc.frame(t).agents
                    } else {
                        &l.merged
                    },
                    controlled: &l.controlled,
                    controlled_history: &l.history,
                    world: WorldId {
                        unroll: unroll_id,
                        step: t,
                        instance: i,
                    },
                }
            })
            .collect();
        actions.clear();
        actions.resize(views.len(), EgoAction::Relative(Pose2::default()));
        let planning = Instant::now();
        policy.plan_timed(&views, &mut actions, &mut timing)?;
        plan_time += planning.elapsed();
        profile.policy_calls += 1;
        profile.worlds_stepped += views.len() as u64;
        // Traffic models decide from the same state the policy saw: each member's own model
        // (their parameters differ) from its group's world.
        let stepping = Instant::now();
        for (v, &g) in views.iter().zip(&active) {
            for &i in &groups[g] {
                let l = &live[i];
                let m = l.controlled.len();
                if m > 0 {
                    let cur = &l.history[t * m..(t + 1) * m];
                    let next = &mut nexts[i];
                    next.clear();
                    next.extend_from_slice(cur);
                    instances[i].traffic.step(v, cur, next);
                }
            }
        }
        traffic_time += stepping.elapsed();
        drop(views);
        for (&g, action) in active.iter().zip(&actions) {
            let r = groups[g][0];
            let cur = live[r].ego[t];
            let pose = match action {
                EgoAction::Relative(d) => cur.compose(d),
                EgoAction::Absolute(p) => *p,
            };
            if !pose.is_finite() {
                return Err(RolloutError::NonFiniteEgo {
                    scene: instances[r].scenario.scene_index,
                    step: t,
                });
            }
            for &i in &groups[g] {
                let l = &mut live[i];
                l.ego.push(pose);
                l.history.extend_from_slice(&nexts[i]);
            }
            profile.instance_steps += groups[g].len() as u64;
        }
        // Worlds whose members' next states differ part here; finished groups stay as they are.
        next_groups.clear();
        for (g, group) in groups.drain(..).enumerate() {
            if active.binary_search(&g).is_ok() {
                split(group, &nexts, &mut next_groups);
            } else {
                next_groups.push(group);
            }
        }
        std::mem::swap(&mut groups, &mut next_groups);
        progress.add(profile.instance_steps - stepped_before);
    }
    worlds.record(&groups);
    profile.plan_s = plan_time.as_secs_f64();
    profile.features_s = timing.features.as_secs_f64();
    profile.forward_s = timing.forward.as_secs_f64();
    profile.traffic_s = traffic_time.as_secs_f64();
    profile.engine_s =
        (began.elapsed().as_secs_f64() - profile.plan_s - profile.traffic_s).max(0.0);
    let rollouts = instances
        .iter()
        .zip(live)
        .map(|(inst, l)| Rollout {
            scene_index: inst.scenario.scene_index,
            start_frame: inst.scenario.start_frame,
            steps: inst.scenario.steps,
            ego: l.ego,
            controlled: l.controlled,
            controlled_states: l.history,
        })
        .collect();
    Ok(Unrolled {
        rollouts,
        worlds,
        profile,
    })
}
