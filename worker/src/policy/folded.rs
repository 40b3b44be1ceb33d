//! Frozen-inference weights of the local subgraph with consecutive Linear layers folded.
//!
//! Between two subgraph layers the network computes `x = h A_i^T + spread(m B_i^T + c_i)`
//! (the `Linear(2d -> d)` on `[h, max]`, split as in [`crate::policy::model`]) and then the next
//! layer's `pre = x W_{i+1}^T`. Both are linear, so with `G_i = W_{i+1} A_i`,
//! `H_i = W_{i+1} B_i` and `g_i = W_{i+1} c_i` (computed once, when the policy is frozen):
//!
//! `pre_{i+1} = h G_i^T + spread(m H_i^T + g_i)`
//!
//! One `(N, d) x (d, d)` GEMM per point and layer instead of two: with 3 layers the per-point
//! work drops from 5 to 3 GEMMs (the first layer's Linear is already folded into the `k = 3`
//! input embedding, whose `(W_1 W_in)` and `(pos + b_in) W_1^T` are also precomputed here).
//! The function is the same; only the floating-point rounding differs from the unfolded
//! training path (about 1e-6 relative). Every matrix is stored transposed and contiguous, so
//! each product is a plain row-major GEMM with no copy.
//!
//! Training keeps the unfolded path ([`UrbanDriver::forward`]): its weights change every step
//! and its batches are small, where folding (`d^3` per layer) would cost more than it saves.

use candle_core::{DType, Tensor};

use crate::policy::error::Error;
use crate::policy::features::ModelInputs;
use crate::policy::fused::{NormReluMax, SegmentMax};
use crate::policy::model::{Mode, Segments, UrbanDriver, bias_of};

/// One layer's folded weights (see the module doc).
#[derive(Debug)]
struct FoldedLayer {
    norm_w: Tensor,
    norm_b: Tensor,
    /// Host copies of the LayerNorm weights for the fused CPU kernel.
    norm_w_host: Vec<f32>,
    norm_b_host: Vec<f32>,
    /// `(d, d)`: `G_i^T`, or `A_L^T` for the last layer.
    point: Tensor,
    /// `(d, d)`: `H_i^T`, or `B_L^T` for the last layer.
    elem: Tensor,
    /// `(d,)`: `g_i`, or `c_L` for the last layer.
    bias: Tensor,
}

/// Precomputed inference weights of a frozen [`UrbanDriver`] (see the module doc).
#[derive(Debug)]
pub struct FoldedWeights {
    /// `(3, d)`: `(W_1 W_in)^T`.
    input: Tensor,
    /// `(max_points, d)`: `(pos + b_in) W_1^T`.
    table: Tensor,
    layers: Vec<FoldedLayer>,
}

impl FoldedWeights {
    /// Folds `model`'s current weights; recompute after the weights change.
    pub fn new(model: &UrbanDriver) -> Result<Self, Error> {
        Ok(Self::fold(model)?)
    }

    fn fold(model: &UrbanDriver) -> candle_core::Result<Self> {
        let d = model.cfg.d_model;
        let Some(first) = model.layers.first() else {
            candle_core::bail!("the model has no subgraph layer")
        };
        let w1 = first.linear.weight();
        let input = w1.matmul(model.input_embed.weight())?.t()?.contiguous()?;
        let table = model
            .pos
            .broadcast_add(bias_of(&model.input_embed)?)?
            .matmul(&w1.t()?)?
            .contiguous()?;
        let mut layers = Vec::with_capacity(model.layers.len());
        for (i, layer) in model.layers.iter().enumerate() {
            let wr = layer.remap.weight();
            let a = wr.narrow(1, 0, d)?; // A_i (d, d)
            let b = wr.narrow(1, d, d)?; // B_i (d, d)
            let c = bias_of(&layer.remap)?;
            let (point, elem, bias) = match model.layers.get(i + 1) {
                Some(next) => {
                    let w = next.linear.weight();
                    // G^T = A^T W^T, H^T = B^T W^T, g = c W^T.
                    let wt = w.t()?;
                    (
                        a.t()?.matmul(&wt)?,
                        b.t()?.matmul(&wt)?,
                        c.unsqueeze(0)?.matmul(&wt)?.squeeze(0)?,
                    )
                }
                None => (a.t()?, b.t()?, c.clone()),
            };
            layers.push(FoldedLayer {
                norm_w_host: layer.norm_w.to_dtype(DType::F32)?.to_vec1()?,
                norm_b_host: layer.norm_b.to_dtype(DType::F32)?.to_vec1()?,
                norm_w: layer.norm_w.clone(),
                norm_b: layer.norm_b.clone(),
                point: point.contiguous()?,
                elem: elem.contiguous()?,
                bias: bias.contiguous()?,
            });
        }
        Ok(Self {
            input,
            table,
            layers,
        })
    }
}

