//! Checks of the pre-training loss against independent references: a hand-computed weighted
//! cross-entropy, finite differences of the whole loss through the world model, and its value
//! at initialisation.

use burn::backend::{Autodiff, NdArray};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Int, Tensor, TensorData};

use super::loss::{BatchTensors, PretrainNorm, evaluate_batch, pretrain_loss, total};
use crate::metrics::{LossSums, loss_values};
use crate::model::kernels::token_cross_entropy;
use crate::model::params::{ParamTable, gradients_in_order, module_values, tensor_to_vec};
use crate::model::tests::{Perturb, batch, dims, layout, scalar64};
use crate::model::world_model::WorldModel;

type Cpu = NdArray<f32>;
type Cpu64 = Autodiff<NdArray<f64>>;
type Cpu64Inner = NdArray<f64>;

#[test]
fn weighted_cross_entropy_matches_a_hand_computed_case() {
    // Row logits [0, 0, ln 2] → softmax [1/4, 1/4, 1/2]: target 2 costs ln 2, target 0 costs ln 4.
    let device = Default::default();
    let ln2 = std::f32::consts::LN_2;
    let logits = Tensor::<Cpu, 3>::from_data(TensorData::new(vec![0.0, 0.0, ln2, 0.0, 0.0, ln2], [1, 2, 3]), &device);
    let targets = Tensor::<Cpu, 2, Int>::from_data(TensorData::new(vec![2i64, 0], [1, 2]), &device);
    let ce = tensor_to_vec(token_cross_entropy(logits, targets));
    assert!((ce[0] - ln2).abs() < 1e-6 && (ce[1] - 2.0 * ln2).abs() < 1e-6, "{ce:?}");
    // Weights 1 (action) and 0.5 (vision): Σ w·ce / Σ w = (ln2 + 0.5·2ln2) / 1.5.
    let sums = LossSums::new()
        .mean("ce", (1.0 * ce[0] + 0.5 * ce[1]) as f64, 1.5)
        .mean("ce_language", 0.0, 0.0)
        .mean("ce_action", ce[0] as f64, 1.0)
        .mean("ce_vision", ce[1] as f64, 1.0)
        .mean("latent_mse", 2.0, 4.0);
    let t = loss_values(total(&sums, 0.1), &sums.logged());
    let ln2 = std::f64::consts::LN_2;
    assert!((t["ce"] - 2.0 * ln2 / 1.5).abs() < 1e-6);
    assert!((t["ce_vision"] - 2.0 * ln2).abs() < 1e-6 && (t["ce_action"] - ln2).abs() < 1e-6);
    assert!((t["loss"] - (t["ce"] + 0.1 * 0.5)).abs() < 1e-12);
}

