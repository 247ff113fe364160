//! `hyworld bench memory`: what the gradient exchange and the optimizer hold per rank, measured
//! as resident memory (Linux `/proc/self/status`), for each `cluster.zero_stage` and two model
//! sizes, with one process per rank over TCP (as a job's workers run).
//!
//! Each rank builds the world model of the config (at `--layers` backbone layers), keeps its
//! parameter tensors, makes a gradient of every parameter, then measures
//! - `exchange_peak_mib`: the peak resident memory during `exchange_gradients` above what the
//!   rank held before it (the gradients included), with the kernel's peak counter reset first
//!   (`clear_refs` 5). The summed result replaces the gradients as they are consumed, so for
//!   stages 0 and 2 this stays a bucket and a parameter or two, whatever the model's size.
//!   Stage 1's flat f32 vector also replaces the gradients here, where they live in host
//!   memory; on a GPU it is a whole extra host copy;
//! - `optimizer_mib`: resident memory after one AdamW update (moments, and masters where kept)
//!   above the parameters alone — the replicated optimizer's, or the rank's slice of it.
//!
//! The children run with glibc's mmap threshold pinned (`MALLOC_MMAP_THRESHOLD_`), so a freed
//! tensor's pages go back to the kernel and resident memory tracks live bytes. The result is one
//! JSON line, with the sharded optimizer's size as a fraction of the replicated one's.

use std::time::Duration;

use anyhow::{Context, Result, bail};
use burn::tensor::Tensor;
use clap::Args;
use serde_json::{Value, json};
use trainer::collective::Collective;
use trainer::collective::ddp::{FlatLayout, Reduced, all_gather_parameters, exchange_gradients};
use trainer::collective::tcp::{TcpCollective, TcpGroupConfig};
use trainer::model::params::{ParamTable, values_in_order};
use trainer::model::world_model::{WorldModel, WorldModelDims};
use trainer::optim::{AdamW, ShardedAdamW, learning_rate};

use crate::ConfigArgs;
use crate::bench::{free_ports, run_rank_processes};

type Cpu = burn::backend::Autodiff<burn::backend::NdArray<f32>>;
type Inner = burn::backend::NdArray<f32>;

#[derive(Args, Debug)]
pub struct MemoryArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Backbone layer counts: one model size each (the config's other dimensions kept).
    #[arg(long, value_delimiter = ',', default_value = "1,5")]
    pub layers: Vec<usize>,
    /// Ranks (one process each, over TCP).
    #[arg(long, default_value_t = 4)]
    pub ranks: usize,
    /// ZeRO stages to measure.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    pub stages: Vec<u8>,
}

#[derive(Args, Debug)]
pub struct MemoryRankArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    #[arg(long)]
    pub rank: usize,
    #[arg(long, value_delimiter = ',')]
    pub peers: Vec<String>,
}

/// Resident and peak-resident bytes of this process.
fn resident() -> Result<(f64, f64)> {
    let status = std::fs::read_to_string("/proc/self/status").context("reading /proc/self/status")?;
    let field = |name: &str| -> Result<f64> {
        let line =
            status.lines().find(|l| l.starts_with(name)).with_context(|| format!("no {name} in /proc/self/status"))?;
        let kib: f64 = line.split_whitespace().nth(1).unwrap_or("").parse().with_context(|| format!("{line:?}"))?;
        Ok(kib * 1024.0)
    };
    Ok((field("VmRSS:")?, field("VmHWM:")?))
}

/// Reset the kernel's peak-resident counter to the current resident size.
fn reset_peak() -> Result<()> {
    std::fs::write("/proc/self/clear_refs", "5").context("writing /proc/self/clear_refs (Linux ≥ 4.0)")
}

const MIB: f64 = (1u64 << 20) as f64;

fn mib(bytes: f64) -> f64 {
    (bytes / MIB * 10.0).round() / 10.0
}

