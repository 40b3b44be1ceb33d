//! A whole Lyft zarr group: the four arrays opened together, scene loading and whole reads.
//!
//! Opening reads only metadata. [`ZarrDataset::load_scene`] reads one scene record, checks its
//! intervals, and decodes just the frame and agent chunks that scene covers, which is what lets
//! workers draw scenes from the full dataset without reading it all.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use tracing::debug;

use super::DatasetContents;
use super::array::ZarrArray;
use super::error::ZarrError;
use super::files::{Files, Folder};
use super::meta::{check_group_json, parse_json, read_file_in};
use super::records::{AgentRecord, FrameRecord, Record, SceneRecord, TrafficLightFaceRecord};
use super::validate::{IntervalSpec, check_intervals};
use crate::scene::Scene;

/// Most entries of a folder looked at for the datasets it holds: a wrong `--data` naming a
/// huge folder costs a bounded listing.
const ENTRIES_LOOKED_AT: usize = 256;

/// The zarr groups (folders with a `.zgroup`) one or two levels below `root`, sorted: what a
/// folder a dataset was unpacked in holds. At most [`ENTRIES_LOOKED_AT`] entries of each
/// folder are looked at; unreadable ones are skipped (this only words an error).
fn datasets_inside(root: &Path) -> Vec<PathBuf> {
    let folders = |dir: &Path| -> Vec<PathBuf> {
        std::fs::read_dir(dir).map_or_else(
            |_| Vec::new(),
            |entries| {
                entries
                    .take(ENTRIES_LOOKED_AT)
                    .filter_map(Result::ok)
                    .map(|e| e.path())
                    .filter(|p| p.is_dir())
                    .collect()
            },
        )
    };
    let is_group = |p: &Path| p.join(".zgroup").is_file();
    let mut found = Vec::new();
    for child in folders(root) {
        if is_group(&child) {
            found.push(child);
        } else {
            found.extend(folders(&child).into_iter().filter(|p| is_group(p)));
        }
    }
    found.sort();
    found
}

/// An opened dataset; cheap to open, `Send + Sync`, reads chunks on demand.
#[derive(Debug)]
pub struct ZarrDataset {
    /// The group's folder as errors name it.
    root: PathBuf,
    files: Arc<dyn Files>,
    scenes: ZarrArray<SceneRecord>,
    frames: ZarrArray<FrameRecord>,
    agents: ZarrArray<AgentRecord>,
    traffic_light_faces: ZarrArray<TrafficLightFaceRecord>,
}

impl ZarrDataset {
    /// Opens the zarr group at `path`: checks `.zgroup` and the four arrays' `.zarray`s.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, ZarrError> {
        let root = path.as_ref().to_path_buf();
        if !root.exists() {
            return Err(ZarrError::NotADataset {
                path: root,
                reason: "no such file or folder".into(),
            });
        }
        match Self::open_in(Arc::new(Folder(root.clone())), root.clone()) {
            Err(ZarrError::NotADataset { path, reason }) if root.is_dir() => {
                let inside = datasets_inside(&root);
                let reason = match inside.as_slice() {
                    [] => reason,
                    [one] => format!(
                        "{reason}; it holds the dataset {}: pass that folder",
                        one.display()
                    )
                    .into(),
                    many => format!(
                        "{reason}; it holds the datasets {}: pass one of those folders",
                        many.iter()
                            .map(|p| p.display().to_string())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                    .into(),
                };
                Err(ZarrError::NotADataset { path, reason })
            }
            r => r,
        }
    }

