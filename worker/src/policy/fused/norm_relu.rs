//! [`NormRelu`]: `relu(LayerNorm(x))` row by row, the subgraph's LayerNorm in the network's own
//! frozen forward pass ([`crate::policy::model::Mode::Infer`], which a training run's unroll
//! plans with).

use candle_core::{CpuStorage, CustomOp1, Layout, Shape};

use super::{contiguous, norm_relu};
use crate::policy::kernels::simd;

/// `(rows, d)` to `(rows, d)`: `relu(LayerNorm(x))` with weight `weight` and bias `bias`.
#[derive(Debug)]
pub(crate) struct NormRelu<'a> {
    pub(crate) weight: &'a [f32],
    pub(crate) bias: &'a [f32],
    pub(crate) eps: f32,
}

impl CustomOp1 for NormRelu<'_> {
    fn name(&self) -> &'static str {
        "norm-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "norm-relu")?;
        let (_, d) = l.shape().dims2()?;
        if self.weight.len() != d || self.bias.len() != d {
            candle_core::bail!("norm-relu: LayerNorm widths do not match d = {d}")
        }
        let mut out = x.to_vec();
        simd(
            #[inline(always)]
            || {
                for row in out.chunks_exact_mut(d.max(1)) {
                    norm_relu(row, self.weight, self.bias, self.eps);
                }
            },
        )?;
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}
