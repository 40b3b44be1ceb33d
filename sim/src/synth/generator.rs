//! One scene from start to finish: draw its layout and parameters from the scene's own RNG,
//! place the ego and the traffic, warm up, then record frames in the Lyft layout.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::config::SynthConfig;
use super::layout::{self, Crossroads, Layout, LayoutKind, Movement, Signal};
use super::pedestrians::Pedestrian;
use super::traffic::{Traffic, Vehicle};
use crate::geometry::{Vec2, wrap_angle};
use crate::zarr::records::NUM_LABELS;
use crate::zarr::{AgentRecord, DatasetContents, FrameRecord, SceneRecord};
use crate::{DT, EGO_EXTENT};

/// Timestamp of the first frame of scene 0 (2020-09-13T12:26:40Z), nanoseconds.
const EPOCH_NS: i64 = 1_600_000_000_000_000_000;
/// Frames are 100 ms apart.
const FRAME_NS: i64 = 100_000_000;
/// Track ids of pedestrians are keyed after every possible vehicle id.
const PED_KEY: u64 = 1 << 32;

/// Scene `index`'s RNG: the master seed's ChaCha8 stream number `index`, so a scene never
/// depends on how many scenes come before or after it.
pub(crate) fn scene_rng(seed: u64, index: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index as u64);
    rng
}

fn lerp(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// The first draw of every scene.
pub(crate) fn draw_layout_kind(cfg: &SynthConfig, rng: &mut ChaCha8Rng) -> LayoutKind {
    let (a, b) = (cfg.layouts.straight, cfg.layouts.intersection);
    if rng.random::<f64>() * (a + b) < a {
        LayoutKind::Straight
    } else {
        LayoutKind::Intersection
    }
}

/// Scene-local to world: a rotation and an offset per scene.
#[derive(Debug, Clone, Copy)]
struct WorldFrame {
    cos: f64,
    sin: f64,
    yaw: f64,
    offset: Vec2,
}

impl WorldFrame {
    fn draw(rng: &mut ChaCha8Rng) -> Self {
        let yaw = lerp(rng, -std::f64::consts::PI, std::f64::consts::PI);
        let offset = Vec2::new(lerp(rng, -3000.0, 3000.0), lerp(rng, -3000.0, 3000.0));
        Self {
            cos: yaw.cos(),
            sin: yaw.sin(),
            yaw,
            offset,
        }
    }

    fn point(&self, p: Vec2) -> Vec2 {
        Vec2::new(
            self.cos * p.x - self.sin * p.y,
            self.sin * p.x + self.cos * p.y,
        ) + self.offset
    }

    fn heading(&self, yaw: f64) -> f64 {
        wrap_angle(yaw + self.yaw)
    }
}

/// What a scene's simulation produced besides its records (for tests and logs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SceneStats {
    pub kind: LayoutKind,
    /// Position clamps during the recorded frames (IDM emergencies).
    pub clamps: u64,
    /// Most vehicles alive at once.
    pub max_vehicles: usize,
    /// What the ego does at the intersection (`None` on a straight road).
    pub ego_movement: Option<Movement>,
}

/// Everything a scene's simulation needs, drawn up front.
struct Plan {
    kind: LayoutKind,
    layout: Layout,
    ego_route: usize,
    ego_s: f64,
    ego_v0: f64,
    flow_speed: f64,
    /// Per route, vehicles per metre.
    density: Vec<f64>,
    /// Sidewalk index and arc-length range for each pedestrian to start in.
    ped_spots: Vec<(usize, (f64, f64))>,
    ped_count: usize,
}

