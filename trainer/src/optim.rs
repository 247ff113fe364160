//! AdamW with decoupled weight decay, the warmup + cosine learning-rate schedule, and global
//! gradient-norm clipping.
//!
//! The optimizer works on flattened per-parameter tensors in the model's walk order (what the
//! all-reduce hands back), and its state is exported by parameter *name*
//! (`exp_avg.<name>`, `exp_avg_sq.<name>`) so any process can resume it — unlike burn's
//! records, which are keyed by in-process `ParamId`s.
//!
//! On a half-precision backend (bf16) the moments and a master copy of every parameter are
//! kept in f32 ([`wide_dtype`]): the update is computed in f32 on the master and only its
//! rounded copy goes back into the model, so updates smaller than a bf16 ulp still accumulate.

use burn::tensor::backend::Backend;
use burn::tensor::{DType, FloatDType, Tensor, TensorData};

use crate::collective::ddp::{FlatLayout, Piece, Slice};
use crate::config::OptimConfig;
use crate::model::kernels::{AdamWScalars, fused_adamw, fused_squares};
use crate::model::params::{
    HostTensor, ParamTable, float_dtype, from_disk_layout, shared_tensor_to_vec, tensor_to_vec, to_disk_layout,
    wide_dtype,
};
use crate::{Error, Result};

