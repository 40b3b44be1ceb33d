//! The client's command-line arguments (the `clap` feature): where the coordinator listens
//! and what a client presents to it ([`CoordinatorAddr`]: its token and TLS files, read when
//! connecting), and what a batch of dataset references searches ([`BatchArgs`] ->
//! `SubmitBatchRequest`), shared by `submit`, `up --submit` and `chaos`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use drfsearch_sim::dataset::{self, DatasetError, NoDefaultDataset};
use drfsearch_sim::flags::{IndexList, Steps, parse_list};

use crate::MAX_MESSAGE_BYTES;
use crate::client::{Channel, ClientError, ClientSecurity, ClientTls, Token};
use crate::v1 as pb;
use crate::v1::search_service_client::SearchServiceClient;
use crate::v1::work_service_client::WorkServiceClient;

/// The client's token or TLS files could not be read, or the coordinator not reached.
#[derive(Debug, thiserror::Error)]
pub enum FlagsError {
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error("connecting to the coordinator at {url}")]
    Connect {
        url: String,
        source: tonic::transport::Error,
    },
}

/// Where the coordinator listens, and what this client presents to it.
#[derive(Debug, Clone, clap::Args)]
pub struct CoordinatorAddr {
    /// The coordinator's gRPC endpoint (`https://` for TLS).
    #[arg(
        long = "coordinator",
        default_value = "http://127.0.0.1:50051",
        env = "DRFSEARCH_COORDINATOR"
    )]
    pub url: String,
    /// File holding this client's bearer token (its first line; `#` comments skipped). Without
    /// it the token is read from the DRFSEARCH_TOKEN variable, if set; never from an argument.
    #[arg(long, env = "DRFSEARCH_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// PEM file of the CA that signed the coordinator's certificate (`https://` URLs; default:
    /// the system's roots).
    #[arg(long, env = "DRFSEARCH_CA_FILE")]
    pub ca_file: Option<PathBuf>,
    /// PEM client certificate, for a coordinator that requires one from workers (mutual TLS).
    #[arg(long, env = "DRFSEARCH_CLIENT_CERT", requires = "client_key")]
    pub client_cert: Option<PathBuf>,
    /// PEM key of `--client-cert`.
    #[arg(long, env = "DRFSEARCH_CLIENT_KEY", requires = "client_cert")]
    pub client_key: Option<PathBuf>,
}

impl CoordinatorAddr {
    /// The token and TLS settings the flags (and DRFSEARCH_TOKEN) name, read now.
    pub fn security(&self) -> Result<ClientSecurity, FlagsError> {
        Ok(ClientSecurity {
            token: Token::from_file_or_env(self.token_file.as_deref())?,
            tls: ClientTls::from_files(
                self.ca_file.as_deref(),
                self.client_cert.as_deref(),
                self.client_key.as_deref(),
            )?,
        })
    }

