//! The workspace's integration tests, all in one binary so CI links a single test executable:
//! end to end (`distributed`, `search`, ...), the coordinator over gRPC (`coordinator_grpc`),
//! the Prometheus endpoint (`metrics`), the IL policy on the sample (`policy`), publishing
//! checkpoints (`publish`), l5kit reading augmented demonstrations (`l5kit_reader`), training
//! rounds and re-validation over gRPC (`rounds`), grpcurl against reflection and health
//! (`grpcurl`), who may fail or complete a leased shard (`lease_ownership`), leases across
//! outages and drains (`leases`), tokens, TLS and
//! mutual TLS (`security`), dataset roots (`dataset_roots`), backups and refused database files
//! (`backup`), hostile requests and limits (`hardening`), the connection cap and
//! silent-connection timeouts (`connections`), the IL search with shared worlds and
//! the pinned forward hashes (`il_search`), the closed cycle with a real trainer (`trainer`), a
//! worker stopped while it registers again (`worker_shutdown`), both worker roles registering
//! again with a coordinator that forgot them (`lifecycle`) and exports checked by the
//! OpenSCENARIO and ScenarioNet tools (`export_formats`), windows stored as their dataset
//! reference (`window_refs`), and the experiment scripts' job control (`experiment_jobs`).
//! `drfsearch-coordinator` and `drfsearch-worker` set `autotests = false`; add new integration
//! tests here as modules.

mod e2e {
    mod backup;
    mod client_quota;
    mod connections;
    mod coordinator_grpc;
    mod dataset_roots;
    mod distributed;
    mod experiment_jobs;
    mod export_formats;
    mod grpcurl;
    mod hardening;
    mod il_distributed;
    mod il_search;
    mod inline_submit;
    mod l5kit_reader;
    mod lease_ownership;
    mod leases;
    mod lifecycle;
    mod long_poll;
    mod metrics;
    mod policy;
    mod publish;
    mod python_client;
    mod reference_behaviours;
    mod rounds;
    mod search;
    mod security;
    mod trainer;
    mod window_refs;
    mod worker_shutdown;
}
