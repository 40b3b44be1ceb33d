//! The seed paper's Table 2: policies evaluated on critical scenarios and on their log-replay
//! counterparts, and the windows on which two policies disagree.
//!
//! Every window is a [`CriticalPick`]. Each policy drives the ego twice per window: with every
//! agent replaying its log (the log-replay row) and with the pick's DRF agents under its
//! combination of the default [`BinaryPalette`] while the others replay (the critical row:
//! exactly the unroll the search scored). Unrolls run [`TableConfig::batch`] instances at a
//! time, so a neural policy runs batched forward passes. Per window and row the table keeps one
//! boolean per column with [`Summary`]'s semantics (raw validator view; "interventions" is any
//! l5kit intervention; "at fault" is a collision the ego could have avoided, nuPlan's rule), so
//! a log-replay row counts what Table 1 counts for the same windows; each row also counts its
//! windows per nuPlan collision category.
//!
//! With two policies, [`Comparison`] lists per row pair and column the windows that fail for
//! one policy and not the other, and an exact McNemar test of the difference
//! ([`mcnemar_exact`]).
//!
//! [`Summary`]: drfsearch_sim::metrics::Summary

use std::fmt;
use std::path::{Path, PathBuf};

use drfsearch_sim::augment::{CriticalPick, PickError, ResolvedPick};
use drfsearch_sim::dataset::DatasetError;
use drfsearch_sim::drf::{BinaryPalette, DrfTraffic, DrfTrafficError, ParamsError};
pub use drfsearch_sim::metrics::stats::mcnemar_exact;
use drfsearch_sim::metrics::{self, CategoryCounts, Metrics, MetricsConfig, Validator};
use drfsearch_sim::rollout::{self, EgoPolicy, Instance, RolloutError};
use drfsearch_sim::scene::Scene;
use drfsearch_sim::search::SelectionConfig;
use drfsearch_sim::source::{SceneSource, SourceError};
use drfsearch_sim::zarr::ZarrDataset;
use serde::{Deserialize, Serialize};

/// Logged frames kept before a pick's window: what the search's windows keep
/// ([`drfsearch_sim::scenario::ScenarioConfig::default`]) and all the policy looks back. A
/// DRF agent's speed limit reads every kept frame, so a window with more history is a slightly
/// different scenario.
pub const HISTORY: usize = 3;
/// Logged frames kept after a pick's window (the ego's route looks ahead).
pub const FUTURE: usize = 10;

/// How the table's unrolls run.
#[derive(Debug, Clone, PartialEq)]
pub struct TableConfig {
    /// Behaviours of a clear and a set combination bit (the search's default).
    pub palette: BinaryPalette,
    pub metrics: MetricsConfig,
    /// Instances per batched unroll (one policy call per step for all of them).
    pub batch: usize,
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            palette: BinaryPalette::default(),
            metrics: MetricsConfig::default(),
            batch: 64,
        }
    }
}

/// One window of the table: a pick and its resolved scenario and agents.
#[derive(Debug, Clone, PartialEq)]
pub struct TableWindow {
    pub pick: CriticalPick,
    pub resolved: ResolvedPick,
}

impl TableWindow {
    /// Resolves `pick` against its scene the way the search cut the window: up to `history`
    /// logged frames before it (fewer near the scene start, as the search's windows clamp) and
    /// [`FUTURE`] after.
    pub fn resolve(
        pick: CriticalPick,
        scene: &Scene,
        history: usize,
        selection: &SelectionConfig,
    ) -> Result<TableWindow, PickError> {
        let resolved = pick.resolve(scene, history.min(pick.start_frame), FUTURE, selection)?;
        Ok(TableWindow { pick, resolved })
    }
}

/// Names a window in comparisons: its position in the pick list, scene and start frame
/// (displayed `scene/start`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PickId {
    pub index: usize,
    pub scene: usize,
    pub start_frame: usize,
}

impl fmt::Display for PickId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.scene, self.start_frame)
    }
}

/// The two rows of each policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Setting {
    /// Every agent replays its log.
    LogReplay,
    /// The pick's DRF agents under its combination, the others replaying.
    Critical,
}

impl Setting {
    pub const ALL: [Setting; 2] = [Setting::LogReplay, Setting::Critical];

    pub fn as_str(&self) -> &'static str {
        match self {
            Setting::LogReplay => "log-replay",
            Setting::Critical => "critical",
        }
    }
}

