//! Checks of the co-fine-tuning model against independent references: one attention over the
//! concatenated towers with the block mask written out by hand, the mask's guarantees, finite
//! differences through the joint attention, and the loss pieces' closed forms.

use burn::backend::{Autodiff, NdArray};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::activation::log_softmax;
use burn::tensor::backend::Backend;
use burn::tensor::{Bool, Int, Tensor, TensorData};

use super::action_expert::selection_kl;
use super::layers::{RotaryHalf, attend, repeat_kv};
use super::params::{
    ParamTable, float_tensor, gradients_in_order, int_tensor, load_values, module_values, tensor_to_vec,
};
use super::tests::Perturb;
use super::vla::{VlaDims, VlaModel};
use super::world_model::WorldModelDims;
use crate::config::{ActionHead, CofinetuneConfig, ModelConfig, SelectionKl};
use crate::rng::Rng;

type Cpu = NdArray<f32>;
type Cpu64 = Autodiff<NdArray<f64>>;

const VOCAB: usize = 20;
const STEPS: usize = 8;

fn dims(head: ActionHead) -> VlaDims {
    let world = WorldModelDims {
        model: ModelConfig {
            hidden_size: 8,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            num_key_value_heads: 1,
            intermediate_size: 12,
            latent_hidden_size: 6,
            initializer_range: 0.3,
            ..ModelConfig::default()
        },
        vocab_size: VOCAB,
        latent_dim: 5,
    };
    let cfg = CofinetuneConfig {
        head,
        expert_hidden_size: 6,
        expert_intermediate_size: 10,
        selection_queries: 3,
        selection_heads: 2,
        pe_frequencies: 2,
        ..CofinetuneConfig::default()
    };
    VlaDims::new(world, &cfg, 3, STEPS, if head == ActionHead::Selection { 4 } else { 0 })
}

/// Every parameter redrawn from N(0, 0.3²) (the zero-initialised flow output layer would hide
/// every upstream gradient).
fn randomised<B: Backend>(model: VlaModel<B>, seed: u64) -> VlaModel<B> {
    let mut rng = Rng::new(seed);
    let values =
        module_values(&model).into_iter().map(|v| v.iter().map(|_| (rng.normal() * 0.3) as f32).collect()).collect();
    load_values(model, values)
}

/// Two rows: lengths 6 and 4 (the second padded), Q last.
struct Inputs {
    ids: Vec<i64>,
    lengths: Vec<usize>,
    q: Vec<i64>,
}

fn inputs() -> Inputs {
    Inputs { ids: vec![1, 9, 3, 12, 5, 7, 1, 4, 15, 7, 0, 0], lengths: vec![6, 4], q: vec![5, 3] }
}

struct Tensors<B: Backend> {
    ids: Tensor<B, 2, Int>,
    query_mask: Tensor<B, 2>,
    q: Tensor<B, 1, Int>,
    state: Tensor<B, 2>,
    x_tau: Tensor<B, 3>,
    tau_emb: Tensor<B, 2>,
}

fn tensors<B: Backend>(x: &Inputs, seed: u64, device: &B::Device) -> Tensors<B> {
    let mut rng = Rng::new(seed);
    let mut draws = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.normal() as f32).collect() };
    let qm: Vec<f32> = (0..12).map(|i| if (i == 5) || (i == 6 + 3) { 1.0 } else { 0.0 }).collect();
    Tensors {
        ids: int_tensor(x.ids.clone(), [2, 6], device),
        query_mask: float_tensor(qm, [2, 6], device),
        q: int_tensor(x.q.clone(), [2], device),
        state: float_tensor(draws(2 * 13), [2, 13], device),
        x_tau: float_tensor(draws(2 * STEPS * 3), [2, STEPS, 3], device),
        tau_emb: float_tensor(draws(2 * 6), [2, 6], device),
    }
}

fn velocity<B: Backend>(model: &VlaModel<B>, x: &Inputs, t: &Tensors<B>) -> Tensor<B, 3> {
    let ctx = model.backbone(t.ids.clone(), t.query_mask.clone(), t.q.clone(), x.lengths.clone());
    model.velocity(&ctx, t.state.clone(), t.x_tau.clone(), t.tau_emb.clone())
}

