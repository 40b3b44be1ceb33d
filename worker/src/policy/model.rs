//! The Urban Driver network (POLICY.md) with a spline or a waypoint head.
//!
//! `Linear(3 -> d)` plus a sinusoidal point-index embedding; a PointNet-like local subgraph of
//! `subgraph_layers` layers (Linear without bias -> LayerNorm -> ReLU, masked max over points,
//! concat `[x, max]`, `Linear(2d -> d)`); a final masked max per element; L2 normalisation
//! scaled by `sqrt(d)`; a learned type embedding added to the keys; one multi-head attention
//! with the ego element as the only query; an MLP `d -> hidden -> hidden -> outputs`.
//!
//! The computation runs on the packed valid points only ([`ModelInputs`]): every per-point
//! Linear is one `(N, d)` GEMM over the whole batch, masked maxima are contiguous slices, and
//! the elements are scattered back to `(batch, slots)` only for the attention. Three exact
//! algebraic rewrites avoid work without changing the function:
//! - the first subgraph Linear is folded into the input embedding (`W1 (W_in f + b + pos) =
//!   (W1 W_in) f + W1 (b + pos)`), so it costs a `k = 3` product;
//! - `Linear(2d -> d)` on `[x, max]` is `x A^T + max B^T + c`, with the `max` part computed once
//!   per element instead of once per point;
//! - after the last layer, `max_p(x_p A^T + e) = max_p(x_p A^T) + e` (rounding is monotone, so
//!   this is bit-exact too).

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::policy::error::Error;
use crate::policy::features::{FeatureConfig, ModelInputs, NUM_ELEMENT_TYPES};
use crate::policy::spline::NUM_COEFFS;

/// Future steps predicted by the waypoint head (1 s at 10 Hz).
pub const WAYPOINT_STEPS: usize = 10;

/// Which output the network is trained to produce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadKind {
    /// 9 cubic-Bezier coefficients over the next second (the seed paper).
    Spline,
    /// (x, y, yaw) for each of the next 10 steps (the Urban Driver baseline).
    Waypoints,
}

impl HeadKind {
    pub fn outputs(&self) -> usize {
        match self {
            HeadKind::Spline => NUM_COEFFS,
            HeadKind::Waypoints => 3 * WAYPOINT_STEPS,
        }
    }

    /// Fixed scale of each output (metres for x and y, radians for yaw): the network's last
    /// layer works in units where every target is of order 1.
    pub fn output_scale(&self) -> Vec<f32> {
        const XY_YAW: [f32; 3] = [10.0, 1.0, 0.1];
        match self {
            // [x1, x2, x3, y1, y2, y3, yaw1, yaw2, yaw3]
            HeadKind::Spline => (0..NUM_COEFFS).map(|i| XY_YAW[i / 3]).collect(),
            // [x, y, yaw] per step
            HeadKind::Waypoints => (0..3 * WAYPOINT_STEPS).map(|i| XY_YAW[i % 3]).collect(),
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            HeadKind::Spline => "spline",
            HeadKind::Waypoints => "waypoints",
        }
    }
}

impl std::str::FromStr for HeadKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "spline" => Ok(HeadKind::Spline),
            "waypoints" | "waypoint" => Ok(HeadKind::Waypoints),
            other => Err(Error::InvalidConfig {
                field: "head",
                reason: format!("unknown head `{other}`: expected `spline` or `waypoints`"),
            }),
        }
    }
}

/// Named architectures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// d = 256, 3 subgraph layers, 8 heads, MLP 1024: Urban Driver's size.
    UrbanDriver,
    /// d = 32, 3 layers, 4 heads, MLP 128: for tests and quick experiments.
    Small,
}

impl std::str::FromStr for Preset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "urban-driver" => Ok(Preset::UrbanDriver),
            "small" => Ok(Preset::Small),
            other => Err(Error::InvalidConfig {
                field: "preset",
                reason: format!("unknown preset `{other}`: expected `urban-driver` or `small`"),
            }),
        }
    }
}

