//! The default dataset, decided at run time.
//!
//! Every dataset argument (`--data`, `DRFSEARCH_DATA`) falls back to the real Lyft sample when
//! it is not given. That fallback is looked up when the command runs, never compiled in: an
//! installed `drfsearch` (a container image, a copied binary) must neither open nor print the
//! build machine's checkout. In order:
//!
//! 1. `DRFSEARCH_LYFT_SAMPLE` (the variable the tests and CI use for the sample's folder);
//! 2. `shared/data/lyft-sample/single_scene.zarr` beside a checkout: in the current directory
//!    or one of its parents, then beside the executable or one of its parents (so `cargo run`
//!    and `target/release/drfsearch` in a checkout with `../shared/` find it);
//! 3. otherwise nothing: the commands that read scenes there and then (`cycle`, `up --submit`,
//!    `search`, `simulate`, `render`, `inspect`, `bench-up`, `chaos`) write the embedded
//!    synthetic default ([`SyntheticDefault`], through [`named_sample_or_synthetic`]) and say
//!    so in one line, so that they run for someone who has only the binary; the others stop
//!    with an error that says how to name a dataset or make one: their output names its
//!    dataset for a later command (`critical`'s picks, `augment`, `export`, `eval`, `train`'s
//!    checkpoint), or another process reads it (`submit`, a trainer's `--train-data`).
//!
//! Every command resolves its dataset and opens it ([`open`]) before any work starts, so a
//! wrong path fails at once with what was expected there ("not a Lyft zarr dataset (no
//! .zgroup)"), never halfway through.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use crate::zarr::{ZarrDataset, ZarrError};

/// A dataset a command names that cannot be used; each message names the flag and the path.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{flag} {}", path.display())]
    Open {
        flag: String,
        path: PathBuf,
        source: Box<ZarrError>,
    },
    #[error("{flag}: scene {scene} is not in {} ({scenes} scenes, 0-{})", path.display(), scenes.saturating_sub(1))]
    NoScene {
        flag: String,
        scene: usize,
        path: PathBuf,
        scenes: usize,
    },
    #[error("{flag}: scene {scene} is not in {} ({scenes} scenes)", path.display())]
    NotInDataset {
        flag: String,
        scene: usize,
        path: PathBuf,
        scenes: usize,
    },
    #[error("{}: loading scene {scene}", path.display())]
    LoadScene {
        path: PathBuf,
        scene: usize,
        source: Box<ZarrError>,
    },
    #[cfg(any(test, feature = "synth"))]
    #[error(transparent)]
    Synth(#[from] crate::synth::SynthError),
    #[error("writing the synthetic dataset {}", path.display())]
    WriteSynthetic {
        path: PathBuf,
        source: Box<ZarrError>,
    },
}

/// The variable that names the sample's folder (also read by `testdata` in tests).
pub const SAMPLE_ENV: &str = "DRFSEARCH_LYFT_SAMPLE";

/// Where the sample lies relative to the folder that holds a checkout and `shared/`.
pub const SAMPLE_BESIDE_CHECKOUT: &str = "shared/data/lyft-sample/single_scene.zarr";

/// No dataset was named and no sample was found.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error(
    "no dataset given: pass --data PATH or set DRFSEARCH_DATA (no Lyft sample in \
     {SAMPLE_ENV}, nor at {SAMPLE_BESIDE_CHECKOUT} above the current directory or the \
     executable; `drfsearch synth --out synth.zarr` writes synthetic scenes to pass instead)"
)]
pub struct NoDefaultDataset;

/// Where a command's dataset comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Resolved {
    /// Named by a flag or `DRFSEARCH_DATA`.
    Named(PathBuf),
    /// The real sample, found at run time.
    Sample(PathBuf),
    /// Nothing named and no sample found.
    NotFound,
}

impl Resolved {
    /// The dataset's path, when there is one.
    pub fn path(&self) -> Option<&Path> {
        match self {
            Self::Named(p) | Self::Sample(p) => Some(p),
            Self::NotFound => None,
        }
    }
}

