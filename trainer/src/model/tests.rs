//! Checks of the world model against independent references: a naive attention written out in
//! f64 loops, finite differences of the whole pre-training loss, the causal mask, a hand-computed
//! weighted cross-entropy, and the HF parameter names.

use burn::backend::{Autodiff, NdArray};
use burn::module::{ModuleMapper, Param};
use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor, TensorData};

use super::layers::{RotaryHalf, causal_mask};
use super::params::{ParamTable, float_zeros, tensor_to_vec};
use super::world_model::{WorldModel, WorldModelDims};
use crate::config::ModelConfig;
use crate::data::batch::PretrainBatch;
use crate::tokenize::vocab::{self, VocabLayout};

type Cpu = NdArray<f32>;
type Cpu64 = Autodiff<NdArray<f64>>;

pub(crate) fn layout() -> VocabLayout {
    VocabLayout { specials: 8, language: 4, visual: 6, action: 6 }
}

pub(crate) fn dims(std: f64) -> WorldModelDims {
    WorldModelDims {
        model: ModelConfig {
            hidden_size: 8,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            num_key_value_heads: 1,
            intermediate_size: 12,
            rope_theta: 10_000.0,
            rms_norm_eps: 1e-5,
            latent_hidden_size: 6,
            initializer_range: std,
        },
        vocab_size: layout().vocab_size() as usize,
        latent_dim: 5,
    }
}

/// Two rows of `[bos] L [boi] V V [eoi] Q [boa] A [eoa] pad`-shaped sequences.
pub(crate) fn batch() -> PretrainBatch {
    let l = layout();
    let row = |a: u32, v: u32| {
        vec![
            vocab::BOS,
            l.language_id(a % 4),
            vocab::BOI,
            l.visual_id(v % 6),
            l.visual_id((v + 1) % 6),
            vocab::EOI,
            vocab::QUERY,
            vocab::BOA,
            l.action_id((a + v) % 6),
            vocab::EOA,
            l.language_id((a + 1) % 4),
            vocab::PAD,
        ]
    };
    let ids: Vec<i32> = row(1, 2).into_iter().chain(row(3, 5)).map(|x| x as i32).collect();
    let z2 = vec![0.3, -0.2, 0.9, 0.0, -1.1, 0.5, 0.4, -0.3, 0.2, 0.1];
    PretrainBatch::from_parts(2, 12, 5, ids, vec![6, 6], z2, &l, 0.5)
}

pub(crate) fn scalar64<B: Backend>(t: Tensor<B, 1>) -> f64 {
    t.into_data().convert::<f64>().to_vec::<f64>().unwrap()[0]
}

#[test]
fn parameter_names_are_the_hf_llama_names() {
    let model = WorldModel::<Cpu>::new(&dims(0.02), 1, &Default::default());
    let table = ParamTable::of(&model);
    let names: Vec<&str> = table.specs.iter().map(|s| s.name.as_str()).collect();
    for expected in [
        "model.embed_tokens.weight",
        "model.layers.0.self_attn.q_proj.weight",
        "model.layers.0.self_attn.k_proj.weight",
        "model.layers.0.self_attn.v_proj.weight",
        "model.layers.0.self_attn.o_proj.weight",
        "model.layers.1.mlp.gate_proj.weight",
        "model.layers.1.mlp.up_proj.weight",
        "model.layers.1.mlp.down_proj.weight",
        "model.layers.1.input_layernorm.weight",
        "model.layers.1.post_attention_layernorm.weight",
        "model.norm.weight",
        "lm_head.weight",
        "latent_query",
        "latent_head.fc1.weight",
        "latent_head.fc1.bias",
        "latent_head.fc2.weight",
        "latent_head.fc2.bias",
    ] {
        assert!(names.contains(&expected), "missing {expected} in {names:?}");
    }
    assert_eq!(names.len(), 1 + 2 * 9 + 1 + 1 + 1 + 4);
    let q = &table.specs[table.index_of("model.layers.0.self_attn.q_proj.weight").unwrap()];
    assert_eq!(q.disk_shape(), vec![8, 8]);
    let k = &table.specs[table.index_of("model.layers.0.self_attn.k_proj.weight").unwrap()];
    assert_eq!(k.disk_shape(), vec![4, 8], "HF layout is [out, in]");
    let norm = &table.specs[table.index_of("model.norm.weight").unwrap()];
    let bias = &table.specs[table.index_of("latent_head.fc1.bias").unwrap()];
    assert!(!norm.decay && !bias.decay && q.decay);
}

