//! The policy's differentiable tensor operations whose floating-point results do not depend on
//! the CPU: its instruction sets, cache sizes or thread count. The network ([`crate::policy::model`],
//! both modes) and the folded inference path ([`crate::policy::folded`]) compute every product
//! and every sum over a row with them, so training publishes the same weights and the search
//! the same results on every CPU model.
//!
//! - [`matmul`] and [`linear`]: every product, forward and backward, in a fixed order: per
//!   block of 512 inner indices one fused multiply-add chain over `k` in order from
//!   zero, the blocks' sums added in order. candle's own matmul lets gemm block the inner
//!   dimension by a depth it derives from the CPU's cache sizes and micro-kernel (the backward's
//!   products are thousands of rows deep), and sums small products over vector lanes.
//! - [`row_sum`] and [`expand_last`]: the sum over the last dimension (a fixed number of lanes
//!   combined in a fixed order) and its adjoint, each the other's backward; [`layer_norm`] is
//!   built from them. candle sums a contiguous last dimension with AVX2 where the CPU has it,
//!   and autograd reduces every broadcast over a last dimension that way.
//!
//! What these rest on, and what stays candle's (see docs/DETERMINISM.md): candle reduces
//! over any other dimension (the biases' and LayerNorm weights' gradients, the softmax over the
//! slots) with a plain loop in index order, single-threaded; index-add, element-wise ops and
//! the optimizer's updates are exact per element; `exp` is the system libm's.
//!
//! Which kernels compute the products and the reductions can be forced
//! ([`crate::policy::kernels`]); every choice gives the same bits. Tensors off the CPU, or not
//! f32, go through candle's own ops.

mod matmul;
mod rows;

use candle_core::{D, DType, Tensor};
use candle_nn::Linear;

use matmul::MatMul;
use rows::{ExpandLast, RowSum};

