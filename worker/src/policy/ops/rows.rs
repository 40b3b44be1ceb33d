//! [`RowSum`] and [`ExpandLast`]: the sum over the last dimension and its adjoint, each the
//! other's backward, so that no reduction over a row, forward or backward, goes through
//! candle's (whose last-dimension sum takes an AVX2 path where the CPU has one).

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};

use crate::policy::fused::contiguous;
use crate::policy::kernels::{lane_sum, simd};

/// `(.., n)` to `(.., 1)`: each row's sum over [`crate::policy::kernels::LANES`] interleaved
/// partial sums combined in a fixed order. Backward: the gradient spread over the row.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RowSum;

impl CustomOp1 for RowSum {
    fn name(&self) -> &'static str {
        "row-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "row-sum")?;
        let dims = l.dims();
        let Some((&n, lead)) = dims.split_last() else {
            candle_core::bail!("row-sum: a scalar has no rows")
        };
        let mut out = Vec::with_capacity(lead.iter().product());
        if n == 0 {
            out.resize(out.capacity(), 0.0);
        } else {
            simd(
                #[inline(always)]
                || out.extend(x.chunks_exact(n).map(lane_sum)),
            )?;
        }
        let mut shape = lead.to_vec();
        shape.push(1);
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.broadcast_as(arg.shape())?))
    }
}

/// `(.., 1)` to `(.., n)`: each value copied along its row. Backward: [`RowSum`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct ExpandLast(pub(crate) usize);

impl CustomOp1 for ExpandLast {
    fn name(&self) -> &'static str {
        "expand-last"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "expand-last")?;
        let dims = l.dims();
        match dims.last() {
            Some(1) => {}
            _ => candle_core::bail!("expand-last: shape {dims:?} does not end in 1"),
        }
        let n = self.0;
        let mut out = Vec::with_capacity(x.len() * n);
        for &v in x {
            out.extend(std::iter::repeat_n(v, n));
        }
        let mut shape = dims.to_vec();
        if let Some(last) = shape.last_mut() {
            *last = n;
        }
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&RowSum)?))
    }
}