/// The table's columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Column {
    CollisionFront,
    CollisionRear,
    CollisionSide,
    /// Distance-to-reference failure.
    OffRoad,
    AggressiveDriving,
    /// Any l5kit intervention.
    Interventions,
    /// A collision the ego could have avoided (nuPlan's `no_ego_at_fault_collisions`).
    AtFault,
}

impl Column {
    pub const ALL: [Column; 7] = [
        Column::CollisionFront,
        Column::CollisionRear,
        Column::CollisionSide,
        Column::OffRoad,
        Column::AggressiveDriving,
        Column::Interventions,
        Column::AtFault,
    ];

    /// Header label.
    pub fn label(&self) -> &'static str {
        match self {
            Column::CollisionFront => "collisions front",
            Column::CollisionRear => "collisions rear",
            Column::CollisionSide => "collisions side",
            Column::OffRoad => "off-road",
            Column::AggressiveDriving => "aggressive driving",
            Column::Interventions => "interventions",
            Column::AtFault => "at fault",
        }
    }
}

/// One value per column.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PerColumn<T> {
    pub collision_front: T,
    pub collision_rear: T,
    pub collision_side: T,
    pub off_road: T,
    pub aggressive_driving: T,
    pub interventions: T,
    pub at_fault: T,
}

impl<T> PerColumn<T> {
    pub fn get(&self, c: Column) -> &T {
        match c {
            Column::CollisionFront => &self.collision_front,
            Column::CollisionRear => &self.collision_rear,
            Column::CollisionSide => &self.collision_side,
            Column::OffRoad => &self.off_road,
            Column::AggressiveDriving => &self.aggressive_driving,
            Column::Interventions => &self.interventions,
            Column::AtFault => &self.at_fault,
        }
    }

    /// Builds one from a function of the column.
    pub fn from_fn(mut f: impl FnMut(Column) -> T) -> Self {
        PerColumn {
            collision_front: f(Column::CollisionFront),
            collision_rear: f(Column::CollisionRear),
            collision_side: f(Column::CollisionSide),
            off_road: f(Column::OffRoad),
            aggressive_driving: f(Column::AggressiveDriving),
            interventions: f(Column::Interventions),
            at_fault: f(Column::AtFault),
        }
    }
}

/// Which columns one unroll fails.
pub type Flags = PerColumn<bool>;

impl Flags {
    /// The columns of one unroll's metrics, with [`drfsearch_sim::metrics::Summary`]'s
    /// semantics.
    pub fn of(m: &Metrics) -> Flags {
        Flags {
            collision_front: m.fails(Validator::CollisionFront),
            collision_rear: m.fails(Validator::CollisionRear),
            collision_side: m.fails(Validator::CollisionSide),
            off_road: m.fails(Validator::DistanceToReference),
            aggressive_driving: m.aggressive_driving,
            interventions: m.intervention.is_some(),
            at_fault: m.at_fault(),
        }
    }
}

/// One policy's flags on every window, in window order, and its windows per nuPlan collision
/// category.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyOutcomes {
    pub policy: String,
    pub log_replay: Vec<Flags>,
    pub critical: Vec<Flags>,
    pub log_replay_categories: CategoryCounts,
    pub critical_categories: CategoryCounts,
}

impl PolicyOutcomes {
    pub fn flags(&self, s: Setting) -> &[Flags] {
        match s {
            Setting::LogReplay => &self.log_replay,
            Setting::Critical => &self.critical,
        }
    }

    /// Windows with a collision of each nuPlan category in one setting.
    pub fn categories(&self, s: Setting) -> CategoryCounts {
        match s {
            Setting::LogReplay => self.log_replay_categories,
            Setting::Critical => self.critical_categories,
        }
    }

    /// How many windows fail each column in one setting.
    pub fn counts(&self, s: Setting) -> PerColumn<usize> {
        let flags = self.flags(s);
        PerColumn::from_fn(|c| flags.iter().filter(|f| *f.get(c)).count())
    }
}

/// Why the table could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum TableError {
    #[error("palette: {0}")]
    Palette(ParamsError),
    #[error("batch must be at least 1")]
    Batch,
    #[error("pick {index} (scene {scene} frame {start}): {cause}")]
    Drf {
        index: usize,
        scene: usize,
        start: usize,
        cause: DrfTrafficError,
    },
    #[error(transparent)]
    Rollout(#[from] RolloutError),
}

