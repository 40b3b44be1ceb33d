//! [`MatMul`]: the policy's products, forward and backward, in a fixed order (see
//! [`crate::policy::ops`]): per block of [`K_BLOCK`] inner indices one fused multiply-add chain
//! over `k` in order from zero, the blocks' sums added in order.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};

use crate::policy::kernels::{Kernels, simd};

/// Inner indices per block of a product. gemm computes a call at most 512 deep as one chain per
/// output whatever its instruction set and cache sizes (its depth blocking starts above 512).
pub(crate) const K_BLOCK: usize = 512;

/// Rows up to which the reference kernel computes a product in the default mode: it reads each
/// operand once and skips gemm's packing and fixed cost (about 20 us a call).
pub(crate) const SMALL_ROWS: usize = 4;

/// `a b` for `a` `(m, k)` and `b` `(k, n)`, or batched `(batch, m, k) x (batch, k, n)`, any
/// strides, with its own backward (`grad_a = grad b^T`, `grad_b = a^T grad`: products of the
/// same kind, so the backward's deep sums over the batch's rows are blocked the same way).
///
/// Each product is either a series of gemm calls, one per block of [`K_BLOCK`] inner indices
/// with the partial products added in order, or the reference kernel, which computes the same
/// per-block chains directly: gemm only where it runs its main micro-kernel (at least
/// [`SMALL_ROWS`] + 1 rows, 2 columns, 3 inner indices and 257 outputs per matrix; below, gemm
/// switches to dot-product kernels that sum over vector lanes), the reference kernel elsewhere
/// and for everything when [`Kernels`] forces it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct MatMul;

/// A strided `(batch, rows, cols)` view of an f32 storage.
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    offset: usize,
    /// Strides of (batch, row, column).
    strides: [usize; 3],
    /// (batch, rows, cols).
    dims: [usize; 3],
}

impl<'a> View<'a> {
    fn new(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<Self> {
        let CpuStorage::F32(data) = s else {
            candle_core::bail!("{what}: expected f32")
        };
        let (dims, strides) = match (l.dims(), l.stride()) {
            (&[r, c], &[sr, sc]) => ([1, r, c], [0, sr, sc]),
            (&[b, r, c], &[sb, sr, sc]) => ([b, r, c], [sb, sr, sc]),
            (d, _) => candle_core::bail!("{what}: rank {} (expected 2 or 3)", d.len()),
        };
        if !dims.contains(&0) {
            let last: usize = dims.iter().zip(&strides).map(|(&d, &s)| (d - 1) * s).sum();
            if l.start_offset() + last >= data.len() {
                candle_core::bail!("{what}: layout reaches past its storage")
            }
        }
        Ok(Self {
            data,
            offset: l.start_offset(),
            strides,
            dims,
        })
    }

    #[inline(always)]
    fn at(&self, b: usize, i: usize, j: usize) -> f32 {
        self.data[self.offset + b * self.strides[0] + i * self.strides[1] + j * self.strides[2]]
    }

    /// Row `i` of batch `b` as a slice, when its columns are adjacent.
    #[inline(always)]
    fn row(&self, b: usize, i: usize) -> Option<&'a [f32]> {
        if self.strides[2] != 1 && self.dims[2] > 1 {
            return None;
        }
        let start = self.offset + b * self.strides[0] + i * self.strides[1];
        Some(&self.data[start..start + self.dims[2]])
    }

    /// The `(3,)` layout of the sub-view of inner indices `lo..lo + len` along `axis` (2 for
    /// `a`'s columns, 1 for `b`'s rows).
    fn narrowed(&self, axis: usize, lo: usize, len: usize) -> Layout {
        let mut dims = self.dims;
        dims[axis] = len;
        Layout::new(
            Shape::from(dims.to_vec()),
            self.strides.to_vec(),
            self.offset + lo * self.strides[axis],
        )
    }
}

/// Whether gemm runs its main micro-kernel on an `(m, k) x (k, n)` product: one fused
/// multiply-add chain per output in `k` order. gemm-common 0.19 takes other kernels for `k <= 2`
/// (`gevv`), a single row or column (`gemv`, dot products over vector lanes) and at most 256
/// outputs with a row-major `a` and column-major `b` (horizontal kernels, the same).
fn gemm_pays(m: usize, k: usize, n: usize) -> bool {
    m > SMALL_ROWS && n >= 2 && k >= 3 && m * n > 256
}

