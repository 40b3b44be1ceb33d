//! Whole-dataset tests of the generator: determinism, well-formed Lyft records, replay safety
//! and traffic around the ego.

use std::collections::HashSet;

use super::generator::{SceneStats, scene_records};
use super::*;
use crate::geometry::OrientedBox;
use crate::scene::{AgentClass, Scene, ego_box};
use crate::zarr::DatasetContents;

fn small(num_scenes: usize, frames: usize, seed: u64) -> SynthConfig {
    SynthConfig {
        num_scenes,
        seed,
        frames_per_scene: frames,
        ..SynthConfig::default()
    }
}

fn only(kind: LayoutKind, num_scenes: usize, seed: u64) -> SynthConfig {
    let layouts = match kind {
        LayoutKind::Straight => LayoutMix {
            straight: 1.0,
            intersection: 0.0,
        },
        LayoutKind::Intersection => LayoutMix {
            straight: 0.0,
            intersection: 1.0,
        },
    };
    SynthConfig {
        num_scenes,
        seed,
        layouts,
        ..SynthConfig::default()
    }
}

fn scenes_of(data: &DatasetContents) -> Vec<Scene> {
    data.scenes
        .iter()
        .enumerate()
        .map(|(i, rec)| {
            let [f0, f1] = rec.frame_index_interval;
            let frames = &data.frames[f0 as usize..f1 as usize];
            let a0 = frames.first().map_or(0, |f| f.agent_index_interval[0]);
            let a1 = frames.last().map_or(0, |f| f.agent_index_interval[1]);
            Scene::from_records(i, rec, frames, &data.agents[a0 as usize..a1 as usize], a0)
                .unwrap_or_else(|e| panic!("scene {i} does not load: {e}"))
        })
        .collect()
}

/// The records of scene `i` of a dataset, re-based to start at 0.
fn scene_slice(data: &DatasetContents, i: usize) -> DatasetContents {
    let [f0, f1] = data.scenes[i].frame_index_interval;
    let frames = &data.frames[f0 as usize..f1 as usize];
    let a0 = frames[0].agent_index_interval[0];
    let a1 = frames[frames.len() - 1].agent_index_interval[1];
    let mut scene = data.scenes[i].clone();
    scene.frame_index_interval = [0, f1 - f0];
    DatasetContents {
        scenes: vec![scene],
        frames: frames
            .iter()
            .map(|f| {
                let mut f = f.clone();
                f.agent_index_interval = f.agent_index_interval.map(|x| x - a0);
                f
            })
            .collect(),
        agents: data.agents[a0 as usize..a1 as usize].to_vec(),
        traffic_light_faces: Vec::new(),
    }
}

#[test]
fn same_seed_gives_identical_datasets() -> Result<(), SynthError> {
    let cfg = small(4, 80, 11);
    let a = generate(&cfg)?;
    let b = generate(&cfg)?;
    assert!(!a.agents.is_empty());
    assert_eq!(a, b);
    Ok(())
}

#[test]
fn different_seeds_differ() -> Result<(), SynthError> {
    let a = generate(&small(2, 60, 1))?;
    let b = generate(&small(2, 60, 2))?;
    assert_ne!(a.frames[0].ego_translation, b.frames[0].ego_translation);
    assert_ne!(a.agents, b.agents);
    Ok(())
}

#[test]
fn a_scene_does_not_depend_on_the_dataset_size() -> Result<(), SynthError> {
    let three = generate(&small(3, 70, 5))?;
    let ten = generate(&small(10, 70, 5))?;
    assert_eq!(ten.scenes.len(), 10);
    for i in 0..3 {
        assert_eq!(scene_slice(&three, i), scene_slice(&ten, i), "scene {i}");
    }
    assert_eq!(three.scenes[..], ten.scenes[..3]);
    assert_eq!(generate_scene(&small(10, 70, 5), 7)?, scene_slice(&ten, 7));
    assert!(matches!(
        generate_scene(&small(3, 70, 5), 3),
        Err(SynthError::SceneIndex { index: 3, .. })
    ));
    for i in 0..10 {
        let host = &ten.scenes[i].host;
        assert_eq!(host, scene_layout(&small(10, 70, 5), i)?.host());
    }
    Ok(())
}