/// The network's architecture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub d_model: usize,
    pub subgraph_layers: usize,
    pub heads: usize,
    pub mlp_hidden: usize,
    pub head: HeadKind,
    pub layer_norm_eps: f64,
    pub features: FeatureConfig,
}

impl ModelConfig {
    pub fn preset(preset: Preset, head: HeadKind) -> Self {
        let (d_model, heads, mlp_hidden) = match preset {
            Preset::UrbanDriver => (256, 8, 1024),
            Preset::Small => (32, 4, 128),
        };
        Self {
            d_model,
            subgraph_layers: 3,
            heads,
            mlp_hidden,
            head,
            layer_norm_eps: 1e-5,
            features: FeatureConfig::default(),
        }
    }

    pub fn validate(&self) -> Result<(), Error> {
        let bad = |field: &'static str, reason: &str| Error::InvalidConfig {
            field,
            reason: reason.to_string(),
        };
        if self.d_model == 0 || !self.d_model.is_multiple_of(2) {
            return Err(bad("d_model", "must be positive and even"));
        }
        if self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return Err(bad("heads", "must divide d_model"));
        }
        if self.subgraph_layers == 0 {
            return Err(bad("subgraph_layers", "must be at least 1"));
        }
        if self.mlp_hidden == 0 {
            return Err(bad("mlp_hidden", "must be positive"));
        }
        self.features.validate()
    }

    /// Exact number of learned parameters.
    pub fn num_parameters(&self) -> usize {
        let d = self.d_model;
        let h = self.mlp_hidden;
        let input = 3 * d + d;
        let layer = d * d + 2 * d + 2 * d * d + d;
        let types = NUM_ELEMENT_TYPES * d;
        let attention = 4 * (d * d + d);
        let mlp = d * h + h + h * h + h + h * self.head.outputs() + self.head.outputs();
        input + self.subgraph_layers * layer + types + attention + mlp
    }

    /// FLOPs (multiply-adds count 2) of one forward pass as this implementation runs it, for
    /// `points` valid points, `elements` valid elements and `batch` instances.
    pub fn forward_flops(&self, points: usize, elements: usize, batch: usize) -> f64 {
        let (d, h, n, e, b) = (
            self.d_model as f64,
            self.mlp_hidden as f64,
            points as f64,
            elements as f64,
            batch as f64,
        );
        let layers = self.subgraph_layers as f64;
        // Folded first layer (k = 3), then per layer: remap-x (N d^2), remap-max (E d^2), and for
        // layers after the first the Linear without bias (N d^2).
        let subgraph =
            2.0 * n * 3.0 * d + layers * 2.0 * (n + e) * d * d + (layers - 1.0) * 2.0 * n * d * d;
        let slots = self.features.slots() as f64;
        let attention = 2.0 * 2.0 * e * d * d + 2.0 * 2.0 * b * d * d + 2.0 * 2.0 * b * slots * d;
        let mlp = 2.0 * b * (d * h + h * h + h * self.head.outputs() as f64);
        subgraph + attention + mlp
    }
}

/// Whether a forward pass must be differentiable (training) or may use fused kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Train,
    Infer,
}

#[derive(Debug)]
struct SubgraphLayer {
    linear: Linear,
    norm_w: Tensor,
    norm_b: Tensor,
    remap: Linear,
}

/// The network. Build it with [`UrbanDriver::new`] from a `VarBuilder` (a `VarMap` to train,
/// loaded tensors to infer).
#[derive(Debug)]
pub struct UrbanDriver {
    cfg: ModelConfig,
    input_embed: Linear,
    layers: Vec<SubgraphLayer>,
    type_embedding: Tensor,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    mlp1: Linear,
    mlp2: Linear,
    head: Linear,
    /// `(max_points, d)` sinusoidal embedding of the point index (constant).
    pos: Tensor,
    /// `(1, outputs)` fixed output scale (constant).
    scale: Tensor,
}