// By hand rather than `#[from]`, which would also make the error its `source()`: the
// message already states it.
impl From<ParamsError> for TableError {
    fn from(e: ParamsError) -> Self {
        Self::Palette(e)
    }
}

/// Unrolls `policy` on every window in both settings, `cfg.batch` instances at a time (the
/// log-replay and critical unrolls of consecutive windows share batches), and flags each.
pub fn evaluate_windows(
    policy: &dyn EgoPolicy,
    windows: &[TableWindow],
    cfg: &TableConfig,
) -> Result<PolicyOutcomes, TableError> {
    evaluate_windows_with(policy, windows, cfg, &mut |_| {})
}

/// [`evaluate_windows`], calling `on_unrolled(n)` after each batch with the number of unrolls
/// it finished (two per window: log replay and critical): for progress reports.
pub fn evaluate_windows_with(
    policy: &dyn EgoPolicy,
    windows: &[TableWindow],
    cfg: &TableConfig,
    on_unrolled: &mut dyn FnMut(usize),
) -> Result<PolicyOutcomes, TableError> {
    if cfg.batch == 0 {
        return Err(TableError::Batch);
    }
    cfg.palette.clear.validate()?;
    cfg.palette.set.validate()?;
    let jobs: Vec<(usize, Setting)> = (0..windows.len())
        .flat_map(|i| Setting::ALL.map(|s| (i, s)))
        .collect();
    let mut out = PolicyOutcomes {
        policy: policy.name(),
        log_replay: Vec::with_capacity(windows.len()),
        critical: Vec::with_capacity(windows.len()),
        log_replay_categories: CategoryCounts::default(),
        critical_categories: CategoryCounts::default(),
    };
    for chunk in jobs.chunks(cfg.batch) {
        let mut instances = Vec::with_capacity(chunk.len());
        for &(i, setting) in chunk {
            let w = &windows[i];
            let sc = &w.resolved.scenario;
            instances.push(match setting {
                Setting::LogReplay => Instance::log_replay(sc),
                Setting::Critical => {
                    let agents = &w.resolved.agents;
                    let params = cfg.palette.assign(w.pick.combination, agents.len());
                    let traffic =
                        DrfTraffic::new(sc, agents, &params).map_err(|source| TableError::Drf {
                            index: i,
                            scene: w.pick.scene,
                            start: w.pick.start_frame,
                            cause: source,
                        })?;
                    Instance::new(sc, traffic)
                }
            });
        }
        let rollouts = rollout::unroll(&mut instances, policy)?;
        for (&(i, setting), r) in chunk.iter().zip(&rollouts) {
            let m = metrics::evaluate(&windows[i].resolved.scenario, r, &cfg.metrics);
            let categories = CategoryCounts::of(&m);
            match setting {
                Setting::LogReplay => {
                    out.log_replay.push(Flags::of(&m));
                    out.log_replay_categories.add(&categories);
                }
                Setting::Critical => {
                    out.critical.push(Flags::of(&m));
                    out.critical_categories.add(&categories);
                }
            }
        }
        on_unrolled(chunk.len());
    }
    Ok(out)
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub setting: Setting,
    pub policy: String,
    pub counts: PerColumn<usize>,
    /// Windows with a collision of each nuPlan category (a window may count in several).
    pub categories: CategoryCounts,
}

impl Row {
    /// `log-replay <policy>` / `critical <policy>`.
    pub fn label(&self) -> String {
        format!("{} {}", self.setting.as_str(), self.policy)
    }
}

/// The windows on which two policies disagree in one column, and the McNemar p-value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Discordance {
    /// Fail for policy A and not for B.
    pub a_only: Vec<PickId>,
    /// Fail for policy B and not for A.
    pub b_only: Vec<PickId>,
    /// Exact two-sided McNemar p-value of `a_only.len()` against `b_only.len()`.
    pub p_value: f64,
}

/// Policy A against policy B in one setting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SettingComparison {
    pub setting: Setting,
    pub columns: PerColumn<Discordance>,
}

/// Policy A against policy B in both settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub a: String,
    pub b: String,
    pub settings: Vec<SettingComparison>,
}