fn exact_path(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

/// `a b` for `(m, k) x (k, n)` or batched `(batch, m, k) x (batch, k, n)` operands (any
/// strides), differentiable, in the fixed order of the module doc.
pub fn matmul(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    if !(exact_path(a) && exact_path(b)) {
        return a.matmul(b);
    }
    if a.track_op() || b.track_op() {
        a.apply_op2(b, MatMul)
    } else {
        a.apply_op2_no_bwd(b, &MatMul)
    }
}

/// `x W^T + b` for a Linear layer (`x` of rank 2 or 3).
pub fn linear(x: &Tensor, l: &Linear) -> candle_core::Result<Tensor> {
    let w = l.weight();
    let y = match x.rank() {
        3 => {
            let (batch, rows, k) = x.dims3()?;
            matmul(&x.reshape((batch * rows, k))?, &w.t()?)?.reshape((batch, rows, ()))?
        }
        _ => matmul(x, &w.t()?)?,
    };
    match l.bias() {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

/// `(.., n)` to `(.., 1)`: the sum of each row, differentiable.
pub fn row_sum(x: &Tensor) -> candle_core::Result<Tensor> {
    if !exact_path(x) {
        return x.sum_keepdim(D::Minus1);
    }
    x.contiguous()?.apply_op1(RowSum)
}

/// `(.., 1)` to `(.., n)`: each value repeated along its row, differentiable (the backward is a
/// [`row_sum`]; candle's `broadcast_as` would reduce with its own sum).
pub fn expand_last(x: &Tensor, n: usize) -> candle_core::Result<Tensor> {
    if !exact_path(x) {
        let mut dims = x.dims().to_vec();
        if let Some(last) = dims.last_mut() {
            *last = n;
        }
        return x.broadcast_as(dims)?.contiguous();
    }
    x.contiguous()?.apply_op1(ExpandLast(n))
}

/// LayerNorm over the last dimension with weight `w` and bias `b` (candle's `layer_norm_slow`,
/// its row sums through [`row_sum`] and its broadcasts over rows through [`expand_last`]).
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> candle_core::Result<Tensor> {
    let d = x.dim(D::Minus1)?;
    let mean = (row_sum(x)? / d as f64)?;
    let centred = x.sub(&expand_last(&mean, d)?)?;
    let var = (row_sum(&centred.sqr()?)? / d as f64)?;
    let std = (var + eps)?.sqrt()?;
    centred
        .div(&expand_last(&std, d)?)?
        .broadcast_mul(w)?
        .broadcast_add(b)
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;
    use crate::policy::kernels::{Kernels, lane_sum, with_kernels};

    fn seq(shape: &[usize], scale: f32) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((i * 7919 % 1009) as f32 / 1009.0 - 0.5) * scale)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    fn host(t: &Tensor) -> Vec<f32> {
        t.flatten_all().and_then(|t| t.to_vec1()).expect("host")
    }

    fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{what}: {x} vs {y}");
        }
    }

    #[test]
    fn row_sums_use_the_fixed_lanes_and_expand_last_is_their_adjoint() {
        let x = Var::from_tensor(&seq(&[3, 5, 37], 3.0)).expect("x");
        let s = row_sum(x.as_tensor()).expect("row sum");
        assert_eq!(s.dims(), &[3, 5, 1]);
        let want: Vec<f32> = host(x.as_tensor()).chunks(37).map(lane_sum).collect();
        assert_eq!(host(&s), want);
        // d/dx sum(row_sum(x) * w) = w spread over each row.
        let w = seq(&[3, 5, 1], 1.0);
        let g = s
            .mul(&w)
            .and_then(|t| t.sum_all())
            .and_then(|l| l.backward())
            .expect("bwd");
        let gx = host(g.get(x.as_tensor()).expect("grad x"));
        let spread: Vec<f32> = host(&w).iter().flat_map(|&v| [v; 37]).collect();
        assert_eq!(gx, spread);
        // d/dy sum(expand_last(y) * z) = row sums of z.
        let y = Var::from_tensor(&seq(&[4, 1], 1.0)).expect("y");
        let e = expand_last(y.as_tensor(), 37).expect("expand");
        assert_eq!(e.dims(), &[4, 37]);
        let z = seq(&[4, 37], 2.0);
        let g = e
            .mul(&z)
            .and_then(|t| t.sum_all())
            .and_then(|l| l.backward())
            .expect("bwd");
        let gy = host(g.get(y.as_tensor()).expect("grad y"));
        assert_eq!(gy, host(&z).chunks(37).map(lane_sum).collect::<Vec<_>>());
        assert!(
            expand_last(&z, 3).is_err(),
            "only a last dimension of 1 expands"
        );
    }

    /// LayerNorm computes candle's function (its values and gradients to rounding), with the
    /// same bits under every kernel choice.
    #[test]
    fn layer_norm_is_candles_function_with_bits_independent_of_the_kernels() {
        let x = Var::from_tensor(&seq(&[50, 256], 4.0)).expect("x");
        let w = Var::from_tensor(&(seq(&[256], 1.0) + 1.0).expect("w")).expect("w");
        let b = Var::from_tensor(&seq(&[256], 0.5)).expect("b");
        let z = seq(&[50, 256], 1.0);
        let run = |f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> candle_core::Result<Tensor>| {
            let y = f(x.as_tensor(), w.as_tensor(), b.as_tensor()).expect("forward");
            let g = y
                .mul(&z)
                .and_then(|t| t.sum_all())
                .and_then(|l| l.backward());
            let g = g.expect("backward");
            let grad = |v: &Var| host(g.get(v.as_tensor()).expect("grad"));
            [host(&y), grad(&x), grad(&w), grad(&b)]
        };
        let ours = run(&|x, w, b| layer_norm(x, w, b, 1e-5));
        let candle = run(&|x, w, b| candle_nn::ops::layer_norm_slow(x, w, b, 1e-5));
        for (i, (a, c)) in ours.iter().zip(&candle).enumerate() {
            close(a, c, 1e-4, &format!("output {i}"));
        }
        for kernels in Kernels::supported() {
            let again = with_kernels(kernels, || run(&|x, w, b| layer_norm(x, w, b, 1e-5)))
                .expect("supported");
            assert!(again == ours, "{kernels}");
        }
    }
}