impl CustomOp2 for MatMul {
    fn name(&self) -> &'static str {
        "exact-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let a = View::new(s1, l1, "matmul lhs")?;
        let b = View::new(s2, l2, "matmul rhs")?;
        let ([batch, m, k], [b2, k2, n]) = (a.dims, b.dims);
        if l1.shape().rank() != l2.shape().rank() || batch != b2 || k != k2 {
            candle_core::bail!(
                "matmul: shapes {:?} and {:?} do not match",
                l1.dims(),
                l2.dims()
            )
        }
        let kernels = Kernels::current().map_err(candle_core::Error::wrap)?;
        let out = if !kernels.forced() && gemm_pays(m, k, n) {
            gemm_blocked(s1, &a, s2, &b)?
        } else {
            let mut out = vec![0f32; batch * m * n];
            simd(
                #[inline(always)]
                || reference(&a, &b, &mut out),
            )?;
            out
        };
        let shape = if l1.shape().rank() == 2 {
            Shape::from((m, n))
        } else {
            Shape::from((batch, m, n))
        };
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let ga = match a.track_op() {
            true => Some(grad.apply_op2_no_bwd(&b.t()?, &MatMul)?),
            false => None,
        };
        let gb = match b.track_op() {
            true => Some(a.t()?.apply_op2_no_bwd(grad, &MatMul)?),
            false => None,
        };
        Ok((ga, gb))
    }
}

/// One gemm call (through candle's CPU matmul) per block of [`K_BLOCK`] inner indices, the
/// partial products added in block order.
fn gemm_blocked(
    s1: &CpuStorage,
    a: &View<'_>,
    s2: &CpuStorage,
    b: &View<'_>,
) -> candle_core::Result<Vec<f32>> {
    let ([batch, m, k], n) = (a.dims, b.dims[2]);
    let mut out: Option<Vec<f32>> = None;
    for lo in (0..k).step_by(K_BLOCK) {
        let len = K_BLOCK.min(k - lo);
        let part = s1.matmul(
            s2,
            (batch, m, n, len),
            &a.narrowed(2, lo, len),
            &b.narrowed(1, lo, len),
        )?;
        let CpuStorage::F32(part) = part else {
            candle_core::bail!("matmul: gemm returned another dtype")
        };
        match &mut out {
            None => out = Some(part),
            Some(sum) => {
                for (s, p) in sum.iter_mut().zip(&part) {
                    *s += p;
                }
            }
        }
    }
    Ok(out.unwrap_or_else(|| vec![0f32; batch * m * n]))
}