fn plan(cfg: &SynthConfig, rng: &mut ChaCha8Rng) -> Plan {
    let kind = draw_layout_kind(cfg, rng);
    let ego_v0 = lerp(rng, cfg.ego_speed.min, cfg.ego_speed.max);
    let flow_speed = ego_v0 * lerp(rng, 0.95, 1.1);
    let density = lerp(rng, cfg.vehicle_density.min, cfg.vehicle_density.max) / 1000.0;
    let lanes = cfg.lanes_per_direction;
    let lane_width = lerp(rng, 3.3, 3.7);
    let warmup = (cfg.warmup_s / DT).round() * DT;
    let recorded = (cfg.frames_per_scene - 1) as f64 * DT;
    let ped_count = rng.random_range(cfg.pedestrians.min..=cfg.pedestrians.max);
    match kind {
        LayoutKind::Straight => {
            let n = rng.random_range(lanes.min..=lanes.max);
            let travel = ego_v0 * (warmup + recorded) + 20.0;
            let half_len = 0.5 * travel + 200.0;
            let layout = layout::straight(n, lane_width, half_len);
            let density = vec![density; layout.routes.len()];
            let ego_route = rng.random_range(0..n);
            let ego_s = 200.0;
            // Where the ego is while frames are recorded, in sidewalk coordinates.
            let rec_from = ego_s + ego_v0 * warmup;
            let rec_to = rec_from + ego_v0 * recorded;
            let ped_spots = (0..layout.sidewalks.len())
                .map(|k| (k, (rec_from - 40.0, rec_to + 40.0)))
                .collect();
            Plan {
                kind,
                layout,
                ego_route,
                ego_s,
                ego_v0,
                flow_speed,
                density,
                ped_spots,
                ped_count,
            }
        }
        LayoutKind::Intersection => {
            let n_ew = rng.random_range(lanes.min..=lanes.max);
            let n_ns = rng.random_range(lanes.min..=lanes.max);
            let arrive = lerp(rng, 10.0, 100.0);
            let ego_arm = rng.random_range(0..4usize);
            let approach = arrive + ego_v0 * warmup + 150.0;
            let exit = ego_v0 * recorded + 150.0;
            let widest = 4.0 * lane_width + layout::SETBACK;
            let cross = Crossroads {
                n_ew,
                n_ns,
                lane_width,
                arm_len: approach.max(exit) + widest,
            };
            let mut movements: [Vec<Movement>; 4] = Default::default();
            for (arm, m) in movements.iter_mut().enumerate() {
                let n = cross.lanes(arm);
                *m = (0..n)
                    .map(|k| {
                        let u: f64 = rng.random();
                        if n == 1 {
                            match u {
                                u if u < 0.2 => Movement::Left,
                                u if u < 0.4 => Movement::Right,
                                _ => Movement::Through,
                            }
                        } else if k == 0 && u < 0.5 {
                            Movement::Left
                        } else if k + 1 == n && u < 0.5 {
                            Movement::Right
                        } else {
                            Movement::Through
                        }
                    })
                    .collect();
            }
            // The ego's road is the main road, with the longer green.
            let group = ego_arm % 2;
            let mut green = [0.0; 2];
            green[group] = lerp(rng, 24.0, 32.0);
            green[1 - group] = lerp(rng, 8.0, 12.0);
            let mut signal = Signal {
                green,
                amber: 3.0,
                all_red: 2.0,
                offset: 0.0,
            };
            // The ego's green starts a few seconds before it would reach its stop line in free
            // flow, leaving time for the queue ahead of it to clear.
            let t_green = warmup + arrive / ego_v0 - lerp(rng, 4.0, 10.0);
            signal.offset = t_green - (signal.phase_start(group) - signal.offset);
            let layout = cross.build(&movements, signal);
            let density = approach_density(&layout, &signal, density, flow_speed);
            let first = layout
                .routes
                .iter()
                .position(|r| r.junction.as_ref().is_some_and(|j| j.arm == ego_arm))
                .unwrap_or(0);
            // The ego turns left only now and then: left-turners wait for gaps in the oncoming
            // main-road traffic, which would leave the ego standing for most of a scene.
            let lanes: Vec<usize> = (0..cross.lanes(ego_arm))
                .filter(|&k| movements[ego_arm][k] != Movement::Left)
                .collect();
            let take_left = lanes.is_empty() || rng.random::<f64>() < 0.15;
            let lane = if take_left {
                rng.random_range(0..cross.lanes(ego_arm))
            } else {
                lanes[rng.random_range(0..lanes.len())]
            };
            let ego_route = first + lane;
            let stop_s = cross.arm_len - cross.stop_distance(ego_arm);
            let ego_s = stop_s - 0.5 * EGO_EXTENT.0 - arrive - ego_v0 * warmup;
            let ped_spots = (0..layout.sidewalks.len())
                .map(|k| (k, (0.0, 50.0)))
                .collect();
            Plan {
                kind,
                layout,
                ego_route,
                ego_s,
                ego_v0,
                flow_speed,
                density,
                ped_spots,
                ped_count,
            }
        }
    }
}