#[test]
fn whole_loss_gradient_matches_finite_differences() {
    let device = Default::default();
    let model = WorldModel::<Cpu64>::new(&dims(0.5), 11, &device);
    let host = batch();
    let tensors = BatchTensors::<Cpu64>::new(&host, &device);
    let norm = PretrainNorm::of(&[&host]);
    let loss_of = |m: &WorldModel<Cpu64>| scalar64(pretrain_loss(m, &host, &tensors, &norm, 0.1).loss);
    let loss = pretrain_loss(&model, &host, &tensors, &norm, 0.1).loss;
    let grads = gradients_in_order::<Cpu64, _>(&model, &GradientsParams::from_grads(loss.backward(), &model));
    // Per-layer checkpointing gives these very gradients (so they pass the same check).
    let (recomputed, _) = crate::model::recompute::checkpointed_gradients(
        &model,
        tensors.input_ids.clone(),
        tensors.query_mask.clone(),
        |hidden| (super::loss::pretrain_loss_of_hidden(&model, hidden, &host, &tensors, &norm, 0.1).loss, ()),
    );
    for (r, g) in recomputed.into_iter().zip(&grads) {
        let bits = |t: Tensor<Cpu64Inner, 1>| {
            t.into_data().to_vec::<f64>().unwrap().iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(bits(r), bits(g.clone()), "checkpointed gradient differs");
    }
    let table = ParamTable::of(&model);
    let eps = 1e-5;
    let mut checked = 0;
    for (p, spec) in table.specs.iter().enumerate() {
        let analytic: Vec<f64> = grads[p].clone().into_data().convert::<f64>().to_vec::<f64>().unwrap();
        let n = spec.numel();
        for element in [0, n / 3, n / 2, (2 * n) / 3, n - 1] {
            let plus = loss_of(&model.clone().map(&mut Perturb { target: p, element, delta: eps, seen: 0 }));
            let minus = loss_of(&model.clone().map(&mut Perturb { target: p, element, delta: -eps, seen: 0 }));
            let fd = (plus - minus) / (2.0 * eps);
            let an = analytic[element];
            let tol = 1e-3 * fd.abs().max(an.abs()) + 1e-8;
            assert!((fd - an).abs() <= tol, "{}[{element}]: finite difference {fd} vs autodiff {an}", spec.name);
            checked += 1;
        }
    }
    assert!(checked >= 100);
    // The latent query and the latent head really receive gradient through the Q position.
    let q = table.index_of("latent_query").unwrap();
    let gq: Vec<f64> = grads[q].clone().into_data().convert::<f64>().to_vec::<f64>().unwrap();
    assert!(gq.iter().any(|g| g.abs() > 1e-6));
}

#[test]
fn same_seed_same_weights_and_loss_is_finite() {
    let device = Default::default();
    let a = WorldModel::<Cpu>::new(&dims(0.02), 5, &device);
    let b = WorldModel::<Cpu>::new(&dims(0.02), 5, &device);
    let c = WorldModel::<Cpu>::new(&dims(0.02), 6, &device);
    let va = module_values(&a);
    assert_eq!(va, module_values(&b));
    assert_ne!(va, module_values(&c));
    let host = batch();
    let t = evaluate_batch(&a, &host, 0.1, &device);
    // Near-uniform logits at init: CE ≈ ln(vocab).
    assert!((t["ce"] - (layout().vocab_size() as f64).ln()).abs() < 0.1, "{t:?}");
}

/// Per-layer activation checkpointing (`model::recompute`) gives the one-graph gradients of the
/// whole loss bit for bit, for every parameter (embedding and latent query, every layer, the
/// final norm and both heads), and the same logged terms.
#[test]
fn layer_checkpointing_gives_the_one_graph_gradients_bit_for_bit() {
    use crate::model::recompute::checkpointed_gradients;
    use crate::stages::pretrain::loss::pretrain_loss_of_hidden;
    type Cpu32 = Autodiff<NdArray<f32>>;
    let device = Default::default();
    let mut dims = dims(0.5);
    dims.model.num_hidden_layers = 3;
    let model = WorldModel::<Cpu32>::new(&dims, 5, &device);
    let host = batch();
    let tensors = BatchTensors::<Cpu32>::new(&host, &device);
    let norm = PretrainNorm::of(&[&host]);
    let whole = pretrain_loss(&model, &host, &tensors, &norm, 0.1);
    let whole_sums = whole.sums();
    let expected = gradients_in_order::<Cpu32, _>(&model, &GradientsParams::from_grads(whole.loss.backward(), &model));
    let (got, sums) = checkpointed_gradients(&model, tensors.input_ids.clone(), tensors.query_mask.clone(), |hidden| {
        let out = pretrain_loss_of_hidden(&model, hidden, &host, &tensors, &norm, 0.1);
        let sums = out.sums();
        (out.loss, sums)
    });
    assert_eq!(sums.logged(), whole_sums.logged());
    let table = ParamTable::of(&model);
    assert_eq!(got.len(), table.len());
    for ((g, e), spec) in got.into_iter().zip(expected).zip(&table.specs) {
        let (g, e) = (tensor_to_vec(g), tensor_to_vec(e));
        assert!(e.iter().any(|&x| x != 0.0), "{}: the reference gradient is all zeros", spec.name);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&g), bits(&e), "{}", spec.name);
    }
}

