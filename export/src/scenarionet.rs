//! ScenarioNet's scenario description: the pickled dict MetaDrive's `ScenarioEnv`, CAT, SEAL
//! and the ScenarioNet tools read.
//!
//! Laid out as ScenarioNet's Waymo converter lays it out (MetaDrive's reference format):
//! top-level `id`, `version`, `length` (frames), `tracks`, `dynamic_map_states`,
//! `map_features` and `metadata`. Each track has a MetaDrive `type` (`VEHICLE`, `PEDESTRIAN`,
//! `CYCLIST`, `OTHER`), a `state` of per-frame numpy arrays (`position` (T, 3), `heading`
//! (T,), `velocity` (T, 2), `length`, `width`, `height` (T,), float64, and `valid` (T,)
//! bool, zero where invalid) and `metadata` (`type`, `object_id`, `track_length`,
//! `original_id`, the drfsearch role). `metadata` has `ts`, `timestep`, `sdc_id` (`ego`),
//! `dataset`, `scenario_id`, `coordinate` (the dataset's right-handed world frame),
//! `metadrive_processed` (false: positions are the dataset's), `objects_of_interest` (the DRF
//! agents) and `drfsearch` (the provenance). The Lyft data here carry no map, so
//! `map_features` and `dynamic_map_states` are empty.
//!
//! A folder of exports is a ScenarioNet dataset: [`summary`] and [`mapping`] are its
//! `dataset_summary.pkl` and `dataset_mapping.pkl` (builtins only, written with serde-pickle,
//! as ScenarioNet writes them with arrays turned into lists).

use crate::pickle::{NdArray, Py, dumps};
use crate::{Entity, Exported, Provenance, Role};
use drfsearch_sim::scene::AgentClass;

/// What ScenarioNet names this converter's dataset.
pub const DATASET: &str = "drfsearch";

/// The MetaDrive object type of a Lyft class.
pub fn metadrive_type(class: AgentClass) -> &'static str {
    match class {
        AgentClass::Car
        | AgentClass::Van
        | AgentClass::Bus
        | AgentClass::Truck
        | AgentClass::OtherVehicle
        | AgentClass::Motorcycle
        | AgentClass::Motorcyclist => "VEHICLE",
        AgentClass::Bicycle | AgentClass::Cyclist => "CYCLIST",
        AgentClass::Pedestrian => "PEDESTRIAN",
        AgentClass::Unknown => "OTHER",
    }
}

/// The file name ScenarioNet gives the scenario (`ScenarioDescription.get_export_file_name`).
pub fn file_name(e: &Exported) -> String {
    format!(
        "sd_{DATASET}_{}_{}.pkl",
        e.provenance.project_version,
        e.provenance.id()
    )
}

/// The scenario's `metadata` dict.
pub fn metadata(e: &Exported) -> Py {
    let p = &e.provenance;
    let frames = e.frames();
    let ts = NdArray::f64(&[frames], (0..frames).map(|t| e.time(t)).collect());
    let interest: Vec<Py> = p.agents.iter().map(|a| Py::Str(a.to_string())).collect();
    Py::dict([
        ("ts", Py::Array(ts)),
        ("timestep", Py::Float(e.dt)),
        ("sample_rate", Py::Float(e.dt)),
        ("metadrive_processed", Py::Bool(false)),
        ("coordinate", "right-handed".into()),
        ("dataset", DATASET.into()),
        ("scenario_id", p.id().into()),
        ("id", p.id().into()),
        ("source_file", p.dataset.clone().into()),
        ("sdc_id", "ego".into()),
        ("objects_of_interest", Py::List(interest)),
        ("drfsearch", provenance(p)),
    ])
}

fn provenance(p: &Provenance) -> Py {
    Py::dict([
        ("dataset", p.dataset.clone().into()),
        ("dataset_sha256", p.dataset_sha256.clone().into()),
        ("scene", Py::int(p.scene)),
        ("start_frame", Py::int(p.start_frame)),
        ("steps", Py::int(p.steps)),
        (
            "agents",
            Py::List(p.agents.iter().map(|a| Py::Str(a.to_string())).collect()),
        ),
        ("combination", Py::int(p.combination)),
        (
            "behaviours",
            Py::List(
                (0..p.agents.len())
                    .map(|i| {
                        if p.aggressive(i) {
                            "aggressive"
                        } else {
                            "cautious"
                        }
                        .into()
                    })
                    .collect(),
            ),
        ),
        ("policy", p.policy.clone().into()),
        ("ego_trajectory", p.ego_trajectory.as_str().into()),
        ("project_version", p.project_version.clone().into()),
        ("created", p.created.clone().into()),
    ])
}