/// Learning rate for optimizer step `step` (0-based) of `total`: linear warmup to `lr`, then
/// cosine decay to `min_lr` at the last step.
pub fn learning_rate(cfg: &OptimConfig, step: u64, total: u64) -> f64 {
    if cfg.warmup_steps > 0 && step < cfg.warmup_steps {
        return cfg.lr * (step + 1) as f64 / cfg.warmup_steps as f64;
    }
    let decay_steps = total.saturating_sub(cfg.warmup_steps).max(1);
    let progress = ((step - cfg.warmup_steps.min(step)) as f64 / decay_steps as f64).min(1.0);
    cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// √(Σ g²) over all gradients, read back once.
///
/// The squares are summed in f32 whatever the backend's float type: a bf16 `sum()` on
/// burn-cubecl 0.21 has no atomic add and takes the chained fallback reduce (2.4 s of a 2.9 s
/// bf16 step on an H100), and f32 also keeps the sum of 284 M squares from losing its small
/// terms. For f32 gradients the cast is a no-op, so the result is bit-identical to before.
/// With the fused pass (`HYWORLD_FUSED` naming `grad_norm`, cube backends) each gradient is
/// read once into f32 partial sums, added up here in f64 in a fixed order.
pub fn global_norm<B: Backend>(grads: &[Tensor<B, 1>]) -> f64 {
    if grads.is_empty() {
        return 0.0;
    }
    if let Some(partials) = fused_squares(grads) {
        let total: f64 = tensor_to_vec(partials).iter().map(|&x| x as f64).sum();
        return total.sqrt();
    }
    let squares: Vec<Tensor<B, 1>> =
        grads.iter().map(|g| g.clone().cast(FloatDType::F32).powi_scalar(2).sum()).collect();
    let total: f64 = tensor_to_vec(Tensor::cat(squares, 0)).iter().map(|&x| x as f64).sum();
    total.sqrt()
}

/// Scale factor that brings `norm` down to `max_norm` (1 when already below, or clip off).
pub fn clip_coefficient(norm: f64, max_norm: f64) -> f64 {
    if max_norm > 0.0 && norm > max_norm { max_norm / (norm + 1e-6) } else { 1.0 }
}

struct Moments<B: Backend> {
    exp_avg: Tensor<B, 1>,
    exp_avg_sq: Tensor<B, 1>,
}

/// One update's hyper-parameters (β, ε, weight decay, the bias corrections of this step, lr).
struct Hyper {
    b1: f64,
    b2: f64,
    eps: f64,
    wd: f64,
    bias1: f64,
    bias2: f64,
    lr: f64,
}

impl Hyper {
    /// Those of update number `step` (1-based).
    fn of(cfg: &OptimConfig, step: u64, lr: f64) -> Self {
        let (b1, b2) = (cfg.beta1, cfg.beta2);
        Hyper {
            b1,
            b2,
            eps: cfg.eps,
            wd: cfg.weight_decay,
            bias1: 1.0 - b1.powi(step as i32),
            bias2: 1.0 - b2.powi(step as i32),
            lr,
        }
    }

    /// The fused update's f32 scalars for a parameter that `decay`s or not, its gradient
    /// scaled by `clip` when that is below 1.
    fn scalars(&self, decay: bool, clip: f64) -> AdamWScalars {
        AdamWScalars {
            scale: if clip < 1.0 { clip as f32 } else { 1.0 },
            b1: self.b1 as f32,
            one_minus_b1: (1.0 - self.b1) as f32,
            b2: self.b2 as f32,
            one_minus_b2: (1.0 - self.b2) as f32,
            bias1: self.bias1 as f32,
            bias2: self.bias2 as f32,
            eps: self.eps as f32,
            lr: self.lr as f32,
            keep: if decay && self.wd > 0.0 { (1.0 - self.lr * self.wd) as f32 } else { 1.0 },
        }
    }
}

/// The update of one parameter as one kernel where it runs (a cube backend with `HYWORLD_FUSED`
/// naming `adamw`): the new master (its moments updated in `mom`) and, given `narrow`, the
/// master rounded to it. Else the master and the gradient back, for [`adamw_step`].
fn fused_step<B: Backend>(
    p: Tensor<B, 1>,
    g: Tensor<B, 1>,
    mom: &mut Moments<B>,
    scalars: &AdamWScalars,
    narrow: Option<DType>,
) -> std::result::Result<(Tensor<B, 1>, Option<Tensor<B, 1>>), (Tensor<B, 1>, Tensor<B, 1>)> {
    match fused_adamw((p, g, mom.exp_avg.clone(), mom.exp_avg_sq.clone()), scalars, narrow) {
        Ok((p, exp_avg, exp_avg_sq, param)) => {
            *mom = Moments { exp_avg, exp_avg_sq };
            Ok((p, param))
        }
        Err((p, g, _, _)) => Err((p, g)),
    }
}

/// The AdamW update of one tensor `p` (in the state's dtype) by its gradient `g`: element by
/// element, so any slice of a parameter updates to exactly the values of that slice of the
/// whole-parameter update — what makes the sharded optimizer bit-identical to the replicated one.
fn adamw_step<B: Backend>(
    p: Tensor<B, 1>,
    g: Tensor<B, 1>,
    mom: &mut Moments<B>,
    decay: bool,
    h: &Hyper,
) -> Tensor<B, 1> {
    mom.exp_avg = mom.exp_avg.clone() * h.b1 + g.clone() * (1.0 - h.b1);
    mom.exp_avg_sq = mom.exp_avg_sq.clone() * h.b2 + g.powi_scalar(2) * (1.0 - h.b2);
    let denom = (mom.exp_avg_sq.clone() / h.bias2).sqrt() + h.eps;
    let step = mom.exp_avg.clone() / h.bias1 / denom * h.lr;
    let p = if decay && h.wd > 0.0 { p * (1.0 - h.lr * h.wd) } else { p };
    p - step
}

/// AdamW state for every parameter of one model.
pub struct AdamW<B: Backend> {
    cfg: OptimConfig,
    /// Updates applied so far (the `t` of bias correction).
    pub step: u64,
    moments: Vec<Moments<B>>,
    decay: Vec<bool>,
    /// f32 master weights of a half-precision model (walk order), taken from the model at the
    /// first update; empty while the parameters are already in the state's float type.
    master: Vec<Tensor<B, 1>>,
}

/// The optimizer state's float type on backend `B` (f32 for a bf16 model).
fn state_dtype<B: Backend>() -> DType {
    wide_dtype(float_dtype::<B>())
}

fn state_tensor<B: Backend>(values: Vec<f32>, device: &B::Device) -> Tensor<B, 1> {
    let n = values.len();
    let data = match state_dtype::<B>() {
        DType::F32 => TensorData::new(values, [n]),
        _ => TensorData::new(values, [n]).convert::<B::FloatElem>(),
    };
    Tensor::from_data(data, (device, state_dtype::<B>()))
}

impl<B: Backend> AdamW<B> {
    /// Zero state for the parameters of `table`.
    pub fn new(cfg: &OptimConfig, table: &ParamTable, device: &B::Device) -> Self {
        let moments = table
            .specs
            .iter()
            .map(|s| Moments {
                exp_avg: Tensor::zeros([s.numel()], (device, state_dtype::<B>())),
                exp_avg_sq: Tensor::zeros([s.numel()], (device, state_dtype::<B>())),
            })
            .collect();
        AdamW {
            cfg: cfg.clone(),
            step: 0,
            moments,
            decay: table.specs.iter().map(|s| s.decay).collect(),
            master: Vec::new(),
        }
    }

    /// One AdamW update: returns the new parameter values. `grads` must already be averaged;
    /// they are scaled by `clip` when it is below 1. All vectors are in walk order.
    pub fn update(
        &mut self,
        params: Vec<Tensor<B, 1>>,
        grads: Vec<Tensor<B, 1>>,
        clip: f64,
        lr: f64,
    ) -> Vec<Tensor<B, 1>> {
        self.step += 1;
        let state = state_dtype::<B>();
        let param_dtype = params.first().map(|p| p.dtype()).unwrap_or(state);
        let half = param_dtype != state;
        if half && self.master.len() != params.len() {
            self.master = params.iter().map(|p| p.clone().cast(state)).collect();
        }
        let masters = if half { std::mem::take(&mut self.master) } else { params };
        let hyper = Hyper::of(&self.cfg, self.step, lr);
        let narrow = half.then_some(param_dtype);
        let (updated, rounded): (Vec<_>, Vec<_>) = masters
            .into_iter()
            .zip(grads)
            .zip(self.moments.iter_mut().zip(&self.decay))
            .map(|((p, g), (mom, &decay))| {
                match fused_step(p, g, mom, &hyper.scalars(decay, clip), narrow) {
                    Ok(done) => done,
                    Err((p, g)) => {
                        // burn's ops: the clip in the gradient's own dtype, then the update in the state's.
                        let g = if clip < 1.0 { g * clip } else { g };
                        (adamw_step(p, if half { g.cast(state) } else { g }, mom, decay, &hyper), None)
                    }
                }
            })
            .unzip();
        if !half {
            return updated;
        }
        self.master = updated;
        self.master
            .iter()
            .zip(rounded)
            .map(|(m, rounded)| rounded.unwrap_or_else(|| m.clone().cast(param_dtype)))
            .collect()
    }

    /// The state as named host tensors in file layout (`exp_avg.<name>`, `exp_avg_sq.<name>`).
    pub fn export(&self, table: &ParamTable) -> Vec<HostTensor> {
        moments_to_disk(table, self.export_raw())
    }

    /// The moments copied to the host as they are (burn layout, walk order): the only part of
    /// a checkpoint that must happen while training waits.
    pub fn export_raw(&self) -> Vec<(Vec<f32>, Vec<f32>)> {
        self.moments
            .iter()
            .map(|m| (shared_tensor_to_vec(m.exp_avg.clone()), shared_tensor_to_vec(m.exp_avg_sq.clone())))
            .collect()
    }

    /// [`AdamW::export_raw`] of the parameters with `keep[i]` only.
    pub fn export_raw_where(&self, keep: &[bool]) -> Vec<(Vec<f32>, Vec<f32>)> {
        self.moments
            .iter()
            .zip(keep)
            .filter(|(_, k)| **k)
            .map(|(m, _)| (shared_tensor_to_vec(m.exp_avg.clone()), shared_tensor_to_vec(m.exp_avg_sq.clone())))
            .collect()
    }

    /// The f32 master weights of the parameters with `keep[i]` (walk order, burn layout), for
    /// a checkpoint of a half-precision model; `None` when the model's own values are exact.
    pub fn master_values_where(&self, keep: &[bool]) -> Option<Vec<Vec<f32>>> {
        if self.master.is_empty() {
            return None;
        }
        Some(self.master.iter().zip(keep).filter(|(_, k)| **k).map(|(m, _)| shared_tensor_to_vec(m.clone())).collect())
    }

    /// Master weights from checkpointed values (walk order) when the model is half precision,
    /// so a resumed run updates the exact f32 weights; a no-op for an f32 model.
    pub fn set_master(&mut self, values: Vec<Vec<f32>>, device: &B::Device) {
        if state_dtype::<B>() != float_dtype::<B>() {
            self.master = values.into_iter().map(|v| state_tensor::<B>(v, device)).collect();
        }
    }

    /// State from every parameter's moments (burn layout, walk order) after `step` updates.
    pub fn from_moments(
        cfg: &OptimConfig,
        table: &ParamTable,
        moments: Vec<(Vec<f32>, Vec<f32>)>,
        step: u64,
        device: &B::Device,
    ) -> Self {
        AdamW {
            cfg: cfg.clone(),
            step,
            moments: moments
                .into_iter()
                .map(|(m, v)| Moments {
                    exp_avg: state_tensor::<B>(m, device),
                    exp_avg_sq: state_tensor::<B>(v, device),
                })
                .collect(),
            decay: table.specs.iter().map(|s| s.decay).collect(),
            master: Vec::new(),
        }
    }

    /// Restore state saved by [`AdamW::export`]; every parameter must be present.
    pub fn import(
        cfg: &OptimConfig,
        table: &ParamTable,
        tensors: &[HostTensor],
        step: u64,
        location: &str,
        device: &B::Device,
    ) -> Result<Self> {
        let by_name: std::collections::HashMap<&str, &HostTensor> =
            tensors.iter().map(|t| (t.name.as_str(), t)).collect();
        let mut moments = Vec::with_capacity(table.len());
        for spec in &table.specs {
            let get = |prefix: &str| -> Result<Tensor<B, 1>> {
                let key = format!("{prefix}.{}", spec.name);
                let t = by_name
                    .get(key.as_str())
                    .ok_or_else(|| Error::format(location, format!("optimizer state has no tensor {key}")))?;
                let mut renamed = (*t).clone();
                renamed.name = spec.name.clone();
                let values = from_disk_layout(spec, &renamed, location)?;
                Ok(state_tensor::<B>(values, device))
            };
            moments.push(Moments { exp_avg: get("exp_avg")?, exp_avg_sq: get("exp_avg_sq")? });
        }
        Ok(AdamW {
            cfg: cfg.clone(),
            step,
            moments,
            decay: table.specs.iter().map(|s| s.decay).collect(),
            master: Vec::new(),
        })
    }
}

/// AdamW over one rank's slice of the flat parameter space (`cluster.zero_stage` ≥ 1): f32
/// master weights (for a half-precision model) and moments of its owned pieces only
/// ([`FlatLayout::owned_pieces`]), a `1 / world` share of the replicated optimizer's. Each
/// piece updates element by element as its slice of the whole parameter would
/// ([`adamw_step`]), so a sharded run's weights are the replicated run's, bit for bit.
pub struct ShardedAdamW<B: Backend> {
    cfg: OptimConfig,
    /// Updates applied so far (the `t` of bias correction).
    pub step: u64,
    pieces: Vec<Piece>,
    decay: Vec<bool>,
    moments: Vec<Moments<B>>,
    /// The pieces' master weights in the state's float type, kept between updates only for a
    /// half-precision model; otherwise (and at the first update) read from the model.
    master: Vec<Tensor<B, 1>>,
}

/// The optimizer of one rank: all of it, or its slice.
pub enum Optimizer<B: Backend> {
    Replicated(AdamW<B>),
    Sharded(ShardedAdamW<B>),
}

impl<B: Backend> Optimizer<B> {
    /// Updates applied so far.
    pub fn step(&self) -> u64 {
        match self {
            Optimizer::Replicated(o) => o.step,
            Optimizer::Sharded(o) => o.step,
        }
    }
}

/// One owned piece of the optimizer state on the host (burn layout): what a sharded checkpoint
/// stores per piece.
#[derive(Clone, Debug, PartialEq)]
pub struct PieceState {
    pub piece: Piece,
    pub exp_avg: Vec<f32>,
    pub exp_avg_sq: Vec<f32>,
    /// The f32 master weights when the model is half precision (`None`: the model's own values
    /// are exact).
    pub master: Option<Vec<f32>>,
}

impl<B: Backend> ShardedAdamW<B> {
    /// Zero moments for rank `rank`'s pieces of `layout`.
    pub fn new(cfg: &OptimConfig, table: &ParamTable, layout: &FlatLayout, rank: usize, device: &B::Device) -> Self {
        let pieces = layout.owned_pieces(rank);
        let zeros = |p: &Piece| Tensor::zeros([p.within.len()], (device, state_dtype::<B>()));
        ShardedAdamW {
            cfg: cfg.clone(),
            step: 0,
            decay: pieces.iter().map(|p| table.specs[p.param].decay).collect(),
            moments: pieces.iter().map(|p| Moments { exp_avg: zeros(p), exp_avg_sq: zeros(p) }).collect(),
            pieces,
            master: Vec::new(),
        }
    }

    /// The owned pieces, in flat order.
    pub fn pieces(&self) -> &[Piece] {
        &self.pieces
    }

    /// One update of the owned slice: `grads` are its summed gradient values (owned parts in flat
    /// order, as the exchange hands them), scaled by `clip` when it is below 1; `params` the
    /// model's current values in walk order (read for the masters at the first update). Returns
    /// the slice's new values, in the same order and where the gradient was (host or device),
    /// for the all-gather.
    pub fn update(
        &mut self,
        params: &[Tensor<B, 1>],
        grads: &Slice<B>,
        clip: f64,
        lr: f64,
        device: &B::Device,
    ) -> Slice<B> {
        self.step += 1;
        if self.master.len() != self.pieces.len() {
            self.master = self
                .pieces
                .iter()
                .map(|p| params[p.param].clone().slice([p.within.clone()]).cast(state_dtype::<B>()))
                .collect();
        }
        let hyper = Hyper::of(&self.cfg, self.step, lr);
        let masters = std::mem::take(&mut self.master);
        let mut at = 0;
        for ((piece, p), (mom, &decay)) in self.pieces.iter().zip(masters).zip(self.moments.iter_mut().zip(&self.decay))
        {
            let n = piece.within.len();
            let g = grads.range(at, n, device);
            at += n;
            let p = match fused_step(p, g, mom, &hyper.scalars(decay, clip), None) {
                Ok((p, _)) => p,
                Err((p, g)) => {
                    let g = g.cast(state_dtype::<B>());
                    adamw_step(p, if clip < 1.0 { g * clip } else { g }, mom, decay, &hyper)
                }
            };
            self.master.push(p);
        }
        // The new slice, where the gradient was (before the masters may be dropped below).
        let mine = match grads {
            Slice::Host(_) => Slice::Host(self.master.iter().flat_map(|m| shared_tensor_to_vec(m.clone())).collect()),
            Slice::Tensor(_) if self.master.is_empty() => Slice::Tensor(Tensor::empty([0], (device, DType::F32))),
            Slice::Tensor(_) => {
                Slice::Tensor(Tensor::cat(self.master.iter().map(|m| m.clone().cast(DType::F32)).collect(), 0))
            }
        };
        // A model in the state's own float type holds the masters exactly once the slice is
        // all-gathered into it: keeping a copy would cost 4 bytes per owned element for nothing,
        // so the next update reads them from the model again (bit for bit the same values).
        if params.first().is_some_and(|p| p.dtype() == state_dtype::<B>()) {
            self.master.clear();
        }
        mine
    }

    /// The state of every owned piece, copied to the host; masters only for a half-precision
    /// model (`half`).
    pub fn export_pieces(&self, half: bool) -> Vec<PieceState> {
        self.pieces
            .iter()
            .enumerate()
            .map(|(i, piece)| PieceState {
                piece: piece.clone(),
                exp_avg: shared_tensor_to_vec(self.moments[i].exp_avg.clone()),
                exp_avg_sq: shared_tensor_to_vec(self.moments[i].exp_avg_sq.clone()),
                master: (half && !self.master.is_empty()).then(|| shared_tensor_to_vec(self.master[i].clone())),
            })
            .collect()
    }

    /// Moments (and, when given, masters) of the owned pieces from `source`, which returns the
    /// burn-layout values of `(parameter, element range)` for `"exp_avg"`, `"exp_avg_sq"` and
    /// `"master"` (`None` for masters the checkpoint does not hold: they are then taken from the
    /// model at the first update).
    pub fn import(
        &mut self,
        step: u64,
        source: &mut dyn FnMut(&str, &Piece) -> Result<Option<Vec<f32>>>,
        device: &B::Device,
    ) -> Result<()> {
        self.step = step;
        let mut masters = Vec::with_capacity(self.pieces.len());
        for (piece, mom) in self.pieces.iter().zip(&mut self.moments) {
            let missing = |kind: &str| Error::Invalid(format!("optimizer state has no {kind} for {piece:?}"));
            mom.exp_avg = state_tensor::<B>(source("exp_avg", piece)?.ok_or_else(|| missing("exp_avg"))?, device);
            mom.exp_avg_sq =
                state_tensor::<B>(source("exp_avg_sq", piece)?.ok_or_else(|| missing("exp_avg_sq"))?, device);
            masters.push(source("master", piece)?.map(|v| state_tensor::<B>(v, device)));
        }
        self.master =
            if masters.iter().all(Option::is_some) { masters.into_iter().flatten().collect() } else { Vec::new() };
        Ok(())
    }
}

/// Named file-layout tensors from [`AdamW::export_raw`]'s output.
pub fn moments_to_disk(table: &ParamTable, raw: Vec<(Vec<f32>, Vec<f32>)>) -> Vec<HostTensor> {
    moments_of_specs_to_disk(&table.specs, raw)
}

/// [`moments_to_disk`] for the parameters `specs` (one rank's share).
pub fn moments_of_specs_to_disk(
    specs: &[crate::model::params::ParamSpec],
    raw: Vec<(Vec<f32>, Vec<f32>)>,
) -> Vec<HostTensor> {
    let mut out = Vec::with_capacity(2 * raw.len());
    for (spec, (m, v)) in specs.iter().zip(raw) {
        for (prefix, values) in [("exp_avg", m), ("exp_avg_sq", v)] {
            let mut host = to_disk_layout(spec, values);
            host.name = format!("{prefix}.{}", spec.name);
            out.push(host);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;

    type B = NdArray<f32>;

    #[test]
    fn schedule_warms_up_linearly_then_decays_to_the_floor() {
        let cfg = OptimConfig { lr: 1.0, min_lr: 0.1, warmup_steps: 10, ..OptimConfig::default() };
        assert!((learning_rate(&cfg, 0, 100) - 0.1).abs() < 1e-12);
        assert!((learning_rate(&cfg, 9, 100) - 1.0).abs() < 1e-12);
        assert!((learning_rate(&cfg, 10, 100) - 1.0).abs() < 1e-12);
        assert!((learning_rate(&cfg, 55, 100) - 0.55).abs() < 1e-12);
        assert!((learning_rate(&cfg, 100, 100) - 0.1).abs() < 1e-12);
        assert!((learning_rate(&cfg, 150, 100) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn clip_scales_only_above_the_limit() {
        assert_eq!(clip_coefficient(0.5, 1.0), 1.0);
        assert!((clip_coefficient(4.0, 1.0) - 0.25).abs() < 1e-6);
        assert_eq!(clip_coefficient(4.0, 0.0), 1.0);
    }

    /// A table of one vector parameter `name` of `n` values.
    fn one_param(name: &str, n: usize, decay: bool) -> ParamTable {
        ParamTable {
            specs: vec![crate::model::params::ParamSpec {
                name: name.into(),
                shape: vec![n],
                id: burn::module::ParamId::new(),
                layout: crate::model::params::DiskLayout::Same,
                decay,
            }],
        }
    }

    #[test]
    fn adamw_first_step_matches_closed_form() {
        // After one step m̂ = g and v̂ = g², so the update is lr·g/(|g| + eps) plus decay.
        let device = Default::default();
        let cfg = OptimConfig { weight_decay: 0.1, eps: 1e-8, ..OptimConfig::default() };
        let table = one_param("w", 3, true);
        let mut opt = AdamW::<B>::new(&cfg, &table, &device);
        let p = Tensor::<B, 1>::from_floats([1.0, -2.0, 0.5], &device);
        let g = Tensor::<B, 1>::from_floats([0.3, -0.1, 2.0], &device);
        let lr = 0.01;
        let out = tensor_to_vec(opt.update(vec![p], vec![g], 1.0, lr).remove(0));
        let expect = [1.0 * (1.0 - lr * 0.1) - lr, -2.0 * (1.0 - lr * 0.1) + lr, 0.5 * (1.0 - lr * 0.1) - lr];
        for (o, e) in out.iter().zip(expect) {
            assert!((*o as f64 - e).abs() < 1e-6, "{o} vs {e}");
        }
        let state = opt.export(&table);
        assert_eq!(state[0].name, "exp_avg.w");
        let back = AdamW::<B>::import(&cfg, &table, &state, 1, "mem", &device).unwrap();
        assert_eq!(back.export(&table), state);
    }

    #[test]
    fn only_half_precision_gets_f32_state_and_master_weights() {
        use crate::model::params::wide_dtype;
        use burn::tensor::DType;
        assert_eq!(wide_dtype(DType::BF16), DType::F32);
        assert_eq!(wide_dtype(DType::F16), DType::F32);
        assert_eq!(wide_dtype(DType::F32), DType::F32);
        assert_eq!(wide_dtype(DType::F64), DType::F64);
        // An f32 model is its own master: checkpoints read the model, resume sets nothing.
        let device = Default::default();
        let table = one_param("w", 2, false);
        let mut opt = AdamW::<B>::new(&OptimConfig::default(), &table, &device);
        let p = Tensor::<B, 1>::from_floats([1.0, 2.0], &device);
        let g = Tensor::<B, 1>::from_floats([0.5, -0.5], &device);
        opt.update(vec![p], vec![g], 1.0, 0.1);
        assert!(opt.master_values_where(&[true]).is_none());
        opt.set_master(vec![vec![9.0, 9.0]], &device);
        assert!(opt.master_values_where(&[true]).is_none());
    }

    #[test]
    fn global_norm_is_euclidean_over_all_tensors() {
        let device = Default::default();
        let a = Tensor::<B, 1>::from_floats([3.0, 0.0], &device);
        let b = Tensor::<B, 1>::from_floats([4.0], &device);
        assert!((global_norm(&[a, b]) - 5.0).abs() < 1e-6);
    }

    #[test]
    fn global_norm_of_f32_gradients_is_bit_identical_to_the_uncast_sum() {
        let device = Default::default();
        let grads: Vec<Tensor<B, 1>> = [1000usize, 37, 4096]
            .iter()
            .enumerate()
            .map(|(k, &n)| {
                let values: Vec<f32> = (0..n).map(|i| ((i * 7919 + k * 104_729) % 2003) as f32 / 997.0 - 1.0).collect();
                Tensor::from_floats(values.as_slice(), &device)
            })
            .collect();
        let squares: Vec<Tensor<B, 1>> = grads.iter().map(|g| g.clone().powi_scalar(2).sum()).collect();
        let uncast = tensor_to_vec(Tensor::cat(squares, 0)).iter().map(|&x| x as f64).sum::<f64>().sqrt();
        assert_eq!(global_norm(&grads).to_bits(), uncast.to_bits());
    }
}