/// The joint mask over `[backbone S ; expert A]`, written from the spec: backbone rows causal
/// over backbone columns only; expert rows see non-pad backbone columns and every expert column.
fn joint_mask(lengths: &[usize], s: usize, a: usize) -> Vec<bool> {
    let mut out = Vec::new();
    for &len in lengths {
        for r in 0..s + a {
            for c in 0..s + a {
                let blocked = if r < s { c >= s || c > r } else { c < s && c >= len };
                out.push(blocked);
            }
        }
    }
    out
}

/// Both towers through one attention over the concatenated sequence per layer; returns
/// (backbone final states, expert final states).
fn joint_reference<B: Backend>(
    m: &VlaModel<B>,
    x: &Inputs,
    t: &Tensors<B>,
    expert_tokens: Tensor<B, 3>,
) -> (Tensor<B, 3>, Tensor<B, 3>) {
    let device = t.ids.device();
    let (s, a) = (6, expert_tokens.dims()[1]);
    let embedded = m.model.embed_tokens.forward(t.ids.clone());
    let qm = t.query_mask.clone().unsqueeze_dim::<3>(2);
    let mut xb = embedded * (qm.clone().neg() + 1.0) + qm * m.latent_query.val().unsqueeze::<3>();
    let mut xe = expert_tokens;
    let rope = RotaryHalf::<B>::sequential(s, 4, 10_000.0, &device);
    let mask =
        Tensor::<B, 3, Bool>::from_data(TensorData::new(joint_mask(&x.lengths, s, a), [2, s + a, s + a]), &device);
    for (bl, el) in m.model.layers.iter().zip(&m.action_expert.layers) {
        let hb = bl.input_layernorm.forward(xb.clone());
        let he = el.input_layernorm.forward(xe.clone());
        let q =
            Tensor::cat(vec![bl.self_attn.queries(hb.clone(), Some(&rope)), el.self_attn.queries(he.clone(), None)], 2);
        let (kb, vb) = bl.self_attn.keys_values(hb, Some(&rope));
        let (ke, ve) = el.self_attn.keys_values(he, None);
        let k = repeat_kv(Tensor::cat(vec![kb, ke], 2), 2);
        let v = repeat_kv(Tensor::cat(vec![vb, ve], 2), 2);
        let o = attend(q, k, v, &mask).swap_dims(1, 2).reshape([2, s + a, 8]);
        xb = xb + bl.self_attn.o_proj.forward(o.clone().slice([0..2, 0..s, 0..8]));
        xe = xe + el.self_attn.o_proj.forward(o.slice([0..2, s..s + a, 0..8]));
        xb = xb.clone() + bl.mlp.forward(bl.post_attention_layernorm.forward(xb));
        xe = xe.clone() + el.mlp.forward(el.post_attention_layernorm.forward(xe));
    }
    (m.model.norm.forward(xb), m.action_expert.norm.forward(xe))
}