#[test]
fn invalid_config_is_rejected_before_any_work() {
    let cfg = SynthConfig {
        frames_per_scene: 10,
        ..SynthConfig::default()
    };
    assert!(matches!(
        generate(&cfg),
        Err(SynthError::Config(ConfigError::FramesPerScene { .. }))
    ));
}

#[test]
fn records_are_well_formed_lyft_records() -> Result<(), SynthError> {
    let cfg = small(8, 100, 3);
    let data = generate(&cfg)?;
    assert_eq!(data.scenes.len(), 8);
    assert!(data.traffic_light_faces.is_empty());
    let mut next_frame = 0;
    let mut next_agent = 0;
    let mut kinds = HashSet::new();
    for scene in &data.scenes {
        assert_eq!(scene.frame_index_interval, [next_frame, next_frame + 100]);
        next_frame += 100;
        assert!(scene.host.chars().count() <= 16);
        let frames = &data.frames[scene.frame_index_interval[0] as usize..next_frame as usize];
        assert_eq!(scene.start_time, frames[0].timestamp);
        assert_eq!(scene.end_time, frames[99].timestamp);
        let mut max_track = 0;
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.timestamp - frames[0].timestamp, k as i64 * 100_000_000);
            assert_eq!(f.agent_index_interval[0], next_agent);
            assert!(f.agent_index_interval[1] >= next_agent);
            next_agent = f.agent_index_interval[1];
            assert_eq!(f.traffic_light_faces_index_interval, [0, 0]);
            assert!(f.ego_translation.iter().all(|x| x.is_finite()));
            let r = f.ego_rotation;
            assert!((r[0][0] * r[0][0] + r[1][0] * r[1][0] - 1.0).abs() < 1e-12);
            assert_eq!((r[0][0], r[1][1], r[0][1]), (r[1][1], r[0][0], -r[1][0]));
            assert_eq!(r[2], [0.0, 0.0, 1.0]);
            let agents = &data.agents[f.agent_index_interval[0] as usize..next_agent as usize];
            let mut ids = HashSet::new();
            let mut last = 0;
            for a in agents {
                assert!(ids.insert(a.track_id), "duplicate track {}", a.track_id);
                assert!(a.track_id > last, "agents are in track order");
                last = a.track_id;
                // New tracks are numbered consecutively from 1.
                assert!(
                    a.track_id <= max_track + 1,
                    "track {} after {max_track}",
                    a.track_id
                );
                max_track = max_track.max(a.track_id);
                assert!(a.centroid.iter().all(|x| x.is_finite()));
                assert!(a.extent.iter().all(|x| x.is_finite() && *x > 0.3));
                assert!(a.yaw.is_finite() && a.yaw.abs() <= std::f32::consts::PI + 1e-6);
                assert!(a.velocity.iter().all(|x| x.is_finite()));
                let sum: f32 = a.label_probabilities.iter().sum();
                assert!((sum - 1.0).abs() < 1e-5, "{sum}");
                assert!(a.label_probabilities.iter().all(|&p| p < 1.0));
                let class = AgentClass::from_probabilities(&a.label_probabilities);
                kinds.insert(class);
                let [l, w, h] = a.extent;
                match class {
                    AgentClass::Car => {
                        assert!(a.label_probabilities[3] > 0.5);
                        assert!((4.0..5.0).contains(&l) && (1.7..2.0).contains(&w));
                        assert!((1.4..1.8).contains(&h));
                    }
                    AgentClass::Pedestrian => assert!(l < 0.8 && w < 0.8 && h > 1.5),
                    AgentClass::Van | AgentClass::Truck | AgentClass::Bus => {
                        assert!(l > 4.8 && l < 12.5)
                    }
                    other => panic!("unexpected class {other:?}"),
                }
            }
        }
        assert!(max_track > 0);
    }
    assert_eq!(next_agent as usize, data.agents.len());
    assert!(kinds.contains(&AgentClass::Car) && kinds.contains(&AgentClass::Pedestrian));
    assert_eq!(scenes_of(&data).len(), 8);
    Ok(())
}