/// Naive f64 attention of layer 0 from the module's own weights (burn layout [in, out]).
fn naive_attention(x: &[f64], s: usize, d: usize, h: usize, kv: usize, w: [&[f32]; 4], theta: f64) -> Vec<f64> {
    let hd = d / h;
    let proj = |wt: &[f32], out: usize| -> Vec<f64> {
        let mut y = vec![0.0; s * out];
        for t in 0..s {
            for o in 0..out {
                y[t * out + o] = (0..d).map(|i| x[t * d + i] * wt[i * out + o] as f64).sum();
            }
        }
        y
    };
    let rope = |v: &mut [f64], heads: usize| {
        for t in 0..s {
            for hh in 0..heads {
                let base = t * heads * hd + hh * hd;
                let orig: Vec<f64> = v[base..base + hd].to_vec();
                for e in 0..hd {
                    let i = e % (hd / 2);
                    let angle = t as f64 * theta.powf(-(2.0 * i as f64) / hd as f64);
                    let rot = if e < hd / 2 { -orig[e + hd / 2] } else { orig[e - hd / 2] };
                    v[base + e] = orig[e] * angle.cos() + rot * angle.sin();
                }
            }
        }
    };
    let mut q = proj(w[0], h * hd);
    let mut k = proj(w[1], kv * hd);
    let v = proj(w[2], kv * hd);
    rope(&mut q, h);
    rope(&mut k, kv);
    let mut attn = vec![0.0; s * h * hd];
    for hh in 0..h {
        let g = hh / (h / kv);
        for t in 0..s {
            let scores: Vec<f64> = (0..=t)
                .map(|u| {
                    (0..hd).map(|e| q[t * h * hd + hh * hd + e] * k[u * kv * hd + g * hd + e]).sum::<f64>()
                        / (hd as f64).sqrt()
                })
                .collect();
            let max = scores.iter().cloned().fold(f64::MIN, f64::max);
            let exps: Vec<f64> = scores.iter().map(|x| (x - max).exp()).collect();
            let z: f64 = exps.iter().sum();
            for e in 0..hd {
                attn[t * h * hd + hh * hd + e] = (0..=t).map(|u| exps[u] / z * v[u * kv * hd + g * hd + e]).sum();
            }
        }
    }
    let mut out = vec![0.0; s * d];
    for t in 0..s {
        for j in 0..d {
            out[t * d + j] = (0..h * hd).map(|i| attn[t * h * hd + i] * w[3][i * d + j] as f64).sum();
        }
    }
    out
}

#[test]
fn attention_with_rope_and_gqa_matches_a_naive_implementation() {
    let device = Default::default();
    let dims = dims(0.5);
    let model = WorldModel::<Cpu>::new(&dims, 7, &device);
    let attn = &model.model.layers[0].self_attn;
    let (s, d) = (9, 8);
    let x: Vec<f32> = (0..s * d).map(|i| ((i * 37 % 17) as f32 - 8.0) / 5.0).collect();
    let xt = Tensor::<Cpu, 3>::from_data(TensorData::new(x.clone(), [1, s, d]), &device);
    let rope = RotaryHalf::sequential(s, d / 2, dims.model.rope_theta, &device);
    let ours = tensor_to_vec(attn.forward(xt, &rope, &causal_mask::<Cpu>(s, &device)));
    let w: Vec<Vec<f32>> = [&attn.q_proj, &attn.k_proj, &attn.v_proj, &attn.o_proj]
        .iter()
        .map(|l| tensor_to_vec(l.weight.val()))
        .collect();
    let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
    let naive = naive_attention(&x64, s, d, 2, 1, [&w[0], &w[1], &w[2], &w[3]], dims.model.rope_theta);
    let max_diff = ours.iter().zip(&naive).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
    assert!(max_diff < 1e-5, "max |ours − naive| = {max_diff}");
}