    /// Opens the zarr group whose files `files` reads (errors name them under `shown`): checks
    /// `.zgroup` and the four arrays' `.zarray`s; every later read goes through `files`.
    pub fn open_in(files: Arc<dyn Files>, shown: PathBuf) -> Result<Self, ZarrError> {
        let root = shown;
        let zgroup = root.join(".zgroup");
        let text = match read_file_in(&*files, Path::new(".zgroup"), &zgroup, ".zgroup") {
            Err(ZarrError::Missing { .. }) => {
                return Err(ZarrError::NotADataset {
                    path: root,
                    reason: "no .zgroup".into(),
                });
            }
            r => r?,
        };
        check_group_json(&zgroup, &parse_json(&zgroup, &text)?)?;
        let array = |name: &str| (files.clone(), PathBuf::from(name), root.join(name));
        let ds = Self {
            scenes: {
                let (f, r, s) = array(SceneRecord::ARRAY);
                ZarrArray::open_in(f, r, s)?
            },
            frames: {
                let (f, r, s) = array(FrameRecord::ARRAY);
                ZarrArray::open_in(f, r, s)?
            },
            agents: {
                let (f, r, s) = array(AgentRecord::ARRAY);
                ZarrArray::open_in(f, r, s)?
            },
            traffic_light_faces: {
                let (f, r, s) = array(TrafficLightFaceRecord::ARRAY);
                ZarrArray::open_in(f, r, s)?
            },
            files,
            root,
        };
        debug!(
            path = %ds.root.display(),
            scenes = ds.num_scenes(),
            frames = ds.num_frames(),
            agents = ds.num_agents(),
            traffic_light_faces = ds.num_traffic_light_faces(),
            "opened zarr dataset"
        );
        Ok(ds)
    }

    /// The group's folder.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// The group attributes of `.zattrs` (empty when the file is absent), where writers such
    /// as `drfsearch augment` keep provenance.
    pub fn attributes(&self) -> Result<serde_json::Map<String, serde_json::Value>, ZarrError> {
        let file = self.root.join(".zattrs");
        match self.files.read(Path::new(".zattrs")) {
            Ok(text) => parse_attributes(&file, &text),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Default::default()),
            Err(e) => Err(ZarrError::io(&file, e)),
        }
    }

    pub fn num_scenes(&self) -> usize {
        self.scenes.len()
    }

    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }

    pub fn num_agents(&self) -> usize {
        self.agents.len()
    }

    pub fn num_traffic_light_faces(&self) -> usize {
        self.traffic_light_faces.len()
    }

    /// The scenes array (chunking, codec, raw chunk access).
    pub fn scenes_array(&self) -> &ZarrArray<SceneRecord> {
        &self.scenes
    }

    pub fn frames_array(&self) -> &ZarrArray<FrameRecord> {
        &self.frames
    }

    pub fn agents_array(&self) -> &ZarrArray<AgentRecord> {
        &self.agents
    }

    pub fn traffic_light_faces_array(&self) -> &ZarrArray<TrafficLightFaceRecord> {
        &self.traffic_light_faces
    }

    /// Every scene record.
    pub fn scenes(&self) -> Result<Vec<SceneRecord>, ZarrError> {
        self.scenes.read_all()
    }

    /// One scene record.
    pub fn scene(&self, index: usize) -> Result<SceneRecord, ZarrError> {
        if index >= self.scenes.len() {
            return Err(ZarrError::SceneIndex {
                path: self.scenes.dir().to_path_buf(),
                index,
                count: self.scenes.len(),
            });
        }
        self.scenes
            .read(index..index + 1)?
            .pop()
            .ok_or_else(|| ZarrError::SceneIndex {
                path: self.scenes.dir().to_path_buf(),
                index,
                count: self.scenes.len(),
            })
    }

    /// Frame records `range` (global indices).
    pub fn frames(&self, range: Range<usize>) -> Result<Vec<FrameRecord>, ZarrError> {
        self.frames.read(range)
    }

    /// Agent records `range` (global indices).
    pub fn agents(&self, range: Range<usize>) -> Result<Vec<AgentRecord>, ZarrError> {
        self.agents.read(range)
    }

    /// Traffic-light-face records `range` (global indices).
    pub fn traffic_light_faces(
        &self,
        range: Range<usize>,
    ) -> Result<Vec<TrafficLightFaceRecord>, ZarrError> {
        self.traffic_light_faces.read(range)
    }

    fn scene_interval_spec(&self) -> IntervalSpec<'_> {
        IntervalSpec {
            path: self.scenes.dir(),
            field: "frame_index_interval",
            target: FrameRecord::ARRAY,
            target_len: self.frames.len(),
        }
    }

    fn frame_interval_specs(&self) -> [IntervalSpec<'_>; 2] {
        [
            IntervalSpec {
                path: self.frames.dir(),
                field: "agent_index_interval",
                target: AgentRecord::ARRAY,
                target_len: self.agents.len(),
            },
            IntervalSpec {
                path: self.frames.dir(),
                field: "traffic_light_faces_index_interval",
                target: TrafficLightFaceRecord::ARRAY,
                target_len: self.traffic_light_faces.len(),
            },
        ]
    }

    /// Loads scene `index`: checks its frame interval and its frames' agent and traffic-light
    /// intervals, reads only the frames and agents it covers, and builds the [`Scene`].
    pub fn load_scene(&self, index: usize) -> Result<Scene, ZarrError> {
        let record = self.scene(index)?;
        let frame_range = check_intervals(
            self.scene_interval_spec(),
            index,
            [record.frame_index_interval],
        )?
        .map_or(0..0, |[s, e]| s..e);
        let frames = self.frames.read(frame_range.clone())?;
        let [agent_spec, tl_spec] = self.frame_interval_specs();
        let agents_range = check_intervals(
            agent_spec,
            frame_range.start,
            frames.iter().map(|f| f.agent_index_interval),
        )?
        .map_or(0..0, |[s, e]| s..e);
        check_intervals(
            tl_spec,
            frame_range.start,
            frames.iter().map(|f| f.traffic_light_faces_index_interval),
        )?;
        let agents = self.agents.read(agents_range.clone())?;
        debug!(
            scene = index,
            frames = frames.len(),
            agents = agents.len(),
            "loaded scene"
        );
        Scene::from_records(index, &record, &frames, &agents, agents_range.start as i64).map_err(
            |source| ZarrError::Scene {
                path: self.root.clone(),
                cause: source,
            },
        )
    }

    /// Reads the whole dataset and checks every interval (see [`check_contents`]).
    pub fn read_all(&self) -> Result<DatasetContents, ZarrError> {
        let contents = DatasetContents {
            scenes: self.scenes.read_all()?,
            frames: self.frames.read_all()?,
            agents: self.agents.read_all()?,
            traffic_light_faces: self.traffic_light_faces.read_all()?,
        };
        check_contents(&self.root, &contents)?;
        Ok(contents)
    }
}

