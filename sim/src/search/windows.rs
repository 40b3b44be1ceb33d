//! The exhaustive search of many windows in one process: the loop behind `drfsearch critical`.
//!
//! Each window is cut from its scene, gets its DRF agents ([`select_agents`]) and has all its
//! 2^M combinations unrolled by one [`run_shard`] call over `0..2^M` (batched by
//! [`SearchConfig::batch`], so a neural policy runs one forward pass per step for a whole
//! batch). Windows run in parallel on a thread pool with one policy replica per thread: a
//! frozen neural policy serialises concurrent calls on its feature buffers, so sharing one
//! replica would leave the other threads waiting. Every window's outcome is what
//! [`super::exhaustive`] gives for it (same agents, same critical combination and result,
//! bit for bit), whatever the thread count.
//!
//! Only the critical combination's full result is kept per window (plus counts), so thousands
//! of windows stay small in memory.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{
    CombinationResult, SearchConfig, SearchError, SelectionError, critical_pick, run_shard,
    select_agents,
};
use crate::augment::CriticalPick;
use crate::ids::TrackId;
use crate::rollout::EgoPolicy;
use crate::scenario::{Scenario, ScenarioConfig, ScenarioError};
use crate::scene::Scene;

/// One window to search: a scene and where in it the window lies.
#[derive(Debug, Clone, Copy)]
pub struct WindowSpec<'a> {
    pub scene: &'a Scene,
    /// Start frame, steps, history and future of the window.
    pub window: ScenarioConfig,
}

/// What searching one window gave.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowOutcome {
    /// Dataset index of the window's scene.
    pub scene: usize,
    /// Scene-local frame index of step 0.
    pub start_frame: usize,
    pub steps: usize,
    #[serde(flatten)]
    pub result: WindowResult,
}

/// A searched or a skipped window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum WindowResult {
    Searched(Box<WindowSearch>),
    /// Fewer candidate agents than M (without `allow_fewer`), or none at all.
    Skipped {
        found: usize,
        wanted: usize,
    },
}

/// The search of one window, reduced to its critical combination.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowSearch {
    /// The DRF agents, nearest first: bit i of a combination belongs to `agents[i]`.
    pub agents: Vec<TrackId>,
    /// 2^M.
    pub combinations: u64,
    /// Combinations whose unroll had at least one accident.
    pub with_accidents: u64,
    /// The critical combination (argmin J, ties to the lowest index) with its terms and
    /// metrics.
    pub critical: CombinationResult,
}

impl WindowOutcome {
    /// The window's critical pick (its agents filled in), when it was searched.
    pub fn pick(&self) -> Option<CriticalPick> {
        match &self.result {
            WindowResult::Searched(s) => Some(CriticalPick {
                scene: self.scene,
                start_frame: self.start_frame,
                steps: self.steps,
                agents: s.agents.clone(),
                m: None,
                combination: s.critical.index,
            }),
            WindowResult::Skipped { .. } => None,
        }
    }

    pub fn searched(&self) -> Option<&WindowSearch> {
        match &self.result {
            WindowResult::Searched(s) => Some(s),
            WindowResult::Skipped { .. } => None,
        }
    }
}

/// Why a multi-window search stopped.
#[derive(Debug, thiserror::Error)]
pub enum WindowsError {
    #[error("scene {scene}, window from frame {start}: {cause}")]
    Window {
        scene: usize,
        start: usize,
        cause: ScenarioError,
    },
    #[error("scene {scene}, window from frame {start}: {cause}")]
    Search {
        scene: usize,
        start: usize,
        cause: SearchError,
    },
    #[error("agents: {0}")]
    Selection(SelectionError),
    #[error("at least one policy replica (one per thread) is needed")]
    NoPolicy,
    #[error("building the thread pool: {0}")]
    ThreadPool(String),
}

// By hand rather than `#[from]`, which would also make the error its `source()`: the
// message already states it.
impl From<SelectionError> for WindowsError {
    fn from(e: SelectionError) -> Self {
        Self::Selection(e)
    }
}