/// One rank: build, exchange, update; print its figures as one JSON line.
pub fn memory_rank(args: &MemoryRankArgs) -> Result<()> {
    let cfg = crate::commands::load_config(&args.config)?;
    let (rank, world, stage) = (args.rank, args.peers.len(), cfg.cluster.zero_stage);
    let device = Default::default();
    let dims = WorldModelDims {
        model: cfg.model.clone(),
        vocab_size: cfg.tokens.layout().vocab_size() as usize,
        latent_dim: cfg.data.latent_dim(),
    };
    let baseline = resident()?.0;
    let (table, params) = {
        let model = WorldModel::<Cpu>::new(&dims, cfg.job.seed, &device);
        // `* 1.0` gives tensors of their own, so dropping the model frees its copies.
        let params: Vec<Tensor<Inner, 1>> = values_in_order::<Cpu, _>(&model).into_iter().map(|p| p * 1.0).collect();
        (ParamTable::of(&model), params)
    };
    let with_params = resident()?.0;
    let sizes: Vec<usize> = table.specs.iter().map(|s| s.numel()).collect();
    let layout = FlatLayout::new(&sizes, cfg.cluster.bucket_elems(), world);
    let group = TcpGroupConfig {
        rank,
        peers: args.peers.clone(),
        token: "bench-memory".into(),
        generation: 0,
        group_id: Vec::new(),
        timeout: Duration::from_secs(300),
        cancel: None,
    };
    let mut collective = TcpCollective::connect(&group)?;
    // A gradient per parameter, different on every rank.
    let grads: Vec<Tensor<Inner, 1>> = params.iter().map(|p| p.clone() * (1e-3 * (rank + 1) as f64)).collect();
    let with_grads = resident()?.0;
    collective.barrier()?;
    reset_peak()?;
    let before_exchange = resident()?.0;
    let reduced = exchange_gradients(&mut collective, &layout, stage, grads, &device)?;
    let exchange_peak = resident()?.1 - before_exchange;
    let after_exchange = resident()?.0;
    let norm = reduced.squared_norm().unwrap_or(0.0).sqrt();
    let lr = learning_rate(&cfg.optim, 1, cfg.train.steps);
    // The optimizer lives on past the reading below: it is what is measured.
    let (mut replicated, mut sharded) = (None, None);
    let new_params = match reduced.values {
        Reduced::Full(grads) => {
            replicated.insert(AdamW::<Inner>::new(&cfg.optim, &table, &device)).update(params, grads, 1.0, lr)
        }
        Reduced::Shard(shard) => {
            let optim = sharded.insert(ShardedAdamW::<Inner>::new(&cfg.optim, &table, &layout, rank, &device));
            let mine = optim.update(&params, &shard, 1.0, lr, &device);
            drop((shard, params));
            all_gather_parameters(&mut collective, &layout, mine, &device)?
        }
    };
    let state_elems = match &sharded {
        Some(optim) => optim.pieces().iter().map(|p| p.within.len()).sum(),
        None => table.numel(),
    };
    let after_update = resident()?.0;
    collective.barrier()?;
    drop((replicated, sharded, new_params));
    let parameters = 4.0 * table.numel() as f64;
    println!(
        "{}",
        json!({
            "rank": rank,
            "world": world,
            "zero_stage": stage,
            "layers": cfg.model.num_hidden_layers,
            "parameters": table.numel(),
            "largest_parameter_mib": mib(4.0 * sizes.iter().copied().max().unwrap_or(0) as f64),
            "bucket_mib": mib(4.0 * cfg.cluster.bucket_elems() as f64),
            "params_mib": mib(with_params - baseline),
            "grads_mib": mib(with_grads - with_params),
            "exchange_peak_mib": mib(exchange_peak),
            "exchanged_result_mib": mib(after_exchange - before_exchange + 4.0 * table.numel() as f64),
            "optimizer_mib": mib(after_update - with_params),
            "optimizer_state_elems": state_elems,
            "optimizer_state_mib": mib(8.0 * state_elems as f64),
            "model_f32_mib": mib(parameters),
            "grad_norm": norm,
        })
    );
    Ok(())
}

