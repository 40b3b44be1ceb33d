//! Clients of a coordinator this process serves on loopback: no token, no TLS, the contract's
//! message limit both ways.

use drfsearch_proto::client::{Channel, without_token};
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;

use crate::Error;

async fn channel(url: &str) -> Result<Channel, Error> {
    let connect_err = |source| Error::Connect {
        url: url.to_string(),
        source,
    };
    let channel = tonic::transport::Endpoint::from_shared(url.to_string())
        .map_err(connect_err)?
        .connect()
        .await
        .map_err(connect_err)?;
    Ok(without_token(channel))
}

/// A SearchService client of the coordinator at `url`.
pub async fn search_client(url: &str) -> Result<SearchServiceClient<Channel>, Error> {
    Ok(SearchServiceClient::new(channel(url).await?)
        .max_decoding_message_size(drfsearch_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(drfsearch_proto::MAX_MESSAGE_BYTES))
}

/// A WorkService client of the coordinator at `url`.
pub async fn work_client(url: &str) -> Result<WorkServiceClient<Channel>, Error> {
    Ok(WorkServiceClient::new(channel(url).await?)
        .max_decoding_message_size(drfsearch_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(drfsearch_proto::MAX_MESSAGE_BYTES))
}