fn max_abs_diff<B: Backend, const D: usize>(a: Tensor<B, D>, b: Tensor<B, D>) -> f32 {
    tensor_to_vec(a).iter().zip(tensor_to_vec(b)).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn the_two_pass_expert_equals_one_joint_attention_and_expert_inputs_never_reach_the_backbone() {
    let device = Default::default();
    let m = randomised(VlaModel::<Cpu>::new(&dims(ActionHead::Flow), 1, &device), 2);
    let x = inputs();
    let t = tensors::<Cpu>(&x, 3, &device);
    let head = m.flow_head.as_ref().unwrap();
    let ctx = m.backbone(t.ids.clone(), t.query_mask.clone(), t.q.clone(), x.lengths.clone());
    let tokens = Tensor::cat(
        vec![
            m.action_expert.prefix(t.state.clone(), ctx.z_hat.clone()),
            head.tokens(t.x_tau.clone(), t.tau_emb.clone()),
        ],
        1,
    );
    let ours = m.expert_states(&ctx, t.state.clone(), head.tokens(t.x_tau.clone(), t.tau_emb.clone()));
    let (backbone_ref, expert_ref) = joint_reference(&m, &x, &t, tokens.clone());
    assert!(max_abs_diff(ours, expert_ref) < 1e-5);
    // Our backbone pass is the world model's plain causal one.
    let (hidden, _) = m.model.forward(t.ids.clone(), t.query_mask.clone(), &m.latent_query, 10_000.0, 4);
    assert!(max_abs_diff(hidden, backbone_ref.clone()) < 1e-5);

    // Other expert inputs: backbone rows of the joint attention are bit-identical.
    let other = tokens.clone() * 3.0 + 1.0;
    let (backbone_other, expert_other) = joint_reference(&m, &x, &t, other);
    assert_eq!(tensor_to_vec(backbone_other), tensor_to_vec(backbone_ref));
    assert!(max_abs_diff(expert_other, joint_reference(&m, &x, &t, tokens).1) > 1e-3);
}

#[test]
fn expert_tokens_see_each_other_but_not_the_backbone_padding() {
    let device = Default::default();
    let m = randomised(VlaModel::<Cpu>::new(&dims(ActionHead::Flow), 1, &device), 4);
    let x = inputs();
    let t = tensors::<Cpu>(&x, 5, &device);
    let base = tensor_to_vec(velocity(&m, &x, &t));
    // Move only the first waypoint: the last waypoint's velocity changes (bidirectional).
    let mut moved = tensor_to_vec(t.x_tau.clone());
    moved[0] += 1.0;
    let t2 = Tensors { x_tau: float_tensor(moved, [2, STEPS, 3], &device), ..tensors::<Cpu>(&x, 5, &device) };
    let other = tensor_to_vec(velocity(&m, &x, &t2));
    let last = (STEPS - 1) * 3;
    assert!((base[last] - other[last]).abs() > 1e-6, "{} vs {}", base[last], other[last]);
    // Change the second row's pad tokens: nothing changes, bit for bit.
    let mut padded = inputs();
    padded.ids[10] = 17;
    padded.ids[11] = 13;
    let t3 = tensors::<Cpu>(&padded, 5, &device);
    assert_eq!(tensor_to_vec(velocity(&m, &padded, &t3)), base);
}

fn scalar(t: Tensor<Cpu64, 1>) -> f64 {
    t.into_data().convert::<f64>().to_vec::<f64>().unwrap()[0]
}

/// Flow loss with the latent term, un-normalised: Σ (v̂ − u)² + 0.1 Σ (ẑ − z)².
fn flow_loss(
    m: &VlaModel<Cpu64>,
    x: &Inputs,
    t: &Tensors<Cpu64>,
    u: &Tensor<Cpu64, 3>,
    z: &Tensor<Cpu64, 2>,
) -> Tensor<Cpu64, 1> {
    let ctx = m.backbone(t.ids.clone(), t.query_mask.clone(), t.q.clone(), x.lengths.clone());
    let latent = (ctx.z_hat.clone() - z.clone()).powi_scalar(2).sum() * 0.1;
    let v = m.velocity(&ctx, t.state.clone(), t.x_tau.clone(), t.tau_emb.clone());
    (v - u.clone()).powi_scalar(2).sum() + latent
}

#[test]
fn the_flow_loss_gradient_through_joint_attention_matches_finite_differences() {
    let device = Default::default();
    let m = randomised(VlaModel::<Cpu64>::new(&dims(ActionHead::Flow), 1, &device), 6);
    let x = inputs();
    let t = tensors::<Cpu64>(&x, 7, &device);
    let mut rng = Rng::new(8);
    let u = float_tensor::<Cpu64, 3>((0..2 * STEPS * 3).map(|_| rng.normal() as f32).collect(), [2, STEPS, 3], &device);
    let z = float_tensor::<Cpu64, 2>((0..10).map(|_| rng.normal() as f32).collect(), [2, 5], &device);
    let loss = flow_loss(&m, &x, &t, &u, &z);
    let grads = gradients_in_order::<Cpu64, _>(&m, &GradientsParams::from_grads(loss.backward(), &m));
    let table = ParamTable::of(&m);
    let eps = 1e-6;
    let wanted = [
        "model.layers.0.self_attn.k_proj.weight",
        "model.layers.1.self_attn.v_proj.weight",
        "model.embed_tokens.weight",
        "latent_query",
        "action_expert.layers.0.self_attn.q_proj.weight",
        "action_expert.layers.1.mlp.down_proj.weight",
        "action_expert.state_in.fc1.weight",
        "action_expert.latent_in.weight",
        "flow_head.positions",
        "flow_head.ada_ln.weight",
        "flow_head.out.weight",
    ];
    for name in wanted {
        let p = table.index_of(name).unwrap_or_else(|| panic!("no parameter {name}"));
        let analytic: Vec<f64> = grads[p].clone().into_data().convert::<f64>().to_vec::<f64>().unwrap();
        assert!(analytic.iter().any(|g| g.abs() > 1e-8), "{name} gets no gradient");
        let n = table.specs[p].numel();
        for element in [0, n / 2, n - 1] {
            let plus = scalar(flow_loss(
                &m.clone().map(&mut Perturb { target: p, element, delta: eps, seen: 0 }),
                &x,
                &t,
                &u,
                &z,
            ));
            let minus = scalar(flow_loss(
                &m.clone().map(&mut Perturb { target: p, element, delta: -eps, seen: 0 }),
                &x,
                &t,
                &u,
                &z,
            ));
            let fd = (plus - minus) / (2.0 * eps);
            let an = analytic[element];
            assert!(
                (fd - an).abs() <= 1e-4 * fd.abs().max(an.abs()) + 1e-7,
                "{name}[{element}]: fd {fd} vs autodiff {an}"
            );
        }
    }
}

#[test]
fn the_selection_head_scores_every_anchor_and_its_gradient_reaches_the_backbone() {
    let device = Default::default();
    let d = dims(ActionHead::Selection);
    let m = randomised(VlaModel::<Cpu64>::new(&d, 1, &device), 9);
    let x = inputs();
    let t = tensors::<Cpu64>(&x, 10, &device);
    let anchors: Vec<f32> = (0..4 * STEPS * 3).map(|i| (i % 7) as f32 * 0.5).collect();
    let enc = crate::model::action_expert::anchor_encoding(&anchors, 4, 2, 1.0);
    assert_eq!(enc.len(), 4 * d.selection.unwrap().encoding_dim);
    let encoding = float_tensor::<Cpu64, 2>(enc, [4, d.selection.unwrap().encoding_dim], &device);
    let ctx = m.backbone(t.ids.clone(), t.query_mask.clone(), t.q.clone(), x.lengths.clone());
    let logits = m.anchor_logits(&ctx, t.state.clone(), encoding);
    assert_eq!(logits.dims(), [2, 4]);
    let target =
        log_softmax(float_tensor::<Cpu64, 2>(vec![0.0, 1.0, 2.0, 3.0, 3.0, 2.0, 1.0, 0.0], [2, 4], &device), 1);
    let loss = selection_kl(log_softmax(logits, 1), target, SelectionKl::PredGt);
    let grads = gradients_in_order::<Cpu64, _>(&m, &GradientsParams::from_grads(loss.backward(), &m));
    let table = ParamTable::of(&m);
    for name in ["model.layers.1.self_attn.k_proj.weight", "selection_head.queries", "selection_head.score.fc2.weight"]
    {
        let g = tensor_to_vec(grads[table.index_of(name).unwrap()].clone());
        assert!(g.iter().any(|x| x.abs() > 1e-8), "{name} gets no gradient");
    }
}

#[test]
fn kl_of_a_distribution_with_itself_is_zero_and_a_hand_case_matches() {
    let device = Default::default();
    let lp = |v: Vec<f32>| float_tensor::<Cpu, 2>(v.iter().map(|x| x.ln()).collect(), [1, 2], &device);
    let value = |t: Tensor<Cpu, 1>| tensor_to_vec(t)[0] as f64;
    assert!(value(selection_kl(lp(vec![0.3, 0.7]), lp(vec![0.3, 0.7]), SelectionKl::PredGt)).abs() < 1e-7);
    // KL([.5 .5] ‖ [.9 .1]) = .5 ln(.5/.9) + .5 ln(.5/.1); the reverse = .9 ln(1.8) + .1 ln(.2).
    let forward = 0.5 * (0.5f64 / 0.9).ln() + 0.5 * 5f64.ln();
    let reverse = 0.9 * 1.8f64.ln() + 0.1 * 0.2f64.ln();
    let got = value(selection_kl(lp(vec![0.5, 0.5]), lp(vec![0.9, 0.1]), SelectionKl::PredGt));
    assert!((got - forward).abs() < 1e-6, "{got} vs {forward}");
    let sym = value(selection_kl(lp(vec![0.5, 0.5]), lp(vec![0.9, 0.1]), SelectionKl::Symmetric));
    assert!((sym - 0.5 * (forward + reverse)).abs() < 1e-6, "{sym}");
}

#[test]
fn parameter_names_keep_the_backbone_and_name_the_expert() {
    let m = VlaModel::<Cpu>::new(&dims(ActionHead::Flow), 1, &Default::default());
    let names: Vec<String> = ParamTable::of(&m).specs.iter().map(|s| s.name.clone()).collect();
    for want in [
        "model.embed_tokens.weight",
        "model.layers.1.mlp.gate_proj.weight",
        "latent_query",
        "latent_head.fc2.bias",
        "action_expert.layers.0.self_attn.q_proj.weight",
        "action_expert.layers.1.post_attention_layernorm.weight",
        "action_expert.norm.weight",
        "flow_head.out.weight",
    ] {
        assert!(names.iter().any(|n| n == want), "missing {want} in {names:?}");
    }
    assert!(!names.iter().any(|n| n.starts_with("lm_head")), "the LM head is not part of this stage");
    // The expert keeps the backbone's heads and head_dim at its own width.
    let q = ParamTable::of(&m)
        .specs
        .iter()
        .find(|s| s.name == "action_expert.layers.0.self_attn.q_proj.weight")
        .unwrap()
        .clone();
    assert_eq!(q.disk_shape(), vec![8, 6]);
}

#[test]
fn the_parameter_count_without_building_is_the_built_models_for_both_heads() {
    for head in [ActionHead::Flow, ActionHead::Selection] {
        let d = dims(head);
        let model = VlaModel::<Cpu>::new(&d, 1, &Default::default());
        assert_eq!(d.parameter_count(), ParamTable::of(&model).numel(), "{head:?}");
    }
}

/// `model::recompute`'s co-fine-tuning path: the backbone layers recomputed one at a time, the
/// expert's gradient entering them through their keys/values, give the one-graph gradients of
/// a flow loss bit for bit — backbone layers included (which only the keys/values reach: the
/// flow head reads no backbone hidden state but ẑ2's).
#[test]
fn checkpointed_backbone_gradients_are_the_one_graph_gradients() {
    let device = Default::default();
    // The first default-dtype tensor on the CPU device fixes that device's default float dtype
    // for the whole process (burn 0.21); the masks below are created without one, so this f64
    // test must not be the first (the f32 tests would then get f64 tensors): settle it as f32.
    let _ = Tensor::<Cpu, 1>::zeros([1], &device);
    let model = randomised(VlaModel::<Cpu64>::new(&dims(ActionHead::Flow), 3, &device), 17);
    let x = inputs();
    let t = tensors::<Cpu64>(&x, 5, &device);
    let loss_of = |ctx: &super::vla::BackboneContext<Cpu64>| {
        let v = model.velocity(ctx, t.state.clone(), t.x_tau.clone(), t.tau_emb.clone());
        v.powi_scalar(2).sum() + ctx.z_hat.clone().powi_scalar(2).sum() * 0.1
    };
    let whole = {
        let ctx = model.backbone(t.ids.clone(), t.query_mask.clone(), t.q.clone(), x.lengths.clone());
        let loss = loss_of(&ctx);
        gradients_in_order::<Cpu64, _>(&model, &GradientsParams::from_grads(loss.backward(), &model))
    };
    let (recomputed, ()) = super::recompute::checkpointed_vla_gradients(
        &model,
        t.ids.clone(),
        t.query_mask.clone(),
        t.q.clone(),
        x.lengths.clone(),
        |ctx| (loss_of(&ctx), ()),
    );
    let table = ParamTable::of(&model);
    assert_eq!(whole.len(), recomputed.len());
    let mut reached = 0;
    for ((spec, a), b) in table.specs.iter().zip(&whole).zip(&recomputed) {
        let f64s = |t: &Tensor<NdArray<f64>, 1>| t.clone().into_data().convert::<f64>().to_vec::<f64>().unwrap();
        let (a, b) = (f64s(a), f64s(b));
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b), "{}", spec.name);
        if spec.name.starts_with("model.layers.1.self_attn.v_proj") {
            assert!(a.iter().any(|&g| g != 0.0), "{}: no gradient reached the last backbone layer", spec.name);
            reached += 1;
        }
    }
    assert_eq!(reached, 1, "no parameter named model.layers.1.self_attn.v_proj*");
}