/// Parses the text of the group's `.zattrs` read from `file` (named in errors): a JSON object.
pub fn parse_attributes(
    file: &Path,
    text: &[u8],
) -> Result<serde_json::Map<String, serde_json::Value>, ZarrError> {
    match serde_json::from_slice(text) {
        Ok(serde_json::Value::Object(m)) => Ok(m),
        Ok(_) => Err(ZarrError::InvalidMetadata {
            path: file.to_path_buf(),
            problem: "attributes are not a JSON object".into(),
        }),
        Err(e) => Err(ZarrError::InvalidMetadata {
            path: file.to_path_buf(),
            problem: e.to_string(),
        }),
    }
}

/// Checks that the scenes' frame intervals and the frames' agent and traffic-light intervals
/// of `contents` are ordered, in range and contiguous; errors name `root`'s array folders.
pub fn check_contents(root: &Path, contents: &DatasetContents) -> Result<(), ZarrError> {
    let scenes_dir = root.join(SceneRecord::ARRAY);
    let frames_dir = root.join(FrameRecord::ARRAY);
    check_intervals(
        IntervalSpec {
            path: &scenes_dir,
            field: "frame_index_interval",
            target: FrameRecord::ARRAY,
            target_len: contents.frames.len(),
        },
        0,
        contents.scenes.iter().map(|s| s.frame_index_interval),
    )?;
    check_intervals(
        IntervalSpec {
            path: &frames_dir,
            field: "agent_index_interval",
            target: AgentRecord::ARRAY,
            target_len: contents.agents.len(),
        },
        0,
        contents.frames.iter().map(|f| f.agent_index_interval),
    )?;
    check_intervals(
        IntervalSpec {
            path: &frames_dir,
            field: "traffic_light_faces_index_interval",
            target: TrafficLightFaceRecord::ARRAY,
            target_len: contents.traffic_light_faces.len(),
        },
        0,
        contents
            .frames
            .iter()
            .map(|f| f.traffic_light_faces_index_interval),
    )?;
    Ok(())
}