/// Every frame: the ego's box meets no agent's box, no two vehicle boxes meet, and no
/// pedestrian stands inside a vehicle.
fn assert_no_contacts(scene: &Scene) {
    for f in &scene.frames {
        let ego = ego_box(&f.ego);
        for a in &f.agents {
            assert!(
                !ego.intersects(&a.bbox()),
                "scene {} ({}) frame {}: ego hits track {} ({:?})",
                scene.index,
                scene.host,
                f.frame_index,
                a.track_id,
                a.class
            );
        }
        let mut boxes: Vec<(OrientedBox, &crate::scene::AgentState)> =
            f.agents.iter().map(|a| (a.bbox(), a)).collect();
        boxes.sort_by(|a, b| a.0.center.x.total_cmp(&b.0.center.x));
        for (k, (b, a)) in boxes.iter().enumerate() {
            for (c, o) in &boxes[k + 1..] {
                if c.center.x - b.center.x > 13.0 {
                    break;
                }
                if a.class == AgentClass::Pedestrian && o.class == AgentClass::Pedestrian {
                    continue;
                }
                assert!(
                    !b.intersects(c),
                    "scene {} ({}) frame {}: tracks {} ({:?}) and {} ({:?}) overlap",
                    scene.index,
                    scene.host,
                    f.frame_index,
                    a.track_id,
                    a.class,
                    o.track_id,
                    o.class
                );
            }
        }
    }
}

fn replay_is_collision_free(kind: LayoutKind) -> Result<(), SynthError> {
    let cfg = only(kind, 20, 2024);
    let data = generate(&cfg)?;
    let scenes = scenes_of(&data);
    for s in &scenes {
        assert_eq!(s.host, kind.host());
        assert_eq!(s.frames.len(), 248);
        assert_no_contacts(s);
    }
    Ok(())
}

#[test]
fn straight_road_replay_is_collision_free() -> Result<(), SynthError> {
    replay_is_collision_free(LayoutKind::Straight)
}

#[test]
fn intersection_replay_is_collision_free() -> Result<(), SynthError> {
    replay_is_collision_free(LayoutKind::Intersection)
}

/// With a huge perception radius every simulated vehicle is recorded, so the check covers the
/// whole map, far from the ego too (dense traffic, fewer scenes).
#[test]
fn whole_map_is_collision_free_in_dense_traffic() -> Result<(), SynthError> {
    for kind in [LayoutKind::Straight, LayoutKind::Intersection] {
        let cfg = SynthConfig {
            perception_radius: 2000.0,
            vehicle_density: Bounds::new(60.0, 80.0),
            frames_per_scene: 150,
            ..only(kind, 4, 99)
        };
        for s in scenes_of(&generate(&cfg)?) {
            assert_no_contacts(&s);
        }
    }
    Ok(())
}

/// The IDM keeps the hard clamp idle while frames are recorded: nobody brakes impossibly.
#[test]
fn recorded_traffic_needs_no_emergency_clamps() {
    let cfg = SynthConfig {
        num_scenes: 30,
        ..SynthConfig::default()
    };
    let stats: Vec<SceneStats> = (0..30).map(|i| scene_records(&cfg, i).1).collect();
    let clamped: Vec<(usize, &SceneStats)> = stats
        .iter()
        .enumerate()
        .filter(|(_, s)| s.clamps > 0)
        .collect();
    assert!(clamped.len() <= 1, "{clamped:?}");
}