impl Comparison {
    /// Compares two policies' outcomes on the same windows (`ids[i]` names window i).
    pub fn of(ids: &[PickId], a: &PolicyOutcomes, b: &PolicyOutcomes) -> Comparison {
        let settings = Setting::ALL
            .map(|setting| {
                let (fa, fb) = (a.flags(setting), b.flags(setting));
                let columns = PerColumn::from_fn(|c| {
                    let only = |x: &[Flags], y: &[Flags]| -> Vec<PickId> {
                        ids.iter()
                            .zip(x.iter().zip(y))
                            .filter(|(_, (p, q))| *p.get(c) && !*q.get(c))
                            .map(|(id, _)| *id)
                            .collect()
                    };
                    let (a_only, b_only) = (only(fa, fb), only(fb, fa));
                    let p_value = mcnemar_exact(a_only.len(), b_only.len());
                    Discordance {
                        a_only,
                        b_only,
                        p_value,
                    }
                });
                SettingComparison { setting, columns }
            })
            .to_vec();
        Comparison {
            a: a.policy.clone(),
            b: b.policy.clone(),
            settings,
        }
    }
}

/// The whole table: the windows, one row per setting and policy (log-replay rows first), and
/// with two policies their comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Table2 {
    pub windows: Vec<PickId>,
    pub rows: Vec<Row>,
    pub comparison: Option<Comparison>,
}

impl Table2 {
    /// Builds the table from each policy's outcomes on `windows` (the comparison is of the
    /// first two policies when there are two or more).
    pub fn new(windows: &[TableWindow], policies: &[PolicyOutcomes]) -> Table2 {
        let ids: Vec<PickId> = windows
            .iter()
            .enumerate()
            .map(|(index, w)| PickId {
                index,
                scene: w.pick.scene,
                start_frame: w.pick.start_frame,
            })
            .collect();
        let rows = Setting::ALL
            .iter()
            .flat_map(|&setting| {
                policies.iter().map(move |p| Row {
                    setting,
                    policy: p.policy.clone(),
                    counts: p.counts(setting),
                    categories: p.categories(setting),
                })
            })
            .collect();
        let comparison = match policies {
            [a, b, ..] => Some(Comparison::of(&ids, a, b)),
            _ => None,
        };
        Table2 {
            windows: ids,
            rows,
            comparison,
        }
    }
}