    pub async fn connect(&self) -> Result<SearchServiceClient<Channel>, FlagsError> {
        Ok(
            SearchServiceClient::new(channel(&self.url, &self.security()?).await?)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
    }

    /// A WorkService client (`publish` sends a policy's weights in one PublishPolicy message,
    /// so it needs the same limit as the server's `max_message_bytes`).
    pub async fn connect_work(&self) -> Result<WorkServiceClient<Channel>, FlagsError> {
        Ok(
            WorkServiceClient::new(channel(&self.url, &self.security()?).await?)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
    }
}

/// A connected channel to the coordinator at `url`.
async fn channel(url: &str, security: &ClientSecurity) -> Result<Channel, FlagsError> {
    let endpoint = security
        .endpoint(url)?
        .connect_timeout(Duration::from_secs(10));
    security
        .connect(endpoint)
        .await
        .map_err(|source| FlagsError::Connect {
            url: url.to_string(),
            source,
        })
}

/// What to search: scenes of a dataset and the search settings.
#[derive(Debug, Clone, clap::Args)]
pub struct BatchArgs {
    /// Lyft-format zarr dataset, as the coordinator sees it (default: the real sample); with
    /// `submit --inline`, as this machine sees it.
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// Scene indices: a list and/or ranges, e.g. `0,2,5-7`.
    #[arg(long, default_value = "0", value_parser = parse_list, env = "DRFSEARCH_SCENES")]
    pub scenes: IndexList,
    /// Start frames of the windows (every scene gets one window per start), e.g. `10,60`.
    #[arg(long, default_value = "10", value_parser = parse_list, env = "DRFSEARCH_START")]
    pub start: IndexList,
    #[command(flatten)]
    pub steps: Steps,
    /// M: agents given a DRF behaviour (2^M combinations per scene).
    #[arg(long, default_value_t = 6, env = "DRFSEARCH_AGENTS")]
    pub agents: u32,
    /// Only vehicles within this distance of the ego at the first step (m).
    #[arg(long, default_value_t = 60.0, env = "DRFSEARCH_RADIUS")]
    pub radius: f64,
    /// Search with fewer agents when a scene has fewer candidates.
    #[arg(long, env = "DRFSEARCH_ALLOW_FEWER")]
    pub allow_fewer: bool,
    /// Policy version to search against (see the coordinator's registered versions).
    #[arg(
        long = "policy",
        default_value = "replay",
        env = "DRFSEARCH_POLICY_VERSION"
    )]
    pub policy_version: String,
    /// Idempotency key: resubmitting with the same key and body returns the same batch.
    #[arg(long = "key", env = "DRFSEARCH_IDEMPOTENCY_KEY")]
    pub idempotency_key: Option<String>,
    /// A label for the batch.
    #[arg(long, default_value = "", env = "DRFSEARCH_LABEL")]
    pub label: String,
    /// Keep the per-frame series (displacement, distance to reference, speed difference, ego
    /// risk) of only the K most critical combinations of each scene in the results database
    /// (1: the critical pick only); cost terms and verdicts stay for every combination.
    /// Unset: every combination keeps its series.
    #[arg(long, value_name = "K", env = "DRFSEARCH_KEEP_SERIES",
          value_parser = clap::value_parser!(u32).range(1..))]
    pub keep_series: Option<u32>,
}

impl BatchArgs {
    /// The dataset the batch's references name, as an absolute path: `--data` or the sample
    /// found at run time ([`drfsearch_sim::dataset`]).
    pub fn data_path(&self) -> Result<PathBuf, NoDefaultDataset> {
        let data = dataset::dataset_or_default(self.data.as_deref())?;
        Ok(std::path::absolute(&data).unwrap_or(data))
    }

    /// The request, on `--data` or the sample found at run time.
    pub fn request(&self) -> Result<pb::SubmitBatchRequest, NoDefaultDataset> {
        Ok(self.request_on(&self.data_path()?))
    }

    /// The request, its scenes named in the dataset at `data`.
    pub fn request_on(&self, data: &Path) -> pb::SubmitBatchRequest {
        let mut scenes = Vec::new();
        for scene in &self.scenes.0 {
            for start in &self.start.0 {
                scenes.push(pb::SceneInput {
                    source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
                        dataset_path: data.to_string_lossy().into_owned(),
                        scene_index: *scene,
                        start_frame: *start,
                    })),
                    ..Default::default()
                });
            }
        }
        pb::SubmitBatchRequest {
            scenes,
            settings: Some(pb::SearchSettings {
                agents: self.agents,
                radius_m: self.radius,
                allow_fewer: self.allow_fewer,
                steps: self.steps.get(),
                keep_series: self.keep_series,
                ..Default::default()
            }),
            policy_version: self.policy_version.clone(),
            idempotency_key: self.idempotency_key.clone().unwrap_or_default(),
            label: self.label.clone(),
            cycle: None,
        }
    }

    /// Opens the dataset at `data` and checks that the batch's scenes are in it, before
    /// anything is submitted.
    pub fn check_on(&self, data: &Path) -> Result<(), DatasetError> {
        let ds = dataset::open("--data", data)?;
        dataset::check_scenes("--scenes", &ds, self.scenes.0.iter().map(|&s| s as usize))
    }
}