/// `explicit`, else the sample found from this process's environment, else
/// [`Resolved::NotFound`].
pub fn resolve(explicit: Option<&Path>) -> Resolved {
    match explicit {
        Some(p) => Resolved::Named(p.to_path_buf()),
        None => default_dataset().map_or(Resolved::NotFound, Resolved::Sample),
    }
}

/// The dataset the main commands run on when none is named and no sample is found: seeded
/// synthetic scenes in the Lyft format, generated in a second or two, the same bits on every
/// machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SyntheticDefault {
    pub scenes: usize,
    pub seed: u64,
}

impl SyntheticDefault {
    /// What the shipped base policy (`assets/policies/`) was trained on.
    pub const SHIPPED: SyntheticDefault = SyntheticDefault {
        scenes: 60,
        seed: 101,
    };

    /// The one line a command prints when it falls back to this dataset.
    pub fn notice(&self) -> String {
        format!(
            "no Lyft sample found; using {} synthetic scenes, seed {}; pass --data to use yours",
            self.scenes, self.seed
        )
    }

    /// Generates the scenes and writes them to `path` (replacing what is there: the same
    /// configuration always gives the same dataset).
    #[cfg(any(test, feature = "synth"))]
    pub fn write(&self, path: &Path) -> Result<(), DatasetError> {
        let contents = crate::synth::generate(&crate::synth::SynthConfig {
            num_scenes: self.scenes,
            seed: self.seed,
            ..Default::default()
        })?;
        crate::zarr::write_dataset(
            path,
            &contents,
            &crate::zarr::WriteOptions {
                overwrite: true,
                ..Default::default()
            },
        )
        .map_err(|source| DatasetError::WriteSynthetic {
            path: path.to_path_buf(),
            source: Box::new(source),
        })
    }
}

/// The dataset a command reads: the one named, the sample, or (with neither) the synthetic
/// default written for this command. A synthetic dataset written to a temporary folder is
/// removed when this value is dropped, so a command that only reads leaves nothing behind.
#[cfg(any(test, feature = "synth"))]
#[derive(Debug)]
pub struct Chosen {
    path: PathBuf,
    synthetic: Option<SyntheticDefault>,
    _temp: Option<tempfile::TempDir>,
}

#[cfg(any(test, feature = "synth"))]
impl Chosen {
    /// Where the dataset is, while this value lives.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The line to print when the synthetic default stands in for a dataset; `None` otherwise.
    pub fn notice(&self) -> Option<String> {
        self.synthetic.as_ref().map(SyntheticDefault::notice)
    }
}

/// `explicit`, else the sample, else [`SyntheticDefault::SHIPPED`] (generated in a second or
/// two) written to `synthetic_path`, which is kept (a service serves it to other processes),
/// or, without one, to a temporary folder that the returned value owns.
#[cfg(any(test, feature = "synth"))]
pub fn named_sample_or_synthetic(
    explicit: Option<&Path>,
    synthetic_path: Option<&Path>,
) -> Result<Chosen, DatasetError> {
    choose(resolve(explicit), synthetic_path)
}

/// The dataset `resolved` names, or the synthetic default written as
/// [`named_sample_or_synthetic`] says.
#[cfg(any(test, feature = "synth"))]
fn choose(resolved: Resolved, synthetic_path: Option<&Path>) -> Result<Chosen, DatasetError> {
    if let Some(path) = resolved.path() {
        return Ok(Chosen {
            path: path.to_path_buf(),
            synthetic: None,
            _temp: None,
        });
    }
    let (path, temp) = match synthetic_path {
        Some(p) => (p.to_path_buf(), None),
        None => {
            let temp = tempfile::Builder::new()
                .prefix("drfsearch-synth-")
                .tempdir()
                .map_err(|cause| DatasetError::WriteSynthetic {
                    path: std::env::temp_dir(),
                    source: Box::new(ZarrError::Io {
                        path: std::env::temp_dir(),
                        cause,
                    }),
                })?;
            (temp.path().join("synth.zarr"), Some(temp))
        }
    };
    let synthetic = SyntheticDefault::SHIPPED;
    synthetic.write(&path)?;
    Ok(Chosen {
        path,
        synthetic: Some(synthetic),
        _temp: temp,
    })
}