/// l5kit's sinusoidal positional embedding: `[sin(p w_i), cos(p w_i)]`, `w_i = 10000^(-2i/d)`.
fn sinusoidal(points: usize, d: usize, device: &Device) -> candle_core::Result<Tensor> {
    let half = d / 2;
    let mut v = vec![0f32; points * d];
    for p in 0..points {
        for i in 0..half {
            let w = 1.0 / 10000f64.powf((2 * i) as f64 / d as f64);
            let a = p as f64 * w;
            v[p * d + i] = a.sin() as f32;
            v[p * d + half + i] = a.cos() as f32;
        }
    }
    Tensor::from_vec(v, (points, d), device)
}

impl UrbanDriver {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self, Error> {
        cfg.validate()?;
        let d = cfg.d_model;
        let input_embed = candle_nn::linear(3, d, vb.pp("input_embed"))?;
        let mut layers = Vec::with_capacity(cfg.subgraph_layers);
        for i in 0..cfg.subgraph_layers {
            let vb = vb.pp(format!("subgraph.{i}"));
            layers.push(SubgraphLayer {
                linear: candle_nn::linear_no_bias(d, d, vb.pp("linear"))?,
                norm_w: vb.get_with_hints(d, "norm.weight", candle_nn::Init::Const(1.0))?,
                norm_b: vb.get_with_hints(d, "norm.bias", candle_nn::Init::Const(0.0))?,
                remap: candle_nn::linear(2 * d, d, vb.pp("remap"))?,
            });
        }
        let type_embedding = vb.get_with_hints(
            (NUM_ELEMENT_TYPES, d),
            "type_embedding",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            },
        )?;
        let att = vb.pp("attention");
        let h = cfg.mlp_hidden;
        Ok(Self {
            cfg: *cfg,
            input_embed,
            layers,
            type_embedding,
            q: candle_nn::linear(d, d, att.pp("q"))?,
            k: candle_nn::linear(d, d, att.pp("k"))?,
            v: candle_nn::linear(d, d, att.pp("v"))?,
            o: candle_nn::linear(d, d, att.pp("o"))?,
            mlp1: candle_nn::linear(d, h, vb.pp("mlp.0"))?,
            mlp2: candle_nn::linear(h, h, vb.pp("mlp.1"))?,
            head: candle_nn::linear(h, cfg.head.outputs(), vb.pp("head"))?,
            pos: sinusoidal(cfg.features.max_points(), d, vb.device())?,
            scale: Tensor::from_vec(
                cfg.head.output_scale(),
                (1, cfg.head.outputs()),
                vb.device(),
            )?,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// `(batch, outputs)`: spline coefficients or waypoints per instance.
    pub fn forward(&self, x: &ModelInputs, mode: Mode) -> Result<Tensor, Error> {
        Ok(self.forward_inner(x, mode)?)
    }

    fn forward_inner(&self, x: &ModelInputs, mode: Mode) -> candle_core::Result<Tensor> {
        let d = self.cfg.d_model;
        let levels = &x.levels;
        let mut offsets = Vec::with_capacity(levels.len());
        let mut acc = 0;
        for &c in levels {
            offsets.push(acc);
            acc += c;
        }
        let layer_norm = |t: &Tensor, w: &Tensor, b: &Tensor| match mode {
            Mode::Train => candle_nn::ops::layer_norm_slow(t, w, b, self.cfg.layer_norm_eps as f32),
            Mode::Infer => candle_nn::ops::layer_norm(t, w, b, self.cfg.layer_norm_eps as f32),
        };
        let mut h_prev: Option<Tensor> = None;
        let n_layers = self.layers.len();
        let mut elements: Option<Tensor> = None;
        for (li, layer) in self.layers.iter().enumerate() {
            let w1 = layer.linear.weight();
            let pre = match &h_prev {
                None => {
                    // Folded input embedding: (W1 W_in) f + (b_in + pos) W1^T.
                    let w_in = self.input_embed.weight();
                    let b_in = bias_of(&self.input_embed)?;
                    let fused = w1.matmul(w_in)?; // (d, 3)
                    let table = self.pos.broadcast_add(b_in)?.matmul(&w1.t()?)?; // (P, d)
                    x.rows
                        .matmul(&fused.t()?)?
                        .add(&table.index_select(&x.row_point, 0)?)?
                }
                Some(prev) => prev.matmul(&w1.t()?)?,
            };
            let h = layer_norm(&pre, &layer.norm_w, &layer.norm_b)?.relu()?;
            let agg = segment_max(&h, levels, &offsets)?; // (E, d)
            let wr = layer.remap.weight();
            let wa = wr.narrow(1, 0, d)?.contiguous()?;
            let wb = wr.narrow(1, d, d)?.contiguous()?;
            let br = bias_of(&layer.remap)?;
            let per_elem = agg.matmul(&wb.t()?)?.broadcast_add(br)?; // (E, d)
            let xa = h.matmul(&wa.t()?)?; // (N, d)
            if li + 1 == n_layers {
                elements = Some(segment_max(&xa, levels, &offsets)?.add(&per_elem)?);
            } else {
                let spread: Vec<Tensor> = levels
                    .iter()
                    .map(|&c| per_elem.narrow(0, 0, c))
                    .collect::<candle_core::Result<_>>()?;
                h_prev = Some(xa.add(&Tensor::cat(&spread, 0)?)?);
            }
        }
        let Some(e) = elements else {
            candle_core::bail!("the model has no subgraph layer")
        };
        // L2 normalise, scale by sqrt(d).
        let norm = e.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
        let e = (e.broadcast_div(&norm)? * (d as f64).sqrt())?;

        let (b, s, heads) = (x.batch, x.slots, self.cfg.heads);
        let dh = d / heads;
        let types = self.type_embedding.index_select(&x.elem_type, 0)?;
        let k = self.k.forward(&e.add(&types)?)?;
        let v = self.v.forward(&e)?;
        let q = self.q.forward(&e.index_select(&x.ego_row, 0)?)?;
        let pad = Tensor::zeros((1, d), e.dtype(), e.device())?;
        let kp = Tensor::cat(&[&k, &pad], 0)?
            .index_select(&x.slot_row, 0)?
            .reshape((b, s, heads, dh))?;
        let vp = Tensor::cat(&[&v, &pad], 0)?
            .index_select(&x.slot_row, 0)?
            .reshape((b, s, heads, dh))?;
        let q = (q * (1.0 / (dh as f64).sqrt()))?.reshape((b, 1, heads, dh))?;
        let scores = kp.broadcast_mul(&q)?.sum(3)?.broadcast_add(&x.attn_bias)?; // (b, s, heads)
        let att = match mode {
            Mode::Train => candle_nn::ops::softmax(&scores, 1)?,
            Mode::Infer => {
                candle_nn::ops::softmax_last_dim(&scores.transpose(1, 2)?.contiguous()?)?
                    .transpose(1, 2)?
            }
        };
        let out = vp
            .broadcast_mul(&att.unsqueeze(3)?)?
            .sum(1)?
            .reshape((b, d))?;
        let out = self.o.forward(&out)?;
        let out = self.mlp1.forward(&out)?.relu()?;
        let out = self.mlp2.forward(&out)?.relu()?;
        let out = self.head.forward(&out)?.broadcast_mul(&self.scale)?;
        debug_assert_eq!(out.dims(), &[b, self.cfg.head.outputs()]);
        out.to_dtype(DType::F32)
    }
}

fn bias_of(l: &Linear) -> candle_core::Result<&Tensor> {
    match l.bias() {
        Some(b) => Ok(b),
        None => candle_core::bail!("linear layer without the expected bias"),
    }
}

/// Max over each element's points: `x` holds the points level by level (see [`ModelInputs`]).
fn segment_max(x: &Tensor, levels: &[usize], offsets: &[usize]) -> candle_core::Result<Tensor> {
    let last = levels.len() - 1;
    let mut m = x.narrow(0, offsets[last], levels[last])?;
    for p in (0..last).rev() {
        let lvl = x.narrow(0, offsets[p], levels[p])?;
        let cn = levels[p + 1];
        let head = lvl.narrow(0, 0, cn)?.maximum(&m)?;
        m = if levels[p] > cn {
            Tensor::cat(&[&head, &lvl.narrow(0, cn, levels[p] - cn)?], 0)?
        } else {
            head
        };
    }
    Ok(m)
}