/// The reference kernel: `out` `(batch, m, n)` row by row, each row's outputs updated together
/// (a vector across the columns) with one fused multiply-add per inner index, in order, per
/// block of [`K_BLOCK`]; a later block's sums go to a scratch row and are added in order.
#[inline(always)]
fn reference(a: &View<'_>, b: &View<'_>, out: &mut [f32]) {
    let ([batch, m, k], n) = (a.dims, b.dims[2]);
    if n == 0 || k == 0 {
        return;
    }
    let mut block = vec![0f32; if k > K_BLOCK { n } else { 0 }];
    // `b` with adjacent columns: a copy of a transposed view.
    let mut dense = Vec::new();
    let mut column = vec![0f32; if a.strides[2] == 1 { 0 } else { k }];
    for bi in 0..batch {
        let (b_rows, b_stride) = match b.row(bi, 0) {
            Some(_) => (&b.data[b.offset + bi * b.strides[0]..], b.strides[1]),
            None => {
                dense.clear();
                for r in 0..k {
                    dense.extend((0..n).map(|c| b.at(bi, r, c)));
                }
                (&dense[..], n)
            }
        };
        for (i, row) in out[bi * m * n..(bi + 1) * m * n]
            .chunks_exact_mut(n)
            .enumerate()
        {
            let a_row: &[f32] = match a.row(bi, i) {
                Some(r) => r,
                None => {
                    for (kk, c) in column.iter_mut().enumerate() {
                        *c = a.at(bi, i, kk);
                    }
                    &column
                }
            };
            for (j, (lo, xs)) in (0..k)
                .step_by(K_BLOCK)
                .zip(a_row.chunks(K_BLOCK))
                .enumerate()
            {
                let acc: &mut [f32] = if j == 0 { &mut *row } else { &mut block[..] };
                acc.fill(0.0);
                for (kk, &av) in (lo..).zip(xs) {
                    let br = &b_rows[kk * b_stride..kk * b_stride + n];
                    for (o, &v) in acc.iter_mut().zip(br) {
                        *o = av.mul_add(v, *o);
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
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::policy::kernels::with_kernels;

    fn random(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().and_then(|t| t.to_vec1()).expect("host");
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The definition, written out: per block of `K_BLOCK`, one fused multiply-add chain from
    /// zero in `k` order; the blocks' sums added in order.
    fn by_definition(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut out = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut total = 0f32;
                for lo in (0..k).step_by(K_BLOCK) {
                    let mut chain = 0f32;
                    for kk in lo..(lo + K_BLOCK).min(k) {
                        chain = a[i * k + kk].mul_add(b[kk * n + j], chain);
                    }
                    total = if lo == 0 { chain } else { total + chain };
                }
                out[i * n + j] = total;
            }
        }
        out
    }

    /// Shapes on both sides of every gemm switch (a row or column, `k <= 2`, 256 outputs,
    /// `SMALL_ROWS`), deeper than one block (ragged last blocks), batched and transposed.
    #[test]
    fn every_kernel_choice_gives_the_bits_of_the_definition() {
        let shapes = [
            (1, 700, 9),
            (4, 256, 256),
            (5, 3, 200),
            (16, 16, 16),
            (300, 1300, 70),
            (70, 2, 64),
            (64, 1024, 1),
            (33, 512, 257),
        ];
        assert!(
            shapes
                .iter()
                .any(|&(m, k, n)| gemm_pays(m, k, n) && k > K_BLOCK)
        );
        for (seed, &(m, k, n)) in shapes.iter().enumerate() {
            let a = random(&[m, k], seed as u64);
            let b = random(&[k, n], 100 + seed as u64);
            let host = |t: &Tensor| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("v");
            let want: Vec<u32> = by_definition(&host(&a), &host(&b), m, k, n)
                .iter()
                .map(|x| x.to_bits())
                .collect();
            // The same product with transposed (strided) operands: a^T^T, b^T^T.
            let (at, bt) = (
                a.t().and_then(|t| t.contiguous()).expect("at"),
                b.t().and_then(|t| t.contiguous()).expect("bt"),
            );
            for kernels in Kernels::supported() {
                let got = with_kernels(kernels, || {
                    let plain = a.apply_op2_no_bwd(&b, &MatMul).expect("plain");
                    let strided = at
                        .t()
                        .and_then(|x| x.apply_op2_no_bwd(&bt.t()?, &MatMul))
                        .expect("strided");
                    (bits(&plain), bits(&strided))
                })
                .expect("supported");
                assert!(got.0 == want, "{kernels}: ({m}, {k}) x ({k}, {n})");
                assert!(
                    got.1 == want,
                    "{kernels}: transposed ({m}, {k}) x ({k}, {n})"
                );
            }
        }
        // Batched: each batch's product as alone.
        let (a, b) = (random(&[3, 40, 700], 7), random(&[3, 700, 33], 8));
        for kernels in Kernels::supported() {
            let together = with_kernels(kernels, || {
                bits(&a.apply_op2_no_bwd(&b, &MatMul).expect("b"))
            })
            .expect("supported");
            for i in 0..3 {
                let (ai, bi) = (a.get(i).expect("a"), b.get(i).expect("b"));
                let alone = bits(&ai.apply_op2_no_bwd(&bi, &MatMul).expect("alone"));
                assert!(
                    together[i * 40 * 33..(i + 1) * 40 * 33] == alone[..],
                    "{kernels} {i}"
                );
            }
        }
        assert!(
            a.apply_op2_no_bwd(&a, &MatMul).is_err(),
            "inner sizes differ"
        );
    }

    /// The gradients are products of the same kind: `grad b^T` and `a^T grad`, with the
    /// definition's bits under every kernel choice.
    #[test]
    fn the_backward_products_are_exact_matmuls_too() {
        let (m, k, n) = (1100, 40, 300);
        let a = Var::from_tensor(&random(&[m, k], 1)).expect("a");
        let b = Var::from_tensor(&random(&[k, n], 2)).expect("b");
        let c = random(&[m, n], 3);
        let mut seen = Vec::new();
        for kernels in Kernels::supported() {
            let grads = with_kernels(kernels, || {
                let y = a.as_tensor().apply_op2(b.as_tensor(), MatMul).expect("y");
                let g = y
                    .mul(&c)
                    .and_then(|t| t.sum_all())
                    .and_then(|l| l.backward());
                let g = g.expect("backward");
                let ga = g.get(a.as_tensor()).map(bits).expect("grad a");
                let gb = g.get(b.as_tensor()).map(bits).expect("grad b");
                (ga, gb)
            })
            .expect("supported");
            seen.push((kernels, grads));
        }
        let want_a = c
            .apply_op2_no_bwd(&b.as_tensor().t().expect("bt"), &MatMul)
            .expect("ga");
        let want_b = a
            .as_tensor()
            .t()
            .and_then(|at| at.apply_op2_no_bwd(&c, &MatMul))
            .expect("gb");
        for (kernels, (ga, gb)) in &seen {
            assert!(*ga == bits(&want_a), "{kernels}: grad a");
            assert!(*gb == bits(&want_b), "{kernels}: grad b (1100 rows deep)");
        }
        // And the definition, for the deep one.
        let host = |t: &Tensor| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("v");
        let at = a.as_tensor().t().and_then(|t| t.contiguous()).expect("at");
        let def: Vec<u32> = by_definition(&host(&at), &host(&c), k, m, n)
            .iter()
            .map(|x| x.to_bits())
            .collect();
        assert!(bits(&want_b) == def, "a^T grad by definition");
    }
}