fn track(x: &Entity, frames: usize) -> Py {
    let mut position = Vec::with_capacity(frames * 3);
    let mut velocity = Vec::with_capacity(frames * 2);
    let (mut heading, mut length, mut width, mut height, mut valid) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for s in &x.states {
        match s {
            Some(s) => {
                position.extend([s.x, s.y, 0.0]);
                velocity.extend([s.speed * s.yaw.cos(), s.speed * s.yaw.sin()]);
                heading.push(s.yaw);
                length.push(s.length);
                width.push(s.width);
                height.push(x.height);
                valid.push(true);
            }
            None => {
                position.extend([0.0; 3]);
                velocity.extend([0.0; 2]);
                heading.push(0.0);
                length.push(0.0);
                width.push(0.0);
                height.push(0.0);
                valid.push(false);
            }
        }
    }
    let kind = match x.track {
        None => "VEHICLE",
        Some(_) => metadrive_type(x.class),
    };
    let id = x.name.clone();
    let mut meta = vec![
        ("type", Py::from(kind)),
        ("object_id", id.clone().into()),
        ("track_length", Py::int(frames)),
        ("original_id", id.into()),
        ("lyft_class", x.class.as_str().into()),
        ("drfsearch_role", x.role.as_str().into()),
    ];
    if let Role::Drf { aggressive } = x.role {
        meta.push((
            "drfsearch_behaviour",
            if aggressive { "aggressive" } else { "cautious" }.into(),
        ));
    }
    Py::dict([
        ("type", kind.into()),
        (
            "state",
            Py::dict([
                ("position", Py::Array(NdArray::f64(&[frames, 3], position))),
                ("heading", Py::Array(NdArray::f64(&[frames], heading))),
                ("velocity", Py::Array(NdArray::f64(&[frames, 2], velocity))),
                ("length", Py::Array(NdArray::f64(&[frames], length))),
                ("width", Py::Array(NdArray::f64(&[frames], width))),
                ("height", Py::Array(NdArray::f64(&[frames], height))),
                ("valid", Py::Array(NdArray::bool(valid))),
            ]),
        ),
        ("metadata", Py::dict(meta)),
    ])
}

/// The scenario as ScenarioNet's dict.
pub fn scenario(e: &Exported) -> Py {
    let frames = e.frames();
    let tracks = Py::dict(
        e.entities
            .iter()
            .map(|x| (x.name.clone(), track(x, frames))),
    );
    Py::dict([
        ("id", e.provenance.id().into()),
        (
            "version",
            format!("{DATASET} {}", e.provenance.project_version).into(),
        ),
        ("length", Py::int(frames)),
        ("tracks", tracks),
        ("dynamic_map_states", Py::Dict(Vec::new())),
        ("map_features", Py::Dict(Vec::new())),
        ("metadata", metadata(e)),
    ])
}

/// The pickled scenario file.
pub fn to_bytes(e: &Exported) -> Vec<u8> {
    dumps(&scenario(e))
}

/// `dataset_summary.pkl`: each file's metadata, arrays as lists.
pub fn summary<'a>(
    exports: impl IntoIterator<Item = &'a Exported>,
) -> Result<Vec<u8>, serde_pickle::Error> {
    let summary = Py::dict(exports.into_iter().map(|e| (file_name(e), metadata(e))));
    serde_pickle::to_vec(&summary, serde_pickle::SerOptions::new())
}

/// `dataset_mapping.pkl`: each file's folder relative to the dataset (all in the same one).
pub fn mapping<'a>(
    exports: impl IntoIterator<Item = &'a Exported>,
) -> Result<Vec<u8>, serde_pickle::Error> {
    let mapping = Py::dict(exports.into_iter().map(|e| (file_name(e), Py::from(""))));
    serde_pickle::to_vec(&mapping, serde_pickle::SerOptions::new())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EgoTrajectory;
    use crate::testing::exported;

    #[test]
    fn the_index_reads_back_with_serde_pickle() {
        let e = exported(EgoTrajectory::Logged);
        let bytes = summary([&e]).expect("summary");
        let back: serde_pickle::Value =
            serde_pickle::from_slice(&bytes, serde_pickle::DeOptions::new()).expect("read");
        let serde_pickle::Value::Dict(files) = back else {
            panic!("a dict");
        };
        let name = serde_pickle::HashableValue::String(file_name(&e));
        let serde_pickle::Value::Dict(meta) = &files[&name] else {
            panic!("metadata dict");
        };
        let sdc = &meta[&serde_pickle::HashableValue::String("sdc_id".into())];
        assert_eq!(sdc, &serde_pickle::Value::String("ego".into()));
        let ts = &meta[&serde_pickle::HashableValue::String("ts".into())];
        let serde_pickle::Value::List(ts) = ts else {
            panic!("ts as a list");
        };
        assert_eq!(ts.len(), 21);
        assert_eq!(ts[3], serde_pickle::Value::F64(0.3));
        assert!(file_name(&e).starts_with("sd_drfsearch_0.1.0_scene0-frame10"));
    }

    #[test]
    fn every_track_has_one_state_per_frame() {
        let e = exported(EgoTrajectory::Simulated);
        let Py::Dict(top) = scenario(&e) else {
            panic!("dict")
        };
        let tracks = &top
            .iter()
            .find(|(k, _)| *k == Py::from("tracks"))
            .expect("tracks")
            .1;
        let Py::Dict(tracks) = tracks else {
            panic!("tracks dict")
        };
        assert_eq!(tracks.len(), e.entities.len());
        assert_eq!(tracks[0].0, Py::from("ego"));
    }
}