/// Opens the dataset `flag` names at `path`, so that a wrong path fails before any work starts
/// with what was expected there (the reader's error names the path and the problem).
pub fn open(flag: &str, path: &Path) -> Result<ZarrDataset, DatasetError> {
    ZarrDataset::open(path).map_err(|source| DatasetError::Open {
        flag: flag.to_string(),
        path: path.to_path_buf(),
        source: Box::new(source),
    })
}

/// Checks that every scene index in `scenes` is in the dataset `flag` names.
pub fn check_scenes(
    flag: &str,
    ds: &ZarrDataset,
    scenes: impl IntoIterator<Item = usize>,
) -> Result<(), DatasetError> {
    let n = ds.num_scenes();
    match scenes.into_iter().find(|&s| s >= n) {
        Some(scene) => Err(DatasetError::NoScene {
            flag: flag.to_string(),
            scene,
            path: ds.path().to_path_buf(),
            scenes: n,
        }),
        None => Ok(()),
    }
}

/// Opens the dataset at `path` (named by `--data`) and loads the scenes `which` lists (those
/// `flag` names; `None`: every scene), in that order.
pub fn load_scenes(
    flag: &str,
    path: &Path,
    which: Option<&[usize]>,
) -> Result<Vec<crate::scene::Scene>, DatasetError> {
    let ds = open("--data", path)?;
    let n = ds.num_scenes();
    let indices: Vec<usize> = which.map_or_else(|| (0..n).collect(), <[usize]>::to_vec);
    indices
        .into_iter()
        .map(|scene| {
            if scene >= n {
                return Err(DatasetError::NotInDataset {
                    flag: flag.to_string(),
                    scene,
                    path: path.to_path_buf(),
                    scenes: n,
                });
            }
            ds.load_scene(scene)
                .map_err(|source| DatasetError::LoadScene {
                    path: path.to_path_buf(),
                    scene,
                    source: Box::new(source),
                })
        })
        .collect()
}

/// `explicit` (the flag or `DRFSEARCH_DATA`, which clap reads), else the sample found at run
/// time (see the module doc).
pub fn dataset_or_default(explicit: Option<&Path>) -> Result<PathBuf, NoDefaultDataset> {
    match explicit {
        Some(p) => Ok(p.to_path_buf()),
        None => default_dataset(),
    }
}

/// The sample found from this process's environment, current directory and executable.
pub fn default_dataset() -> Result<PathBuf, NoDefaultDataset> {
    let mut starts = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        starts.push(cwd);
    }
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(Path::to_path_buf))
    {
        starts.push(dir);
    }
    find_sample(std::env::var_os(SAMPLE_ENV), &starts)
}

/// The lookup itself, with its inputs explicit: `env_sample` wins when set (even if the folder
/// is missing, so the error that follows names it); otherwise the first of `starts` and their
/// ancestors under which [`SAMPLE_BESIDE_CHECKOUT`] is a zarr group.
pub fn find_sample(
    env_sample: Option<OsString>,
    starts: &[PathBuf],
) -> Result<PathBuf, NoDefaultDataset> {
    if let Some(p) = env_sample.filter(|p| !p.is_empty()) {
        return Ok(PathBuf::from(p));
    }
    starts
        .iter()
        .flat_map(|s| s.ancestors())
        .map(|a| a.join(SAMPLE_BESIDE_CHECKOUT))
        .find(|p| is_zarr(p))
        .ok_or(NoDefaultDataset)
}

