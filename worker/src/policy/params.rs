//! Parameter bookkeeping: deterministic seeded initialisation of a `VarMap` (candle cannot seed
//! its CPU generator) and name-sorted access to the tensors.

use std::collections::BTreeMap;

use candle_core::{Tensor, Var};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::policy::error::Error;

/// The variables of `varmap`, sorted by name.
pub fn sorted_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The tensors of `varmap` by name (detached copies of the variables' current values).
pub fn named_tensors(varmap: &VarMap) -> BTreeMap<String, Tensor> {
    sorted_vars(varmap)
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().detach()))
        .collect()
}

/// Re-initialises every variable from `seed`, PyTorch-style: Linear weights and biases uniform
/// in `+-1/sqrt(fan_in)`, LayerNorm weights 1 and biases 0, embeddings uniform with unit
/// variance. Variables are visited in name order from one ChaCha8 stream, so the result depends
/// only on the seed and the architecture.
pub fn init_deterministic(varmap: &VarMap, seed: u64) -> Result<(), Error> {
    let vars = sorted_vars(varmap);
    let shapes: BTreeMap<&str, Vec<usize>> = vars
        .iter()
        .map(|(k, v)| (k.as_str(), v.dims().to_vec()))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for (name, var) in &vars {
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let values: Vec<f32> = if name.ends_with("norm.weight") {
            vec![1.0; n]
        } else if name.ends_with("norm.bias") {
            vec![0.0; n]
        } else if name.ends_with("type_embedding") {
            let b = 3f32.sqrt();
            (0..n).map(|_| rng.random_range(-b..b)).collect()
        } else {
            let fan_in = if let Some(stem) = name.strip_suffix(".bias") {
                shapes
                    .get(format!("{stem}.weight").as_str())
                    .and_then(|s| s.get(1).copied())
                    .unwrap_or(n)
            } else {
                dims.get(1).copied().unwrap_or(n)
            };
            let b = 1.0 / (fan_in.max(1) as f32).sqrt();
            (0..n).map(|_| rng.random_range(-b..b)).collect()
        };
        var.set(&Tensor::from_vec(values, dims, var.device())?)?;
    }
    Ok(())
}
