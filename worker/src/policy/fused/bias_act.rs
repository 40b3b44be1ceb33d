//! [`BiasAct`]: a Linear's epilogue in place, `(x + bias) * scale`, optionally through a ReLU.

use candle_core::{CpuStorage, InplaceOp1, Layout};

use crate::policy::kernels::simd;

/// In place on a contiguous `(rows, n)` matrix: `x = (x + bias) * scale`, then a ReLU if `relu`
/// (`bias` and `scale` `(n,)`; an empty `scale` means 1).
#[derive(Debug)]
pub(crate) struct BiasAct<'a> {
    pub(crate) bias: &'a [f32],
    pub(crate) scale: &'a [f32],
    pub(crate) relu: bool,
}

impl InplaceOp1 for BiasAct<'_> {
    fn name(&self) -> &'static str {
        "bias-act"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
        let CpuStorage::F32(v) = s else {
            candle_core::bail!("bias-act: expected f32")
        };
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("bias-act: expected a contiguous tensor")
        };
        let (_, n) = l.shape().dims2()?;
        if self.bias.len() != n || !(self.scale.is_empty() || self.scale.len() == n) {
            candle_core::bail!("bias-act: {} biases for {n} columns", self.bias.len())
        }
        let v = &mut v[a..b];
        simd(
            #[inline(always)]
            || {
                for row in v.chunks_exact_mut(n.max(1)) {
                    for (o, &c) in row.iter_mut().zip(self.bias) {
                        *o += c;
                    }
                    if !self.scale.is_empty() {
                        for (o, &c) in row.iter_mut().zip(self.scale) {
                            *o *= c;
                        }
                    }
                    if self.relu {
                        for o in row.iter_mut() {
                            *o = if *o > 0.0 { *o } else { 0.0 };
                        }
                    }
                }
            },
        )?;
        Ok(())
    }
}