/// Per-route densities at an intersection, kept below what each approach can discharge so that
/// queues stay bounded: at most 3/4 of the approach capacity (green share times a saturation
/// flow of 0.45 vehicles/s), and a third of that for left turns, which must also find gaps.
fn approach_density(layout: &Layout, signal: &Signal, density: f64, flow_speed: f64) -> Vec<f64> {
    const SATURATION_FLOW: f64 = 0.45;
    layout
        .routes
        .iter()
        .map(|r| {
            let Some(j) = &r.junction else {
                return density;
            };
            let g = j.group();
            let share = (signal.green[g] + signal.amber - 2.0).max(0.0) / signal.cycle();
            let mut cap = 0.75 * share * SATURATION_FLOW / flow_speed.max(1.0);
            if j.minor() {
                cap /= 3.0;
            }
            density.min(cap)
        })
        .collect()
}

fn ego_vehicle(route: usize, s: f64, v0: f64) -> Vehicle {
    let mut labels = [0.0f32; NUM_LABELS];
    labels[3] = 1.0;
    Vehicle {
        id: 0,
        route,
        s,
        v: v0,
        extent: [EGO_EXTENT.0, EGO_EXTENT.1, 1.8],
        kind: None,
        driver: super::idm::Idm {
            v0,
            t_headway: 1.5,
            s0: 2.5,
            a_max: 1.5,
            b: 2.0,
        },
        reserved: false,
        labels,
    }
}

/// Scene `index` alone, with scene-local indices (its frames start at 0, its agents at 0).
/// The config must have been validated.
pub(crate) fn scene_records(cfg: &SynthConfig, index: usize) -> (DatasetContents, SceneStats) {
    let mut rng = scene_rng(cfg.seed, index);
    let plan = plan(cfg, &mut rng);
    let world = WorldFrame::draw(&mut rng);
    let layout = &plan.layout;
    let mut traffic = Traffic::new(layout, plan.density.clone(), plan.flow_speed);
    let ego_id = traffic.push(ego_vehicle(plan.ego_route, plan.ego_s, plan.ego_v0));
    traffic.populate(&mut rng);
    let mut peds: Vec<Pedestrian> = (0..plan.ped_count)
        .map(|_| {
            let (k, range) = plan.ped_spots[rng.random_range(0..plan.ped_spots.len())];
            Pedestrian::draw(&mut rng, &layout.sidewalks, k, range)
        })
        .collect();

    let warmup_steps = (cfg.warmup_s / DT).round() as usize;
    let frames = cfg.frames_per_scene;
    let t0 = EPOCH_NS + index as i64 * (frames as i64 + 100) * FRAME_NS;
    let mut out = DatasetContents::default();
    let mut tracks: HashMap<u64, u64> = HashMap::new();
    let mut stats = SceneStats {
        kind: plan.kind,
        clamps: 0,
        max_vehicles: 0,
        ego_movement: layout.routes[plan.ego_route]
            .junction
            .as_ref()
            .map(|j| j.movement),
    };
    let radius2 = cfg.perception_radius * cfg.perception_radius;
    for step in 0..warmup_steps + frames {
        if step == warmup_steps {
            traffic.clamps = 0;
        }
        if step >= warmup_steps {
            let k = (step - warmup_steps) as i64;
            record_frame(
                &mut out,
                &mut tracks,
                &traffic,
                &peds,
                layout,
                &world,
                ego_id,
                radius2,
                t0 + k * FRAME_NS,
            );
        }
        if step + 1 < warmup_steps + frames {
            traffic.step(&mut rng);
            for p in &mut peds {
                p.step(&layout.sidewalks);
            }
            stats.max_vehicles = stats.max_vehicles.max(traffic.vehicles.len());
        }
    }
    stats.clamps = traffic.clamps;
    let last = out.frames.last().map_or(t0, |f| f.timestamp);
    out.scenes.push(SceneRecord {
        frame_index_interval: [0, out.frames.len() as i64],
        host: plan.kind.host().to_string(),
        start_time: t0,
        end_time: last,
    });
    (out, stats)
}

