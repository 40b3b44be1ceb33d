//! [`SmallMatmul`]: products with at most [`SMALL_ROWS`] rows (the tail at batch 1), bit for bit
//! what candle's GEMM gives the same rows of a bigger matrix.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape};

use super::{contiguous, simd};

/// Rows up to which [`SmallMatmul`] replaces a GEMM call.
pub(crate) const SMALL_ROWS: usize = 4;

/// Inner dimension of one GEMM call in the tail (see [`crate::policy::folded`]'s `matmul`):
/// deeper products are split into blocks this deep and the partial products added in order.
/// gemm blocks the inner dimension itself above 512, by a depth that depends on the output's
/// shape; at most 512 deep, every output value is one fused multiply-add chain over `k` in
/// order, whatever the number of rows, and [`SmallMatmul`] computes exactly that chain.
pub(crate) const K_BLOCK: usize = 512;

/// `x w` for `x` `(m, k)` and `w` `(k, n)`, or batched `(b, m, k) x (b, k, n)`, with few rows
/// (the tail at batch 1). Bit for bit what candle's GEMM gives each row of a bigger matrix:
/// per block of [`K_BLOCK`] inner indices, a fused multiply-add chain over `k` in order from
/// zero (gemm's micro-kernels accumulate the same way), and the blocks' sums added in order.
/// So an instance's outputs do not depend on how many others share its batch. Nothing is
/// packed, and a candle matmul's fixed cost (about 20 us: it looks up the thread count,
/// reading `/proc/cpuinfo`, unless `RAYON_NUM_THREADS` is set) is avoided; at one row the
/// product is bound by reading `w` either way.
#[derive(Debug)]
pub(crate) struct SmallMatmul;

impl CustomOp2 for SmallMatmul {
    fn name(&self) -> &'static str {
        "small-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s1, l1, "small-matmul x")?;
        let w = contiguous(s2, l2, "small-matmul w")?;
        let (batch, m, k, k2, n) = match (l1.shape().dims(), l2.shape().dims()) {
            (&[m, k], &[k2, n]) => (1, m, k, k2, n),
            (&[b, m, k], &[b2, k2, n]) if b == b2 => (b, m, k, k2, n),
            (a, b) => candle_core::bail!("small-matmul: shapes {a:?} and {b:?} do not match"),
        };
        if k != k2 {
            candle_core::bail!("small-matmul: inner sizes {k} and {k2} differ")
        }
        let n1 = n.max(1);
        let mut out = vec![0f32; batch * m * n];
        let mut block = vec![0f32; if k > K_BLOCK { n } else { 0 }];
        simd(
            #[inline(always)]
            || {
                for (bi, ob) in out.chunks_exact_mut((m * n).max(1)).enumerate() {
                    let wb = &w[bi * k * n..(bi + 1) * k * n];
                    for (i, row) in ob.chunks_exact_mut(n1).enumerate() {
                        let xr = &x[(bi * m + i) * k..(bi * m + i + 1) * k];
                        let blocks = xr.chunks(K_BLOCK).zip(wb.chunks(K_BLOCK * n1));
                        for (j, (xs, ws)) in blocks.enumerate() {
                            let acc: &mut [f32] = if j == 0 { &mut *row } else { &mut block[..] };
                            acc.fill(0.0);
                            for (&a, wr) in xs.iter().zip(ws.chunks_exact(n1)) {
                                for (o, &v) in acc.iter_mut().zip(wr) {
                                    *o = a.mul_add(v, *o);
                                }
                            }
                            if j > 0 {
                                for (o, &p) in row.iter_mut().zip(&block) {
                                    *o += p;
                                }
                            }
                        }
                    }
                }
            },
        );
        let shape = if l1.shape().rank() == 2 {
            Shape::from((m, n))
        } else {
            Shape::from((batch, m, n))
        };
        Ok((CpuStorage::F32(out), shape))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_matmul_matches_candle_on_exact_values() {
        use candle_core::{Device, Tensor};
        let x = Tensor::arange(0f32, 24.0, &Device::Cpu)
            .and_then(|t| t.reshape((2, 3, 4)))
            .expect("x");
        let w = Tensor::arange(-20f32, 20.0, &Device::Cpu)
            .and_then(|t| t.reshape((2, 4, 5)))
            .expect("w");
        let small = x.apply_op2_no_bwd(&w, &SmallMatmul).expect("small");
        let plain = x.matmul(&w).expect("plain");
        let v = |t: &Tensor| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("v");
        assert_eq!(small.dims(), &[2, 3, 5]);
        assert_eq!(v(&small), v(&plain));
        let (x2, w2) = (x.get(1).expect("x2"), w.get(0).expect("w2"));
        let small = x2.apply_op2_no_bwd(&w2, &SmallMatmul).expect("2d");
        assert_eq!(v(&small), v(&x2.matmul(&w2).expect("plain 2d")));
        assert!(x.apply_op2_no_bwd(&x, &SmallMatmul).is_err());
    }
}