/// Searches every window exhaustively, on one thread per entry of `policies` (replicas of the
/// same policy: thread k unrolls with `policies[k]`), and calls `on_window` as each window
/// finishes (in completion order; the returned outcomes are in `windows` order). Windows with
/// fewer candidate agents than `cfg.selection.agents` are skipped unless
/// `cfg.selection.allow_fewer`, and windows with no candidate at all always are.
pub fn search_windows(
    windows: &[WindowSpec<'_>],
    cfg: &SearchConfig,
    policies: &[&dyn EgoPolicy],
    on_window: &(dyn Fn(&WindowOutcome) + Sync),
) -> Result<Vec<WindowOutcome>, WindowsError> {
    if policies.is_empty() {
        return Err(WindowsError::NoPolicy);
    }
    cfg.selection.validate()?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(policies.len())
        .build()
        .map_err(|e| WindowsError::ThreadPool(e.to_string()))?;
    pool.install(|| {
        windows
            .par_iter()
            .map(|w| {
                let k = rayon::current_thread_index().unwrap_or(0) % policies.len();
                let out = search_window(w, cfg, policies[k])?;
                on_window(&out);
                Ok(out)
            })
            .collect()
    })
}

/// Searches one window on the calling thread.
pub fn search_window(
    w: &WindowSpec<'_>,
    cfg: &SearchConfig,
    policy: &dyn EgoPolicy,
) -> Result<WindowOutcome, WindowsError> {
    let (scene, start) = (w.scene.index, w.window.start_frame);
    let sc = Scenario::from_scene(w.scene, &w.window).map_err(|source| WindowsError::Window {
        scene,
        start,
        cause: source,
    })?;
    let outcome = |result| WindowOutcome {
        scene,
        start_frame: start,
        steps: sc.steps,
        result,
    };
    let wanted = cfg.selection.agents;
    let agents = match select_agents(&sc, &cfg.selection) {
        Ok(a) if a.is_empty() && wanted > 0 => {
            return Ok(outcome(WindowResult::Skipped { found: 0, wanted }));
        }
        Ok(a) => a,
        Err(SelectionError::NotEnoughAgents { found, wanted, .. }) => {
            return Ok(outcome(WindowResult::Skipped { found, wanted }));
        }
        Err(e) => return Err(e.into()),
    };
    let total = super::combination_count(agents.len()).map_err(|source| WindowsError::Search {
        scene,
        start,
        cause: source,
    })?;
    let mut results =
        run_shard(&sc, &agents, cfg, policy, 0..total).map_err(|source| WindowsError::Search {
            scene,
            start,
            cause: source,
        })?;
    let critical = critical_pick(&results).unwrap_or(0);
    let with_accidents = results.iter().filter(|r| r.terms.accidents > 0).count() as u64;
    let critical = results.swap_remove(critical as usize);
    Ok(outcome(WindowResult::Searched(Box::new(WindowSearch {
        agents,
        combinations: total,
        with_accidents,
        critical,
    }))))
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use super::*;
    use crate::rollout::ScriptedEgo;
    use crate::search::{SelectionConfig, exhaustive};
    use crate::synth::{SynthConfig, generate_scene};

    fn synth_scene(index: usize) -> Scene {
        let cfg = SynthConfig {
            num_scenes: 4,
            seed: 3,
            frames_per_scene: 90,
            ..SynthConfig::default()
        };
        let c = generate_scene(&cfg, index).expect("synth scene");
        Scene::from_records(index, &c.scenes[0], &c.frames, &c.agents, 0).expect("scene")
    }

    fn window(start_frame: usize) -> ScenarioConfig {
        ScenarioConfig {
            start_frame,
            steps: 20,
            history: 3,
            future: 10,
        }
    }

    /// Every window's outcome equals `exhaustive` on the same window, for 1 and 2 threads, and
    /// `on_window` sees every window once.
    #[test]
    fn windows_equal_per_window_exhaustive() {
        let scenes = [synth_scene(0), synth_scene(1)];
        let specs: Vec<WindowSpec<'_>> = scenes
            .iter()
            .flat_map(|s| {
                [3, 30, 55].map(|f| WindowSpec {
                    scene: s,
                    window: window(f),
                })
            })
            .collect();
        let cfg = SearchConfig {
            selection: SelectionConfig {
                agents: 3,
                allow_fewer: true,
                ..SelectionConfig::default()
            },
            batch: 3,
            ..SearchConfig::default()
        };
        let ego = ScriptedEgo::Advance(1.2);
        let seen = AtomicUsize::new(0);
        let one = search_windows(&specs, &cfg, &[&ego], &|_| {
            seen.fetch_add(1, Ordering::Relaxed);
        })
        .expect("search");
        assert_eq!(seen.load(Ordering::Relaxed), specs.len());
        let two = search_windows(&specs, &cfg, &[&ego, &ego], &|_| ()).expect("search");
        assert_eq!(one, two);
        let mut searched = 0;
        for (w, out) in specs.iter().zip(&one) {
            assert_eq!(
                (out.scene, out.start_frame),
                (w.scene.index, w.window.start_frame)
            );
            let sc = Scenario::from_scene(w.scene, &w.window).expect("window");
            let full = exhaustive(&sc, &ego, &cfg, 1).expect("exhaustive");
            if full.agents.is_empty() {
                assert!(out.searched().is_none());
                continue;
            }
            searched += 1;
            let s = out.searched().expect("searched");
            assert_eq!(s.agents, full.agents);
            assert_eq!(s.combinations, full.results.len() as u64);
            assert_eq!(&s.critical, full.critical_result());
            assert_eq!(
                s.with_accidents,
                full.results
                    .iter()
                    .filter(|r| r.terms.accidents > 0)
                    .count() as u64
            );
            let pick = out.pick().expect("pick");
            assert_eq!(pick.combination, full.critical);
            assert_eq!(pick.agents, full.agents);
        }
        assert!(searched >= 4, "only {searched} windows had DRF candidates");
    }

    #[test]
    fn windows_without_enough_agents_are_skipped() {
        let scene = synth_scene(0);
        let specs = [WindowSpec {
            scene: &scene,
            window: window(10),
        }];
        let mut cfg = SearchConfig::default();
        cfg.selection.radius = 0.01;
        let out = search_windows(&specs, &cfg, &[&ScriptedEgo::Replay], &|_| ()).expect("search");
        assert_eq!(
            out[0].result,
            WindowResult::Skipped {
                found: 0,
                wanted: 6
            }
        );
        assert!(out[0].pick().is_none());
        cfg.selection.allow_fewer = true;
        let out = search_windows(&specs, &cfg, &[&ScriptedEgo::Replay], &|_| ()).expect("search");
        assert_eq!(
            out[0].result,
            WindowResult::Skipped {
                found: 0,
                wanted: 6
            }
        );
        let bad = [WindowSpec {
            scene: &scene,
            window: window(85),
        }];
        let e = search_windows(&bad, &cfg, &[&ScriptedEgo::Replay], &|_| ()).expect_err("cut");
        assert!(e.to_string().contains("window from frame 85"), "{e}");
    }
}

/// Where a search's windows start in each scene.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Starts {
    /// A window every this many frames, from frame `min_history` on.
    Every(usize),
    /// These start frames in every scene.
    List(Vec<usize>),
}