/// A Lyft zarr folder: a group, or at least its `scenes` array.
fn is_zarr(p: &Path) -> bool {
    p.join(".zgroup").is_file() || p.join("scenes/.zarray").is_file()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A folder laid out like a machine with a checkout and `shared/` beside it.
    fn layout() -> (tempfile::TempDir, PathBuf, PathBuf) {
        let root = tempfile::tempdir().expect("tempdir");
        let sample = root.path().join(SAMPLE_BESIDE_CHECKOUT);
        std::fs::create_dir_all(&sample).expect("mkdir");
        std::fs::write(sample.join(".zgroup"), "{\"zarr_format\": 2}").expect("zgroup");
        let deep = root.path().join("checkout/target/release");
        std::fs::create_dir_all(&deep).expect("mkdir");
        (root, sample, deep)
    }

    #[test]
    fn the_sample_beside_a_checkout_is_found_from_inside_it() {
        let (_root, sample, deep) = layout();
        assert_eq!(
            find_sample(None, std::slice::from_ref(&deep)),
            Ok(sample.clone())
        );
        // The executable's folder is the second place to look.
        let elsewhere = tempfile::tempdir().expect("tempdir");
        assert_eq!(
            find_sample(None, &[elsewhere.path().to_path_buf(), deep]),
            Ok(sample)
        );
    }

    #[test]
    fn the_environment_wins_and_an_explicit_path_wins_over_everything() {
        let (_root, _sample, deep) = layout();
        let named = PathBuf::from("/data/full.zarr");
        assert_eq!(
            find_sample(Some(named.clone().into_os_string()), &[deep]),
            Ok(named.clone())
        );
        assert_eq!(dataset_or_default(Some(named.as_path())), Ok(named));
    }

    /// An installed binary far from any checkout says how to name a dataset, and the message
    /// carries no path at all (in particular not the build machine's source tree).
    #[test]
    fn without_a_sample_the_error_names_the_flag_and_no_path() {
        let nowhere = tempfile::tempdir().expect("tempdir");
        let err = find_sample(Some(OsString::new()), &[nowhere.path().to_path_buf()])
            .expect_err("no sample there");
        let msg = err.to_string();
        assert!(
            msg.contains("--data PATH") && msg.contains("DRFSEARCH_DATA"),
            "{msg}"
        );
        assert!(!msg.contains(env!("CARGO_MANIFEST_DIR")), "{msg}");
        assert!(
            !msg.contains(&nowhere.path().display().to_string()),
            "{msg}"
        );
        // A folder named like the sample that is not a zarr does not count.
        std::fs::create_dir_all(nowhere.path().join(SAMPLE_BESIDE_CHECKOUT)).expect("mkdir");
        assert_eq!(
            find_sample(None, &[nowhere.path().to_path_buf()]),
            Err(NoDefaultDataset)
        );
        assert!(msg.contains("`drfsearch synth --out synth.zarr`"), "{msg}");
    }

    /// With nothing named and no sample, a command reads the shipped synthetic default from a
    /// temporary folder that goes with the value, or from the path the caller keeps; a named
    /// dataset is passed through as it is, unopened and unannounced.
    #[test]
    fn without_a_dataset_the_synthetic_default_stands_in_and_leaves_nothing_behind() {
        let temp = choose(Resolved::NotFound, None).expect("synthetic");
        assert_eq!(temp.notice(), Some(SyntheticDefault::SHIPPED.notice()));
        let ds = open("--data", temp.path()).expect("a Lyft dataset");
        assert_eq!(ds.num_scenes(), SyntheticDefault::SHIPPED.scenes);
        let folder = temp.path().parent().expect("its folder").to_path_buf();
        drop(temp);
        assert!(!folder.exists(), "{} left behind", folder.display());

        let kept = tempfile::tempdir().expect("tempdir");
        let at = kept.path().join("synth.zarr");
        let chosen = choose(Resolved::NotFound, Some(&at)).expect("synthetic");
        assert_eq!(chosen.path(), at);
        drop(chosen);
        assert!(at.join(".zgroup").is_file(), "the caller's path is kept");

        let named = PathBuf::from("/data/full.zarr");
        let chosen = choose(Resolved::Named(named.clone()), None).expect("named");
        assert_eq!((chosen.path(), chosen.notice()), (named.as_path(), None));
    }
}