#[test]
fn changing_a_later_token_leaves_earlier_logits_bit_identical() {
    let device = Default::default();
    let model = WorldModel::<Cpu>::new(&dims(0.5), 3, &device);
    let logits_of = |ids: Vec<i64>| {
        let s = ids.len();
        let input = Tensor::<Cpu, 2, Int>::from_data(TensorData::new(ids, [1, s]), &device);
        tensor_to_vec(model.logits(model.hidden_states(input, float_zeros([1, s], &device))))
    };
    let base: Vec<i64> = vec![1, 9, 3, 14, 15, 4, 5, 20, 6, 10];
    let mut changed = base.clone();
    changed[6] = 21;
    let (a, b) = (logits_of(base), logits_of(changed));
    let v = layout().vocab_size() as usize;
    for pos in 0..6 {
        for j in 0..v {
            assert_eq!(a[pos * v + j].to_bits(), b[pos * v + j].to_bits(), "position {pos} changed");
        }
    }
    assert_ne!(a[6 * v..7 * v], b[6 * v..7 * v], "the changed position itself must differ");
}

/// Adds `delta` to one element of the `target`-th parameter in walk order (finite differences).
pub(crate) struct Perturb {
    pub target: usize,
    pub element: usize,
    pub delta: f64,
    pub seen: usize,
}

impl<B: Backend> ModuleMapper<B> for Perturb {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let index = self.seen;
        self.seen += 1;
        if index != self.target {
            return param;
        }
        let (id, t, mapper) = param.consume();
        let shape = t.shape();
        let mut delta = vec![0.0f64; shape.num_elements()];
        delta[self.element] = self.delta;
        let device = t.device();
        Param::from_mapped_value(
            id,
            t + Tensor::from_data(TensorData::new(delta, shape), (&device, super::params::float_dtype::<B>())),
            mapper,
        )
    }
}

/// The attention's softmax and the CE's log-softmax: burn's backward of both must match finite
/// differences of the forward (along an inner and the last dimension).
#[test]
fn softmax_backward_is_the_closed_form() {
    use burn::tensor::activation::{log_softmax, softmax};
    // f64 explicitly: the device's default float type is process-global (params::float_tensor).
    use burn::tensor::DType::F64;
    let device = Default::default();
    let mut rng = crate::rng::Rng::new(3);
    let x: Vec<f64> = (0..24).map(|_| 3.0 * rng.normal()).collect();
    let w: Vec<f64> = (0..24).map(|_| rng.normal()).collect();
    let weights = Tensor::<Cpu64, 3>::from_data(TensorData::new(w, [2, 3, 4]), (&device, F64));
    for (name, f) in [
        ("softmax", (|t: Tensor<Cpu64, 3>, d| softmax(t, d)) as fn(Tensor<Cpu64, 3>, usize) -> Tensor<Cpu64, 3>),
        ("log_softmax", |t, d| log_softmax(t, d)),
    ] {
        for dim in [1, 2] {
            let loss_at = |values: Vec<f64>| {
                let t =
                    Tensor::<Cpu64, 3>::from_data(TensorData::new(values, [2, 3, 4]), (&device, F64)).require_grad();
                (f(t.clone(), dim) * weights.clone()).sum().into_scalar()
            };
            let input =
                Tensor::<Cpu64, 3>::from_data(TensorData::new(x.clone(), [2, 3, 4]), (&device, F64)).require_grad();
            let grads = (f(input.clone(), dim) * weights.clone()).sum().backward();
            let analytic = input.grad(&grads).unwrap().into_data().to_vec::<f64>().unwrap();
            for i in 0..x.len() {
                let eps = 1e-6;
                let (mut plus, mut minus) = (x.clone(), x.clone());
                plus[i] += eps;
                minus[i] -= eps;
                let fd = (loss_at(plus) - loss_at(minus)) / (2.0 * eps);
                assert!(
                    (fd - analytic[i]).abs() <= 1e-6 * (1.0 + fd.abs()),
                    "{name} dim {dim} [{i}]: {fd} vs {}",
                    analytic[i]
                );
            }
        }
    }
}

#[test]
fn the_parameter_count_without_building_is_the_built_models() {
    let d = dims(0.02);
    let model = WorldModel::<Cpu>::new(&d, 1, &Default::default());
    assert_eq!(d.parameter_count(), ParamTable::of(&model).numel());
    let largest = ParamTable::of(&model).specs.iter().map(|s| s.numel()).max().unwrap();
    assert_eq!(d.largest_parameter(), largest);
}