/// One recorded agent before it is written.
struct Seen {
    key: u64,
    centre: Vec2,
    yaw: f64,
    speed: f64,
    extent: [f64; 3],
    labels: [f32; NUM_LABELS],
}

#[allow(clippy::too_many_arguments)]
fn record_frame(
    out: &mut DatasetContents,
    tracks: &mut HashMap<u64, u64>,
    traffic: &Traffic<'_>,
    peds: &[Pedestrian],
    layout: &Layout,
    world: &WorldFrame,
    ego_id: u32,
    radius2: f64,
    timestamp: i64,
) {
    let Some(ego) = traffic.vehicles.iter().find(|v| v.id == ego_id) else {
        return;
    };
    let (ego_p, ego_yaw) = layout.routes[ego.route].path.pose_at(ego.s);
    let mut seen: Vec<Seen> = Vec::new();
    for v in &traffic.vehicles {
        if v.id == ego_id {
            continue;
        }
        let (p, yaw) = layout.routes[v.route].path.pose_at(v.s);
        if (p - ego_p).norm_squared() <= radius2 {
            seen.push(Seen {
                key: u64::from(v.id),
                centre: p,
                yaw,
                speed: v.v,
                extent: v.extent,
                labels: v.labels,
            });
        }
    }
    for (k, p) in peds.iter().enumerate() {
        let (q, yaw) = p.pose(&layout.sidewalks);
        if (q - ego_p).norm_squared() <= radius2 {
            seen.push(Seen {
                key: PED_KEY + k as u64,
                centre: q,
                yaw,
                speed: p.speed,
                extent: p.extent,
                labels: p.labels,
            });
        }
    }
    // Keys are already ascending (vehicles in spawn order, then pedestrians), so new tracks are
    // numbered in order of first appearance.
    let mut agents: Vec<(u64, AgentRecord)> = seen
        .into_iter()
        .map(|a| {
            let next = tracks.len() as u64 + 1;
            let track = *tracks.entry(a.key).or_insert(next);
            let c = world.point(a.centre);
            let yaw = world.heading(a.yaw);
            let record = AgentRecord {
                centroid: [c.x, c.y],
                extent: [a.extent[0] as f32, a.extent[1] as f32, a.extent[2] as f32],
                yaw: yaw as f32,
                velocity: [(a.speed * yaw.cos()) as f32, (a.speed * yaw.sin()) as f32],
                track_id: track,
                label_probabilities: a.labels,
            };
            (track, record)
        })
        .collect();
    agents.sort_by_key(|(t, _)| *t);
    let start = out.agents.len() as i64;
    out.agents.extend(agents.into_iter().map(|(_, r)| r));
    let end = out.agents.len() as i64;
    let ego_world = world.point(ego_p);
    let (s, c) = world.heading(ego_yaw).sin_cos();
    out.frames.push(FrameRecord {
        timestamp,
        agent_index_interval: [start, end],
        traffic_light_faces_index_interval: [0, 0],
        ego_translation: [ego_world.x, ego_world.y, 0.0],
        ego_rotation: [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
    });
}
