//! The worker roles of drfsearch: the imitation-learning ego policy (candle), the search
//! executor that unrolls shards of DRF combinations, and the trainer.
//!
//! Not built yet: see the policy and distributed-search issues. The in-process exhaustive search
//! lives in `drfsearch-sim` so that this crate's executor and the CLI share one implementation.