#[test]
fn the_ego_has_traffic_around_it() -> Result<(), SynthError> {
    let cfg = SynthConfig {
        num_scenes: 24,
        seed: 8,
        ..SynthConfig::default()
    };
    let scenes = scenes_of(&generate(&cfg)?);
    let near = |f: &crate::scene::LoggedFrame, r: f64| -> Vec<crate::TrackId> {
        f.agents
            .iter()
            .filter(|a| a.class.is_vehicle() && (a.position - f.ego.position()).norm() < r)
            .map(|a| a.track_id)
            .collect()
    };
    let busy = scenes
        .iter()
        .filter(|s| near(&s.frames[0], 40.0).len() >= 3)
        .count();
    assert!(
        busy * 10 >= scenes.len() * 8,
        "{busy} of {} scenes",
        scenes.len()
    );
    // Over 4 s windows, the 6 vehicles nearest the ego at the start mostly stay in view.
    let (mut kept, mut total) = (0usize, 0usize);
    for s in &scenes {
        for start in (0..s.frames.len() - 41).step_by(50) {
            let f0 = &s.frames[start];
            let mut ids: Vec<(f64, crate::TrackId)> = f0
                .agents
                .iter()
                .filter(|a| a.class.is_vehicle())
                .map(|a| ((a.position - f0.ego.position()).norm(), a.track_id))
                .collect();
            ids.sort_by(|a, b| a.0.total_cmp(&b.0));
            for &(d, id) in ids.iter().take(6) {
                if d > 40.0 {
                    continue;
                }
                total += 1;
                let present = (start..start + 41)
                    .filter(|&k| s.frames[k].agents.iter().any(|a| a.track_id == id))
                    .count();
                kept += usize::from(present == 41);
            }
        }
    }
    assert!(total > 0 && kept * 10 >= total * 8, "{kept} of {total}");
    Ok(())
}

#[test]
fn ego_speeds_stay_in_the_configured_band() -> Result<(), SynthError> {
    let cfg = SynthConfig {
        num_scenes: 20,
        seed: 17,
        ego_speed: Bounds::new(6.0, 14.0),
        ..SynthConfig::default()
    };
    let scenes = scenes_of(&generate(&cfg)?);
    let mut straight_means = Vec::new();
    for s in &scenes {
        let speeds: Vec<f64> = s.frames.iter().map(|f| f.ego_speed).collect();
        let max = speeds.iter().copied().fold(0.0, f64::max);
        assert!(max <= 14.0 + 0.05, "scene {}: {max}", s.index);
        let mean = speeds.iter().sum::<f64>() / speeds.len() as f64;
        if s.host == LayoutKind::Straight.host() {
            straight_means.push(mean);
        }
    }
    assert!(!straight_means.is_empty());
    for m in &straight_means {
        assert!(*m >= 6.0 * 0.6, "{straight_means:?}");
    }
    Ok(())
}

#[test]
fn round_trip_through_zarr() -> Result<(), Box<dyn std::error::Error>> {
    use crate::zarr::{WriteOptions, ZarrDataset, write_dataset};
    let data = generate(&small(3, 60, 42))?;
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("synth.zarr");
    write_dataset(&path, &data, &WriteOptions::default())?;
    let back = ZarrDataset::open(&path)?;
    assert_eq!(back.read_all()?, data);
    let loaded = back.load_scene(1)?;
    assert_eq!(loaded, scenes_of(&data).remove(1));
    Ok(())
}

/// The trainer needs hundreds of scenes: 200 default scenes take a few seconds in release
/// (run with `cargo test --release -p drfsearch-sim --lib synth -- --ignored`).
#[test]
#[ignore = "timing; meaningful in release builds only"]
fn two_hundred_scenes_generate_in_seconds() -> Result<(), SynthError> {
    let cfg = SynthConfig {
        num_scenes: 200,
        ..SynthConfig::default()
    };
    let t = std::time::Instant::now();
    let data = generate(&cfg)?;
    let elapsed = t.elapsed();
    eprintln!(
        "200 scenes x 248 frames: {elapsed:?}, {} agent records ({:.1} per frame)",
        data.agents.len(),
        data.agents.len() as f64 / data.frames.len() as f64
    );
    assert_eq!(data.frames.len(), 200 * 248);
    assert!(elapsed.as_secs_f64() < 20.0, "{elapsed:?}");
    Ok(())
}
