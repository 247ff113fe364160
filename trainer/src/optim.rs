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

use crate::config::OptimConfig;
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
pub fn global_norm<B: Backend>(grads: &[Tensor<B, 1>]) -> f64 {
    if grads.is_empty() {
        return 0.0;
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

    /// One AdamW update: returns the new parameter values. `grads` must already be averaged
    /// and clipped; all vectors are in walk order.
    pub fn update(&mut self, params: Vec<Tensor<B, 1>>, grads: Vec<Tensor<B, 1>>, lr: f64) -> Vec<Tensor<B, 1>> {
        self.step += 1;
        let (b1, b2, eps, wd) = (self.cfg.beta1, self.cfg.beta2, self.cfg.eps, self.cfg.weight_decay);
        let bias1 = 1.0 - b1.powi(self.step as i32);
        let bias2 = 1.0 - b2.powi(self.step as i32);
        let state = state_dtype::<B>();
        let param_dtype = params.first().map(|p| p.dtype()).unwrap_or(state);
        let half = param_dtype != state;
        if half && self.master.len() != params.len() {
            self.master = params.iter().map(|p| p.clone().cast(state)).collect();
        }
        let masters = if half { std::mem::take(&mut self.master) } else { params };
        let updated: Vec<Tensor<B, 1>> = masters
            .into_iter()
            .zip(grads)
            .zip(self.moments.iter_mut().zip(&self.decay))
            .map(|((p, g), (mom, &decay))| {
                let g = if half { g.cast(state) } else { g };
                mom.exp_avg = mom.exp_avg.clone() * b1 + g.clone() * (1.0 - b1);
                mom.exp_avg_sq = mom.exp_avg_sq.clone() * b2 + g.powi_scalar(2) * (1.0 - b2);
                let denom = (mom.exp_avg_sq.clone() / bias2).sqrt() + eps;
                let step = mom.exp_avg.clone() / bias1 / denom * lr;
                let p = if decay && wd > 0.0 { p * (1.0 - lr * wd) } else { p };
                p - step
            })
            .collect();
        if !half {
            return updated;
        }
        self.master = updated;
        self.master.iter().map(|m| m.clone().cast(param_dtype)).collect()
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
        let out = tensor_to_vec(opt.update(vec![p], vec![g], lr).remove(0));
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
        opt.update(vec![p], vec![g], 0.1);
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