/// Every (size, stage) in turn: `ranks` rank processes; each rank's figures.
pub fn memory(args: &MemoryArgs) -> Result<()> {
    if args.ranks < 2 || args.layers.is_empty() || args.stages.iter().any(|&s| s > 2) {
        bail!("--ranks must be at least 2, --layers non-empty and --stages each 0, 1 or 2");
    }
    let mut runs = Vec::new();
    for &layers in &args.layers {
        for &stage in &args.stages {
            let peers = free_ports(args.ranks)?.join(",");
            let mut common: Vec<String> = Vec::new();
            if let Some(path) = &args.config.config {
                common.extend(["--config".into(), path.display().to_string()]);
            }
            for o in &args.config.overrides {
                common.extend(["--set".into(), o.clone()]);
            }
            common.extend(["--set".into(), format!("model.num_hidden_layers={layers}")]);
            common.extend(["--set".into(), format!("cluster.zero_stage={stage}")]);
            tracing::info!(layers, stage, ranks = args.ranks, "bench memory: starting the ranks");
            let outputs = run_rank_processes(args.ranks, &[("MALLOC_MMAP_THRESHOLD_", "131072")], |rank| {
                let mut a: Vec<String> =
                    ["bench", "memory-rank", "--rank", &rank.to_string(), "--peers", &peers].map(String::from).into();
                a.extend(common.iter().cloned());
                a
            })
            .with_context(|| format!("layers {layers}, stage {stage}"))?;
            let mut ranks = Vec::new();
            for (rank, text) in outputs.iter().enumerate() {
                let line = text.lines().rev().find(|l| l.starts_with('{')).unwrap_or("");
                ranks.push(
                    serde_json::from_str::<Value>(line).with_context(|| format!("rank {rank} printed {text:?}"))?,
                );
            }
            runs.push(ranks);
        }
    }
    println!("{}", summary(&runs)?);
    Ok(())
}

/// Per (size, stage): the largest rank's figures, and the optimizer beside the replicated one.
fn summary(runs: &[Vec<Value>]) -> Result<Value> {
    let max = |ranks: &[Value], key: &str| ranks.iter().filter_map(|r| r[key].as_f64()).fold(0.0, f64::max);
    let mut rows = Vec::new();
    for ranks in runs {
        let first = &ranks[0];
        let (layers, stage) = (first["layers"].clone(), first["zero_stage"].as_u64().unwrap_or(0));
        let replicated = runs
            .iter()
            .find(|r| r[0]["layers"] == layers && r[0]["zero_stage"] == json!(0))
            .map(|r| max(r, "optimizer_mib"));
        let norms: Vec<f64> = ranks.iter().filter_map(|r| r["grad_norm"].as_f64()).collect();
        if norms.windows(2).any(|w| w[0] != w[1]) {
            bail!("layers {layers}, stage {stage}: the ranks disagree on the gradient norm: {norms:?}");
        }
        let optimizer = max(ranks, "optimizer_mib");
        rows.push(json!({
            "layers": layers,
            "parameters": first["parameters"],
            "zero_stage": stage,
            "model_f32_mib": first["model_f32_mib"],
            "largest_parameter_mib": first["largest_parameter_mib"],
            "bucket_mib": first["bucket_mib"],
            "exchange_peak_mib_max_rank": max(ranks, "exchange_peak_mib"),
            "optimizer_mib_max_rank": optimizer,
            "optimizer_vs_replicated": replicated.filter(|&r| r > 0.0).map(|r| (optimizer / r * 1000.0).round() / 1000.0),
            "grad_norm": norms.first(),
            "ranks": ranks,
        }));
    }
    // Every stage sums the same gradient: one norm per model size.
    for ranks in runs {
        let same_size = runs.iter().filter(|r| r[0]["layers"] == ranks[0]["layers"]);
        if let Some(other) = same_size.clone().find(|r| r[0]["grad_norm"] != ranks[0]["grad_norm"]) {
            bail!(
                "layers {}: stage {} and stage {} disagree on the gradient norm ({} vs {})",
                ranks[0]["layers"],
                ranks[0]["zero_stage"],
                other[0]["zero_stage"],
                ranks[0]["grad_norm"],
                other[0]["grad_norm"]
            );
        }
    }
    Ok(json!({ "bench": "memory", "ranks": runs.first().map_or(0, |r| r.len()), "runs": rows }))
}