/// `loss.ce_normalisation = "per_chunk"`: the CE part of the loss is Σ over (chunk, modality) of
/// λ_m × the mean CE of that group (here: chunk 0's language, vision and action targets and
/// chunk 1's language target, after its [eoa]), computed by hand from the per-token CE; split
/// into micro-batches under the global normaliser, the parts add up to the whole.
#[test]
fn per_chunk_cross_entropy_is_the_sum_of_the_groups_means() {
    use super::loss::target_groups;
    use crate::data::batch::PretrainBatch;
    let device = Default::default();
    let model = WorldModel::<Cpu64>::new(&dims(0.5), 3, &device);
    let host = batch();
    let tensors = BatchTensors::<Cpu64>::new(&host, &device);
    let hidden = model.hidden_states(tensors.input_ids.clone(), tensors.query_mask.clone());
    let ce = token_cross_entropy(model.logits(hidden), tensors.targets.clone());
    let ce: Vec<f64> = ce.into_data().convert::<f64>().to_vec::<f64>().unwrap();
    // Row layout (targets at i are ids[i + 1]): L→[boi]… chunk 0 up to its [eoa] (i = 8), then
    // the language token after it (i = 9) is chunk 1.
    let groups = target_groups(&host, 2);
    assert_eq!(groups[0], Some((0, 1.0)), "[bos] → L: chunk 0 language");
    assert_eq!(groups[2], Some((1, 0.5)), "[boi] → V: chunk 0 vision, weight λ1");
    assert_eq!(groups[8], Some((2, 1.0)), "A → [eoa]: chunk 0 action");
    assert_eq!(groups[9], Some((3, 1.0)), "[eoa] → L: chunk 1 language");
    let (mut sum, mut count) = (vec![0f64; 6], vec![0f64; 6]);
    for (i, g) in groups.iter().enumerate() {
        if let Some((g, w)) = g {
            sum[*g] += *w as f64 * ce[i];
            count[*g] += 1.0;
        }
    }
    let expected: f64 = (0..6).filter(|&g| count[g] > 0.0).map(|g| sum[g] / count[g]).sum();
    let norm = PretrainNorm::per_chunk(&[&host], 2);
    let out = pretrain_loss(&model, &host, &tensors, &norm, 0.0);
    // The per-target weights λ_m / count are f32, as the token weights: ~1e-7 relative.
    let close = |a: f64| (a - expected).abs() < 1e-6 * expected;
    let got = scalar64(out.loss.clone());
    assert!(close(got), "per-chunk CE {got} vs by hand {expected}");
    assert!(close(out.sums().mean_of("ce")));
    // It differs from the token-weighted mean (whose weights favour the more numerous targets).
    let tokens = scalar64(pretrain_loss(&model, &host, &tensors, &PretrainNorm::of(&[&host]), 0.0).loss);
    assert!((tokens - expected).abs() > 1e-3, "{tokens} vs {expected}");

    // One row per micro-batch, the normaliser of both: the losses and the logged CE add up.
    let row = |r: usize| {
        let s = host.seq_len;
        PretrainBatch::from_parts(
            1,
            s,
            host.latent_dim,
            host.input_ids[r * s..(r + 1) * s].to_vec(),
            vec![host.q_positions[r]],
            host.z2[r * host.latent_dim..(r + 1) * host.latent_dim].to_vec(),
            &layout(),
            0.5,
        )
    };
    let (a, b) = (row(0), row(1));
    assert_eq!(PretrainNorm::per_chunk(&[&a, &b], 2), norm);
    let part = |h: &PretrainBatch| {
        let t = BatchTensors::<Cpu64>::new(h, &device);
        let out = pretrain_loss(&model, h, &t, &norm, 0.0);
        (scalar64(out.loss.clone()), out.sums())
    };
    let ((la, sa), (lb, sb)) = (part(&a), part(&b));
    assert!(close(la + lb), "{la} + {lb} vs {expected}");
    let mut both = sa;
    both.add(&sb);
    assert!(close(both.mean_of("ce")));
}