/// Why critical picks could not be made into Table 2's windows; each names the picks file, the
/// pick and the field, or the dataset.
#[derive(Debug, thiserror::Error)]
pub enum LoadWindowsError {
    #[error("reading --critical picks")]
    Read(#[source] PickError),
    #[error("{}: no critical picks", file.display())]
    Empty { file: PathBuf },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{}: pick {index}: scene {scene} is not in {} ({scenes} scenes)", file.display(), data.display())]
    NoScene {
        file: PathBuf,
        index: usize,
        scene: usize,
        data: PathBuf,
        scenes: usize,
    },
    #[error("{}: loading scene {scene}", data.display())]
    Scene {
        data: PathBuf,
        scene: usize,
        source: SourceError,
    },
    #[error("{}: pick {index}", file.display())]
    Pick {
        file: PathBuf,
        index: usize,
        source: PickError,
    },
}

/// Reads the picks and resolves each against its scene of the dataset (at most `max` of
/// them, 0: all); every error names the picks file, the pick and the field.
pub fn load_windows(
    picks_path: &Path,
    data: &Path,
    history: usize,
    selection: &SelectionConfig,
    max: usize,
) -> Result<Vec<TableWindow>, LoadWindowsError> {
    let file = || picks_path.to_path_buf();
    let mut picks = CriticalPick::load(picks_path).map_err(LoadWindowsError::Read)?;
    if picks.is_empty() {
        return Err(LoadWindowsError::Empty { file: file() });
    }
    if max > 0 {
        picks.truncate(max);
    }
    let ds = drfsearch_sim::dataset::open("--data", data)?;
    let n = ds.num_scenes();
    let key = data.display().to_string();
    let mut source = SceneSource::default();
    let mut out = Vec::with_capacity(picks.len());
    for (index, pick) in picks.into_iter().enumerate() {
        if pick.scene >= n {
            return Err(LoadWindowsError::NoScene {
                file: file(),
                index,
                scene: pick.scene,
                data: data.to_path_buf(),
                scenes: n,
            });
        }
        let scene_index = pick.scene;
        let scene = source
            .scene_in(&key, scene_index as u32, || ZarrDataset::open(data))
            .map_err(|source| LoadWindowsError::Scene {
                data: data.to_path_buf(),
                scene: scene_index,
                source,
            })?;
        let w = TableWindow::resolve(pick, scene, history, selection).map_err(|source| {
            LoadWindowsError::Pick {
                file: file(),
                index,
                source,
            }
        })?;
        out.push(w);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use drfsearch_sim::rollout::ScriptedEgo;
    use drfsearch_sim::search::{SearchConfig, select_agents, unroll_combination};
    use drfsearch_sim::synth::{SynthConfig, generate_scene};

    use super::*;
    use crate::policy::eval::evaluate_policy;

    fn synth_scene() -> Scene {
        let cfg = SynthConfig {
            num_scenes: 2,
            seed: 5,
            frames_per_scene: 80,
            ..SynthConfig::default()
        };
        let c = generate_scene(&cfg, 1).expect("synth scene");
        Scene::from_records(1, &c.scenes[0], &c.frames, &c.agents, 0).expect("scene")
    }

    /// The critical row counts what unroll_combination + evaluate give for each pick, the
    /// log-replay row what Table 1's evaluation gives, and a comparison lists exactly the
    /// windows where the flags differ.
    #[test]
    fn table_counts_match_direct_unrolls() {
        let scene = synth_scene();
        let selection = SelectionConfig {
            agents: 3,
            allow_fewer: true,
            ..SelectionConfig::default()
        };
        let mut windows = Vec::new();
        for start in [0, 3, 12, 25, 40] {
            let pick = CriticalPick {
                scene: 1,
                start_frame: start,
                steps: 20,
                agents: vec![],
                m: Some(3),
                combination: 0,
            };
            let mut w = TableWindow::resolve(pick, &scene, HISTORY, &selection).expect("pick");
            // Every agent aggressive.
            w.pick.combination = (1 << w.resolved.agents.len()) - 1;
            w.pick.agents = w.resolved.agents.clone();
            windows.push(w);
        }
        assert!(windows.iter().any(|w| w.pick.combination > 0));
        let cfg = TableConfig {
            batch: 3,
            ..TableConfig::default()
        };
        let search = SearchConfig::default();
        let (stop, fast) = (ScriptedEgo::Stop, ScriptedEgo::Advance(1.6));
        let a = evaluate_windows(&stop, &windows, &cfg).expect("table");
        let b = evaluate_windows(&fast, &windows, &cfg).expect("table");
        for (policy, out) in [(&stop, &a), (&fast, &b)] {
            for (i, w) in windows.iter().enumerate() {
                let sc = &w.resolved.scenario;
                assert_eq!(sc.history_len(), w.pick.start_frame.min(HISTORY));
                let agents = select_agents(sc, &selection).expect("agents");
                assert_eq!(agents, w.resolved.agents);
                let r = unroll_combination(sc, &agents, &search, policy, w.pick.combination)
                    .expect("unroll");
                let m = metrics::evaluate(sc, &r, &search.metrics);
                assert_eq!(out.critical[i], Flags::of(&m), "window {i}");
            }
            let scenarios: Vec<_> = windows
                .iter()
                .map(|w| w.resolved.scenario.clone())
                .collect();
            let s = evaluate_policy(policy, &scenarios, &cfg.metrics, 2).expect("table 1");
            let c = out.counts(Setting::LogReplay);
            assert_eq!(
                [
                    c.collision_front,
                    c.collision_rear,
                    c.collision_side,
                    c.off_road
                ],
                [
                    s.collision_front,
                    s.collision_rear,
                    s.collision_side,
                    s.off_road
                ]
            );
            assert_eq!(c.aggressive_driving, s.aggressive_driving);
            assert_eq!(c.at_fault, s.at_fault);
            assert_eq!(out.categories(Setting::LogReplay), s.categories);
            let i = &s.interventions;
            assert_eq!(
                c.interventions,
                i.collision_front
                    + i.collision_rear
                    + i.collision_side
                    + i.off_road
                    + i.displacement
            );
        }
        // The stopped ego is hit from behind somewhere, the fast one leaves its path.
        let (ca, cb) = (a.counts(Setting::Critical), b.counts(Setting::Critical));
        assert!(ca.collision_rear + cb.off_road > 0, "{ca:?} {cb:?}");
        // A stopped ego is never at fault, whoever hits it.
        assert_eq!(ca.at_fault, 0);
        // Every contact of the stopped ego is a stopped-ego one, and there is one exactly
        // when some window of it collides.
        let cat = a.categories(Setting::Critical);
        assert_eq!(
            cat,
            CategoryCounts {
                stopped_ego: cat.stopped_ego,
                ..CategoryCounts::default()
            }
        );
        assert_eq!(
            cat.stopped_ego > 0,
            ca.collision_front + ca.collision_rear + ca.collision_side > 0
        );
        let t = Table2::new(&windows, &[a.clone(), b.clone()]);
        assert_eq!(t.rows.len(), 4);
        assert_eq!(t.rows[1].label(), format!("log-replay {}", fast.name()));
        assert_eq!(t.rows[2].counts, ca);
        let cmp = t.comparison.as_ref().expect("two policies");
        for sc in &cmp.settings {
            for col in Column::ALL {
                let d = sc.columns.get(col);
                let (fa, fb) = (a.flags(sc.setting), b.flags(sc.setting));
                let want_a: Vec<usize> = (0..windows.len())
                    .filter(|&i| *fa[i].get(col) && !*fb[i].get(col))
                    .collect();
                let got_a: Vec<usize> = d.a_only.iter().map(|id| id.index).collect();
                assert_eq!(got_a, want_a, "{:?} {col:?}", sc.setting);
                assert_eq!(d.p_value, mcnemar_exact(d.a_only.len(), d.b_only.len()));
                // Counts differ by exactly the discordant windows.
                let (na, nb) = (a.counts(sc.setting), b.counts(sc.setting));
                assert_eq!(
                    *na.get(col) as i64 - *nb.get(col) as i64,
                    d.a_only.len() as i64 - d.b_only.len() as i64
                );
            }
        }
        assert!(Table2::new(&windows, &[a]).comparison.is_none());
    }
}

#[cfg(test)]
mod load_windows_tests {
    use drfsearch_sim::search::SelectionConfig;
    use drfsearch_sim::testdata::error_chain;

    use super::load_windows;

    /// Bad picks name the picks file, the pick and what is wrong; good ones resolve with the
    /// search's window shape.
    #[test]
    fn load_windows_names_the_file_and_field() {
        let data = drfsearch_sim::testdata::require_lyft_sample();
        let dir = tempfile::tempdir().expect("tempdir");
        let sel = SelectionConfig::default();
        let try_picks = |name: &str, json: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, json).expect("write");
            load_windows(&p, &data, 3, &sel, 0).map_err(|e| error_chain(&e).join(": "))
        };
        let ok = try_picks(
            "ok.json",
            r#"[{"scene": 0, "start_frame": 1, "m": 2, "combination": 3},
                {"scene": 0, "start_frame": 30, "steps": 20, "m": 3, "combination": 0}]"#,
        )
        .expect("good picks");
        assert_eq!(ok[0].resolved.scenario.history_len(), 1);
        assert_eq!(ok[1].resolved.scenario.history_len(), 3);
        assert_eq!(ok[1].resolved.scenario.future_len(), 10);
        assert_eq!(ok[1].resolved.agents.len(), 3);
        let cases = [
            (
                "scene.json",
                r#"[{"scene": 7, "start_frame": 10, "m": 2, "combination": 1}]"#,
                "pick 0: scene 7 is not in",
            ),
            (
                "comb.json",
                r#"{"picks": [{"scene": 0, "start_frame": 10, "m": 2, "combination": 1},
                              {"scene": 0, "start_frame": 10, "m": 2, "combination": 4}]}"#,
                "pick 1: pick scene 0 frame 10: combination 4 is not below 2^2",
            ),
            ("empty.json", "[]", "no critical picks"),
            ("field.json", r#"[{"scene": 0}]"#, "pick 0: missing field"),
        ];
        for (name, json, want) in cases {
            let e = try_picks(name, json).expect_err(name);
            assert!(e.contains(name) && e.contains(want), "{name}: {e}");
        }
        let missing = dir.path().join("missing.json");
        let e = error_chain(&load_windows(&missing, &data, 3, &sel, 0).expect_err("missing"))
            .join(": ");
        assert!(e.contains("missing.json"), "{e}");
    }
}
