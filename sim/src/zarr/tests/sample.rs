//! The real Lyft scene read by our reader reproduces the facts measured with an independent
//! reader (`shared/data/lyft-sample/README.md`).

use std::collections::HashSet;

use crate::scene::LABEL_CAR;
use crate::testdata::require_lyft_sample;
use crate::zarr::ZarrDataset;
use crate::zarr::meta::ChunkCodec;

fn open_sample() -> ZarrDataset {
    ZarrDataset::open(require_lyft_sample()).expect("the sample opens")
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn record_and_chunk_counts() {
    let ds = open_sample();
    assert_eq!(ds.num_scenes(), 1);
    assert_eq!(ds.num_frames(), 248);
    assert_eq!(ds.num_agents(), 20_802);
    assert_eq!(ds.num_traffic_light_faces(), 3_216);
    assert_eq!(ds.scenes_array().num_chunks(), 1);
    assert_eq!(ds.frames_array().num_chunks(), 1);
    assert_eq!(ds.agents_array().num_chunks(), 2);
    assert_eq!(ds.agents_array().chunk_len(), 20_000);
    assert_eq!(ds.traffic_light_faces_array().num_chunks(), 1);
    assert_eq!(
        ds.agents_array().codec(),
        ChunkCodec::BloscLz4 {
            shuffle: true,
            clevel: 5
        }
    );
    // The last agents chunk is stored padded to full size.
    let last = ds.agents_array().decode_chunk(1).expect("chunk 1");
    assert_eq!(last.len(), 20_000 * 116);
}

#[test]
fn scene_record_covers_all_frames() {
    let ds = open_sample();
    let scenes = ds.scenes().expect("scenes");
    assert_eq!(scenes.len(), 1);
    assert_eq!(scenes[0].frame_index_interval, [0, 248]);
    assert!(!scenes[0].host.is_empty() && scenes[0].host.chars().count() <= 16);
    let frames = ds.frames(0..248).expect("frames");
    assert_eq!(frames[0].agent_index_interval[0], 0);
    assert_eq!(frames[247].agent_index_interval[1], 20_802);
    assert_eq!(frames[247].traffic_light_faces_index_interval[1], 3_216);
}

#[test]
fn frame_zero_ego_and_agent_zero() {
    let ds = open_sample();
    let f0 = &ds.frames(0..1).expect("frame 0")[0];
    assert!(
        close(f0.ego_translation[0], -664.102, 5e-4),
        "{:?}",
        f0.ego_translation
    );
    assert!(
        close(f0.ego_translation[1], 1069.474, 5e-4),
        "{:?}",
        f0.ego_translation
    );
    let r = f0.ego_rotation;
    assert!(close(r[1][0].atan2(r[0][0]), 2.2878, 5e-5));

    let a0 = &ds.agents(0..1).expect("agent 0")[0];
    assert!(close(a0.centroid[0], -655.03, 5e-3), "{:?}", a0.centroid);
    assert!(close(a0.centroid[1], 1059.15, 5e-3), "{:?}", a0.centroid);
    let want = [4.753, 1.904, 1.741];
    for (got, want) in a0.extent.iter().zip(want) {
        assert!(close(f64::from(*got), want, 5e-4), "{:?}", a0.extent);
    }
    assert!(close(f64::from(a0.yaw), 2.2688, 5e-5), "{}", a0.yaw);
    assert_eq!(a0.track_id, 1);
    assert_eq!(a0.label_probabilities[LABEL_CAR], 1.0);
}

#[test]
fn range_reads_match_whole_reads_across_the_chunk_boundary() {
    let ds = open_sample();
    let all = ds.agents(0..ds.num_agents()).expect("all agents");
    let cross = ds.agents(19_990..20_010).expect("across chunks");
    assert_eq!(cross.as_slice(), &all[19_990..20_010]);
    assert_eq!(ds.agents(5..5).expect("empty"), vec![]);
    let tl = ds.traffic_light_faces(0..3).expect("tl faces");
    assert!(
        tl.iter()
            .all(|t| !t.face_id.is_empty() && !t.traffic_light_id.is_empty())
    );
}

#[test]
fn loaded_scene_matches_readme_statistics() {
    let ds = open_sample();
    let scene = ds.load_scene(0).expect("scene 0");
    assert_eq!(scene.frames.len(), 248);
    assert_eq!(scene.num_tracks(), 1_653);

    let counts: Vec<usize> = scene.frames.iter().map(|f| f.agents.len()).collect();
    assert_eq!(counts.iter().sum::<usize>(), 20_802);
    assert_eq!(counts.iter().min(), Some(&52));
    assert_eq!(counts.iter().max(), Some(&145));

    let steps_ms: Vec<f64> = scene
        .frames
        .windows(2)
        .map(|w| (w[1].timestamp_ns - w[0].timestamp_ns) as f64 * 1e-6)
        .collect();
    let lo = steps_ms.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = steps_ms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert!(
        close(lo, 99.3, 0.05) && close(hi, 100.3, 0.05),
        "{lo}..{hi} ms"
    );

    let speeds: Vec<f64> = scene.frames.iter().map(|f| f.ego_speed).collect();
    let lo = speeds.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = speeds.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert!(
        close(lo, 6.2, 0.1) && close(hi, 13.2, 0.1),
        "{lo}..{hi} m/s"
    );

    let f0 = &scene.frames[0];
    assert!(close(f0.ego.x, -664.102, 5e-4) && close(f0.ego.y, 1069.474, 5e-4));
    assert!(close(f0.ego.yaw, 2.2878, 5e-5));
    let a0 = &f0.agents[0];
    assert_eq!(a0.track_id.0, 1);
    assert!(close(a0.position.x, -655.03, 5e-3) && close(a0.position.y, 1059.15, 5e-3));
    assert!(close(a0.length, 4.753, 5e-4) && close(a0.width, 1.904, 5e-4));
    assert_eq!(a0.p_car, 1.0);

    let ids: HashSet<u64> = ds
        .agents(0..ds.num_agents())
        .expect("agents")
        .iter()
        .map(|a| a.track_id)
        .collect();
    assert_eq!(ids.len(), 1_653);
}

#[test]
fn dataset_is_shareable_between_threads() {
    fn assert_sync<T: Send + Sync>() {}
    assert_sync::<ZarrDataset>();
    let ds = open_sample();
    let scenes: Vec<usize> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..2)
            .map(|_| s.spawn(|| ds.load_scene(0).map(|sc| sc.frames.len())))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("thread").expect("scene"))
            .collect()
    });
    assert_eq!(scenes, vec![248, 248]);
}