/// The ablation variants: without Q (λ2 = 0) no latent head runs — its parameters get no
/// gradient and the logged latent MSE is 0 — and the loss is the CE alone; with λ1 = 0 the vision
/// tokens are no targets, so `ce_vision` is 0 and the CE is the language and action mean.
#[test]
fn the_ablation_variants_switch_their_terms_off() {
    use crate::config::PretrainConfig;
    use crate::data::batch::PretrainBatch;
    use crate::data::sequence::drop_parts;
    let device = Default::default();
    let model = WorldModel::<Cpu64>::new(&dims(0.5), 5, &device);
    let full = batch();
    let s = full.seq_len;
    let rows = |parts: PretrainConfig, lambda_vision: f64| {
        let mut ids = Vec::new();
        let mut qs = Vec::new();
        for r in 0..full.batch {
            let row: Vec<u32> = full.input_ids[r * s..(r + 1) * s].iter().map(|&x| x as u32).collect();
            let (kept, q) = drop_parts(&row, full.q_positions[r] as usize, &parts);
            ids.extend(kept.iter().map(|&x| x as i32));
            qs.push(q.unwrap_or(0) as i32);
        }
        PretrainBatch::from_parts(full.batch, s, full.latent_dim, ids, qs, full.z2.clone(), &layout(), lambda_vision)
    };

    let no_q = rows(PretrainConfig { query_token: false, future_vision: true }, 0.5);
    assert!(!no_q.input_ids.contains(&(crate::tokenize::vocab::QUERY as i32)));
    let tensors = BatchTensors::<Cpu64>::new(&no_q, &device);
    let out = pretrain_loss(&model, &no_q, &tensors, &PretrainNorm::of(&[&no_q]), 0.0);
    let sums = out.sums();
    assert_eq!(sums.mean_of("latent_mse"), 0.0);
    assert!(sums.mean_of("ce_vision") > 0.0);
    let loss = scalar64(out.loss.clone());
    // The logged sums come to the host as f32.
    assert!((loss - sums.mean_of("ce")).abs() < 1e-6 * loss, "loss {loss} vs ce {}", sums.mean_of("ce"));
    let grads = GradientsParams::from_grads(out.loss.backward(), &model);
    let fc1 = grads.get::<Cpu64Inner, 2>(model.latent_head.fc1.weight.id);
    assert!(fc1.is_none(), "the latent head took part in the loss without Q");

    let no_vision = rows(PretrainConfig { query_token: true, future_vision: false }, 0.0);
    let tensors = BatchTensors::<Cpu64>::new(&no_vision, &device);
    let out = pretrain_loss(&model, &no_vision, &tensors, &PretrainNorm::of(&[&no_vision]), 0.1);
    let sums = out.sums();
    assert_eq!(sums.mean_of("ce_vision"), 0.0);
    assert!(sums.mean_of("latent_mse") > 0.0);
    // Language and action targets weigh 1: the CE is their count-weighted mean.
    let count = |m: crate::tokenize::vocab::Modality| {
        no_vision.target_modality.iter().filter(|&&x| x == m as u8).count() as f64
    };
    let (nl, na) = (count(crate::tokenize::vocab::Modality::Language), count(crate::tokenize::vocab::Modality::Action));
    let mixed = (sums.mean_of("ce_language") * nl + sums.mean_of("ce_action") * na) / (nl + na);
    assert!((sums.mean_of("ce") - mixed).abs() < 1e-6 * mixed, "{} vs {mixed}", sums.mean_of("ce"));
}