/// Which windows of a dataset's scenes `drfsearch critical` searches: where they start, how
/// long they are and what they keep around them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WindowPlan {
    pub starts: Starts,
    /// Simulated steps per window.
    pub steps: usize,
    /// Logged frames the scene must have before a window's start.
    pub min_history: usize,
    /// Logged frames the window keeps before its start, and after its last step.
    pub history: usize,
    pub future: usize,
    /// At most this many windows, in scene then start order (0 = all).
    pub max_windows: usize,
}

impl WindowPlan {
    /// The start frames of a scene's windows, and how many listed starts it is too short for.
    pub fn starts_in(&self, scene: &Scene) -> (Vec<usize>, usize) {
        let frames = scene.frames.len();
        let fits = |s: usize| s >= self.min_history && s + self.steps + self.future < frames;
        match &self.starts {
            Starts::List(all) => {
                let ok: Vec<usize> = all.iter().copied().filter(|&s| fits(s)).collect();
                let bad = all.len() - ok.len();
                (ok, bad)
            }
            Starts::Every(every) => {
                let ok = (self.min_history..frames)
                    .step_by((*every).max(1))
                    .filter(|&s| fits(s))
                    .collect();
                (ok, 0)
            }
        }
    }

    /// Every window of `scenes`, and how many listed starts the scenes were too short for.
    pub fn specs<'a>(&self, scenes: &'a [Scene]) -> (Vec<WindowSpec<'a>>, usize) {
        let mut specs = Vec::new();
        let mut out_of_scene = 0;
        for scene in scenes {
            let (starts, bad) = self.starts_in(scene);
            out_of_scene += bad;
            specs.extend(starts.into_iter().map(|start_frame| WindowSpec {
                scene,
                window: ScenarioConfig {
                    start_frame,
                    steps: self.steps,
                    history: self.history,
                    future: self.future,
                },
            }));
        }
        if self.max_windows > 0 {
            specs.truncate(self.max_windows);
        }
        (specs, out_of_scene)
    }
}

#[cfg(test)]
mod plan_tests {
    use super::{Starts, WindowPlan};
    use crate::scene::Scene;

    fn scene(frames: usize) -> Scene {
        Scene {
            index: 0,
            host: String::new(),
            frames: (0..frames)
                .map(|t| crate::scene::LoggedFrame {
                    frame_index: t,
                    timestamp_ns: t as i64 * 100_000_000,
                    ego: Default::default(),
                    ego_speed: 0.0,
                    agents: Vec::new(),
                })
                .collect(),
        }
    }

    fn plan(starts: Starts, steps: usize) -> WindowPlan {
        WindowPlan {
            starts,
            steps,
            min_history: 3,
            history: 3,
            future: 10,
            max_windows: 0,
        }
    }

    /// Windows need `min_history` frames before the start and `steps + future` after it.
    #[test]
    fn starts_fit_history_and_future() {
        let s = scene(100);
        assert_eq!(
            plan(Starts::Every(20), 40).starts_in(&s),
            (vec![3, 23, 43], 0)
        );
        assert_eq!(
            plan(Starts::Every(20), 20).starts_in(&s).0,
            vec![3, 23, 43, 63]
        );
        let list = plan(Starts::List(vec![0, 2, 3, 4, 49, 50]), 40);
        assert_eq!(list.starts_in(&s), (vec![3, 4, 49], 3));
    }
}