impl UrbanDriver {
    /// `(batch, outputs)` like [`forward`](Self::forward) in [`Mode::Infer`], with `folded`
    /// (which must come from this model's current weights).
    pub fn forward_folded(&self, x: &ModelInputs, folded: &FoldedWeights) -> Result<Tensor, Error> {
        let e = if x.rows.device().is_cpu() && x.rows.dtype() == DType::F32 {
            subgraph_fused(self, x, folded)?
        } else {
            subgraph_folded(self, x, &Segments::new(&x.levels), folded)?
        };
        Ok(self.tail(&e, x, Mode::Infer)?)
    }
}

fn subgraph_folded(
    model: &UrbanDriver,
    x: &ModelInputs,
    seg: &Segments,
    f: &FoldedWeights,
) -> candle_core::Result<Tensor> {
    let mut pre = x
        .rows
        .matmul(&f.input)?
        .add(&f.table.index_select(&x.row_point, 0)?)?;
    let last = f.layers.len().saturating_sub(1);
    for (i, l) in f.layers.iter().enumerate() {
        let h = model
            .layer_norm(&pre, &l.norm_w, &l.norm_b, Mode::Infer)?
            .relu()?;
        let per_elem = seg.max(&h)?.matmul(&l.elem)?.broadcast_add(&l.bias)?; // (E, d)
        let xp = h.matmul(&l.point)?; // (N, d)
        if i == last {
            return seg.max(&xp)?.add(&per_elem);
        }
        pre = xp.add(&per_elem.index_select(&x.row_elem, 0)?)?;
    }
    candle_core::bail!("the model has no subgraph layer")
}

/// [`subgraph_folded`] with the memory-bound steps fused ([`crate::policy::fused`]): per layer
/// one GEMM over the points, one pass for gather-add + LayerNorm + ReLU + segment max, and one
/// small GEMM over the elements.
fn subgraph_fused(
    model: &UrbanDriver,
    x: &ModelInputs,
    f: &FoldedWeights,
) -> candle_core::Result<Tensor> {
    let (n, e) = (x.num_points(), x.num_elements());
    let eps = model.cfg.layer_norm_eps as f32;
    let mut pre = x.rows.matmul(&f.input)?;
    let mut add = f.table.clone();
    let mut index = &x.row_point;
    let last = f.layers.len().saturating_sub(1);
    for (i, l) in f.layers.iter().enumerate() {
        let op = NormReluMax {
            weight: &l.norm_w_host,
            bias: &l.norm_b_host,
            eps,
            levels: &x.levels,
        };
        let hm = pre.apply_op3_no_bwd(&add, index, &op)?; // (N + E, d)
        let (h, m) = (hm.narrow(0, 0, n)?, hm.narrow(0, n, e)?);
        let per_elem = m.matmul(&l.elem)?.broadcast_add(&l.bias)?; // (E, d)
        let xp = h.matmul(&l.point)?; // (N, d)
        if i == last {
            let op = SegmentMax { levels: &x.levels };
            return xp.apply_op1_no_bwd(&op)?.add(&per_elem);
        }
        pre = xp;
        add = per_elem;
        index = &x.row_elem;
    }
    candle_core::bail!("the model has no subgraph layer")
}
