//! `hyworld bench allreduce`: the ring all-reduce measured the way nccl-tests and
//! `shared/bench/torch_allreduce_ref.py` measure it (median over iterations of a SUM of a
//! `--mib` f32 buffer filled with rank+1; busbw = algbw · 2(n−1)/n), next to raw loopback TCP
//! throughput and, with `--reference`, torch.distributed's Gloo in the same command.
//!
//! Its two halves are measured on the same buffer, as a sharded optimizer calls them
//! (`reduce_scatter` and `all_gather` in the JSON): a reduce-scatter into a separate owned-part
//! buffer (`reduce_scatter_sum_into`) and an all-gather from one (`all_gather_from`), over
//! `Parts::even` (on nccl: the device-address path, padded when n does not divide the buffer).
//! algbw counts the whole buffer and busbw = algbw · (n−1)/n for each half, as nccl-tests count
//! them; each is checked exactly (the owned part sums to n(n+1)/2; part k gathers as k+1).

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use serde_json::{Value, json};
use trainer::collective::local::LocalCollective;
use trainer::collective::nccl::NcclCollective;
use trainer::collective::tcp::{TcpCollective, TcpGroupConfig};
use trainer::collective::{Collective, Parts};

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum BenchBackend {
    /// One process per rank on 127.0.0.1.
    Tcp,
    /// Threads in this process.
    Local,
    /// One process per GPU of this host (rank r on GPU r), an NCCL communicator, buffers on the
    /// device (a `--features cuda` build and libnccl on the loader path).
    Nccl,
}

#[derive(Args, Debug)]
pub struct AllreduceArgs {
    #[arg(long, value_enum, default_value = "tcp")]
    pub backend: BenchBackend,
    #[arg(long, default_value_t = 4)]
    pub ranks: usize,
    /// Buffer size in MiB.
    #[arg(long, default_value_t = 64)]
    pub mib: usize,
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    /// torch_allreduce_ref.py to run in the same command (`--backend gloo`, or `nccl` for the
    /// nccl backend).
    #[arg(long)]
    pub reference: Option<String>,
    /// Python interpreter for --reference.
    #[arg(long, default_value = "python3")]
    pub python: String,
}

#[derive(Args, Debug)]
pub struct RankArgs {
    #[arg(long)]
    pub rank: usize,
    #[arg(long, value_delimiter = ',')]
    pub peers: Vec<String>,
    /// The NCCL unique id (hex) of an nccl-backend rank; its world size is `--world`.
    #[arg(long)]
    pub nccl_id: Option<String>,
    #[arg(long, default_value_t = 0)]
    pub world: usize,
    #[arg(long)]
    pub mib: usize,
    #[arg(long)]
    pub iters: usize,
    #[arg(long)]
    pub warmup: usize,
}

/// Time `iters` all-reduces after `warmup`; returns (sorted seconds, all results correct).
fn measure(c: &mut dyn Collective, mib: usize, iters: usize, warmup: usize) -> Result<(Vec<f64>, bool)> {
    let n = mib * (1 << 20) / 4;
    let value = (c.rank() + 1) as f32;
    let want = (c.world_size() * (c.world_size() + 1) / 2) as f32;
    let mut data = vec![0.0f32; n];
    let mut times = Vec::with_capacity(iters);
    let mut correct = true;
    for i in 0..warmup + iters {
        data.iter_mut().for_each(|x| *x = value);
        c.barrier()?;
        let t = Instant::now();
        c.all_reduce_sum(&mut data)?;
        let dt = t.elapsed().as_secs_f64();
        if i >= warmup {
            times.push(dt);
            correct &= data.iter().all(|&x| x == want);
        }
    }
    times.sort_by(f64::total_cmp);
    Ok((times, correct))
}

/// Time `iters` reduce-scatters (into an owned-part buffer) and then `iters` all-gathers (from
/// one) after `warmup` each; returns (sorted seconds, all correct) for each half.
#[allow(clippy::type_complexity)]
fn measure_halves(
    c: &mut dyn Collective,
    mib: usize,
    iters: usize,
    warmup: usize,
) -> Result<((Vec<f64>, bool), (Vec<f64>, bool))> {
    let n = mib * (1 << 20) / 4;
    let (rank, world) = (c.rank(), c.world_size());
    let parts = Parts::even(n, world);
    let own = parts.part(rank);
    let value = (rank + 1) as f32;
    let want = (world * (world + 1) / 2) as f32;
    let mut data = vec![0.0f32; n];
    let mut shard = vec![0.0f32; own.len()];
    let mut rs = (Vec::with_capacity(iters), true);
    for i in 0..warmup + iters {
        data.iter_mut().for_each(|x| *x = value);
        c.barrier()?;
        let t = Instant::now();
        c.reduce_scatter_sum_into(&mut data, &parts, &mut shard)?;
        let dt = t.elapsed().as_secs_f64();
        if i >= warmup {
            rs.0.push(dt);
            rs.1 &= shard.iter().all(|&x| x == want);
        }
    }
    let mut ag = (Vec::with_capacity(iters), true);
    for i in 0..warmup + iters {
        shard.iter_mut().for_each(|x| *x = value);
        data.iter_mut().for_each(|x| *x = -1.0);
        c.barrier()?;
        let t = Instant::now();
        c.all_gather_from(&shard, &parts, &mut data)?;
        let dt = t.elapsed().as_secs_f64();
        if i >= warmup {
            ag.0.push(dt);
            ag.1 &= (0..world).all(|k| data[parts.part(k)].iter().all(|&x| x == (k + 1) as f32));
        }
    }
    rs.0.sort_by(f64::total_cmp);
    ag.0.sort_by(f64::total_cmp);
    Ok((rs, ag))
}

/// busbw / algbw of an all-reduce, 2(n−1)/n.
fn all_reduce_factor(ranks: usize) -> f64 {
    2.0 * (ranks as f64 - 1.0) / ranks as f64
}

/// busbw / algbw of a reduce-scatter or an all-gather, (n−1)/n.
fn half_factor(ranks: usize) -> f64 {
    (ranks as f64 - 1.0) / ranks as f64
}

fn figures(times: &[f64], ranks: usize, mib: usize, correct: bool) -> Value {
    figures_with(times, all_reduce_factor(ranks), mib, correct)
}

fn figures_with(times: &[f64], bus_factor: f64, mib: usize, correct: bool) -> Value {
    let median = times[times.len() / 2];
    let bytes = (mib * (1 << 20)) as f64;
    let algbw = bytes / median / 1e9;
    json!({
        "median_ms": (median * 1e5).round() / 100.0,
        "min_ms": (times[0] * 1e5).round() / 100.0,
        "algbw_gbps": (algbw * 1e3).round() / 1e3,
        "busbw_gbps": (algbw * bus_factor * 1e3).round() / 1e3,
        "correct": correct,
    })
}

/// The all-reduce's figures with the halves' beside them.
#[allow(clippy::type_complexity)]
fn with_halves(
    mut all_reduce: Value,
    halves: &((Vec<f64>, bool), (Vec<f64>, bool)),
    ranks: usize,
    mib: usize,
) -> Value {
    let ((rs, rs_ok), (ag, ag_ok)) = halves;
    all_reduce["reduce_scatter"] = figures_with(rs, half_factor(ranks), mib, *rs_ok);
    all_reduce["all_gather"] = figures_with(ag, half_factor(ranks), mib, *ag_ok);
    all_reduce
}

/// One rank of the tcp benchmark: prints its figures as JSON (rank 0's are the result).
pub fn allreduce_rank(args: &RankArgs) -> Result<()> {
    if let Some(hex_id) = &args.nccl_id {
        let id = hex::decode(hex_id).context("--nccl-id is not hex")?;
        let mut c = NcclCollective::join(args.rank, args.world, &id, args.rank)?;
        let (times, correct) = c.time_device_all_reduce(args.mib * (1 << 20) / 4, args.iters, args.warmup)?;
        let halves = c.time_device_halves(args.mib * (1 << 20) / 4, args.iters, args.warmup)?;
        let result = with_halves(figures(&times, args.world, args.mib, correct), &halves, args.world, args.mib);
        #[cfg(feature = "cuda")]
        let result = {
            let mut result = result;
            result["burn_gradients_correct"] = json!(burn_gradients_reduce(&mut c, args.rank, args.world)?);
            result
        };
        println!("{result}");
        return Ok(());
    }
    let cfg = TcpGroupConfig {
        rank: args.rank,
        peers: args.peers.clone(),
        token: "bench".into(),
        generation: 0,
        group_id: Vec::new(),
        timeout: Duration::from_secs(120),
        cancel: None,
    };
    let mut c = TcpCollective::connect(&cfg)?;
    let (times, correct) = measure(&mut c, args.mib, args.iters, args.warmup)?;
    let halves = measure_halves(&mut c, args.mib, args.iters, args.warmup)?;
    let ranks = args.peers.len();
    println!("{}", with_halves(figures(&times, ranks, args.mib, correct), &halves, ranks, args.mib));
    Ok(())
}

/// The training loop's device path (`collective::device`) on burn-cuda tensors: gradients of
/// three sizes, in bf16 and in f32, each filled with rank + 1, must come back as the sum of
/// 1..=world in every element and keep their dtype.
#[cfg(feature = "cuda")]
fn burn_gradients_reduce(c: &mut NcclCollective, rank: usize, world: usize) -> Result<bool> {
    use burn::backend::cuda::CudaDevice;
    use burn::tensor::Tensor;
    use trainer::collective::device::all_reduce_on_device;
    use trainer::cuda::{CudaBf16, CudaF32};
    use trainer::model::params::tensor_to_vec;

    fn check<B: burn::tensor::backend::Backend>(
        c: &mut NcclCollective,
        device: &B::Device,
        rank: usize,
        world: usize,
    ) -> Result<bool> {
        let sizes = [1usize, 1000, 70_001];
        let grads: Vec<Tensor<B, 1>> = sizes.iter().map(|&n| Tensor::full([n], (rank + 1) as f32, device)).collect();
        let dtype = grads[0].dtype();
        let Ok(reduced) = all_reduce_on_device(c, grads)? else {
            anyhow::bail!("the nccl collective took the host path")
        };
        let want = (world * (world + 1) / 2) as f32;
        Ok(reduced
            .into_iter()
            .zip(sizes)
            .all(|(g, n)| g.dtype() == dtype && g.dims() == [n] && tensor_to_vec(g).iter().all(|&x| x == want)))
    }
    let device = CudaDevice::new(rank);
    Ok(check::<CudaBf16>(c, &device, rank, world)? && check::<CudaF32>(c, &device, rank, world)?)
}

/// Single-stream loopback TCP throughput in GB/s (the ceiling for one ring link).
fn loopback_gbps(mib: usize) -> Result<f64> {
    let listener = TcpListener::bind("127.0.0.1:0")?;
    let addr = listener.local_addr()?;
    let total = (mib.max(64) * 4) << 20;
    let reader = std::thread::spawn(move || -> std::io::Result<usize> {
        let (mut s, _) = listener.accept()?;
        let mut buf = vec![0u8; 1 << 20];
        let mut got = 0;
        while got < total {
            let n = s.read(&mut buf)?;
            if n == 0 {
                break;
            }
            got += n;
        }
        s.write_all(&[1])?;
        Ok(got)
    });
    let mut s = TcpStream::connect(addr)?;
    s.set_nodelay(true)?;
    let chunk = vec![7u8; 1 << 20];
    let t = Instant::now();
    for _ in 0..total >> 20 {
        s.write_all(&chunk)?;
    }
    let mut ack = [0u8; 1];
    s.read_exact(&mut ack)?;
    let secs = t.elapsed().as_secs_f64();
    let got = reader.join().map_err(|_| anyhow::anyhow!("loopback reader panicked"))??;
    Ok(got as f64 / secs / 1e9)
}

pub(crate) fn free_ports(n: usize) -> Result<Vec<String>> {
    // Bind all at once so the ports are distinct, then release them for the ranks.
    let listeners: Vec<TcpListener> = (0..n).map(|_| TcpListener::bind("127.0.0.1:0")).collect::<Result<_, _>>()?;
    Ok(listeners.iter().map(|l| l.local_addr().map(|a| a.to_string())).collect::<Result<_, _>>()?)
}

fn run_tcp(args: &AllreduceArgs) -> Result<Value> {
    let peers = free_ports(args.ranks)?.join(",");
    run_ranks(args, &["--peers", &peers])
}

fn run_nccl(args: &AllreduceArgs) -> Result<Value> {
    // This process makes the id, so NCCL's bootstrap root lives here while the ranks join.
    let id = trainer::collective::nccl::unique_id()?;
    run_ranks(args, &["--nccl-id", &hex::encode(id), "--world", &args.ranks.to_string()])
}

/// One `bench allreduce-rank` process per rank with `extra` arguments; rank 0's figures.
fn run_ranks(args: &AllreduceArgs, extra: &[&str]) -> Result<Value> {
    let outputs = run_rank_processes(args.ranks, &[], |rank| {
        let mut a: Vec<String> = ["bench", "allreduce-rank", "--rank", &rank.to_string()].map(String::from).into();
        a.extend(extra.iter().map(|s| s.to_string()));
        a.extend(["--mib", &args.mib.to_string(), "--iters", &args.iters.to_string()].map(String::from));
        a.extend(["--warmup", &args.warmup.to_string()].map(String::from));
        a
    })?;
    let first = outputs.first().map(String::as_str).unwrap_or("");
    serde_json::from_str(first.trim()).with_context(|| format!("rank 0 printed {first:?}"))
}

/// One process of this binary per rank (arguments `args_of(rank)`, `env` added), all started
/// before any is waited for; each rank's stdout. A rank that fails fails the whole, by rank.
pub(crate) fn run_rank_processes(
    ranks: usize,
    env: &[(&str, &str)],
    args_of: impl Fn(usize) -> Vec<String>,
) -> Result<Vec<String>> {
    let exe = std::env::current_exe().context("locating the hyworld binary")?;
    let children: Vec<_> = (0..ranks)
        .map(|rank| {
            Command::new(&exe)
                .args(args_of(rank))
                .envs(env.iter().copied())
                .stdout(Stdio::piped())
                .spawn()
                .with_context(|| format!("starting rank {rank}"))
        })
        .collect::<Result<_>>()?;
    let mut outputs = Vec::new();
    for (rank, child) in children.into_iter().enumerate() {
        let out = child.wait_with_output()?;
        if !out.status.success() {
            bail!("rank {rank} failed ({})", out.status);
        }
        outputs.push(String::from_utf8_lossy(&out.stdout).to_string());
    }
    Ok(outputs)
}

fn run_local(args: &AllreduceArgs) -> Result<Value> {
    let group = LocalCollective::group(args.ranks, Duration::from_secs(120));
    let (mib, iters, warmup) = (args.mib, args.iters, args.warmup);
    let handles: Vec<_> = group
        .into_iter()
        .map(|mut c| {
            std::thread::spawn(move || -> Result<_> {
                let all_reduce = measure(&mut c, mib, iters, warmup)?;
                Ok((all_reduce, measure_halves(&mut c, mib, iters, warmup)?))
            })
        })
        .collect();
    let mut results = Vec::new();
    for h in handles {
        results.push(h.join().map_err(|_| anyhow::anyhow!("a rank panicked"))??);
    }
    let correct = results.iter().all(|r| r.0.1);
    let rs_ok = results.iter().all(|r| r.1.0.1);
    let ag_ok = results.iter().all(|r| r.1.1.1);
    let ((times, _), ((rs, _), (ag, _))) = results.swap_remove(0);
    Ok(with_halves(figures(&times, args.ranks, args.mib, correct), &((rs, rs_ok), (ag, ag_ok)), args.ranks, args.mib))
}

fn run_reference(args: &AllreduceArgs, script: &str) -> Result<Value> {
    let out = Command::new(&args.python)
        .args([script, "--backend", reference_backend(args), "--ranks", &args.ranks.to_string()])
        .args(["--mib", &args.mib.to_string()])
        .args(["--iters", &args.iters.to_string(), "--warmup", &args.warmup.to_string()])
        .output()
        .with_context(|| format!("running {} {script}", args.python))?;
    if !out.status.success() {
        bail!("{script} failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().rev().find(|l| l.trim_start().starts_with('{')).unwrap_or("");
    serde_json::from_str(line).with_context(|| format!("{script} printed {text:?}"))
}

/// torch.distributed's counterpart of our backend.
fn reference_backend(args: &AllreduceArgs) -> &'static str {
    if args.backend == BenchBackend::Nccl { "nccl" } else { "gloo" }
}

pub fn allreduce(args: &AllreduceArgs) -> Result<()> {
    if args.ranks == 0 || args.iters == 0 || args.mib == 0 {
        bail!("--ranks, --iters and --mib must be positive");
    }
    let mut result = match args.backend {
        BenchBackend::Tcp => run_tcp(args)?,
        BenchBackend::Local => run_local(args)?,
        BenchBackend::Nccl => run_nccl(args)?,
    };
    let busbw = result["busbw_gbps"].as_f64().unwrap_or(0.0);
    let loopback = loopback_gbps(args.mib)?;
    result["impl"] = json!("hyworld");
    result["backend"] = json!(format!("{:?}", args.backend).to_lowercase());
    result["ranks"] = json!(args.ranks);
    result["mib"] = json!(args.mib);
    result["loopback_tcp_gbps"] = json!((loopback * 1e3).round() / 1e3);
    result["busbw_vs_loopback"] = json!((busbw / loopback * 1e3).round() / 1e3);
    if let Some(script) = &args.reference {
        let torch = run_reference(args, script)?;
        let torch_busbw = torch["busbw_gbps"].as_f64().unwrap_or(0.0);
        let name = reference_backend(args);
        result[format!("{name}_busbw_gbps")] = json!(torch_busbw);
        result[format!("busbw_vs_{name}")] =
            json!(if torch_busbw > 0.0 { (busbw / torch_busbw * 1e3).round() / 1e3 } else { 0.0 });
        result[name] = torch;
    }
    let halves_ms = result["reduce_scatter"]["median_ms"].as_f64().unwrap_or(0.0)
        + result["all_gather"]["median_ms"].as_f64().unwrap_or(0.0);
    let all_reduce_ms = result["median_ms"].as_f64().unwrap_or(0.0);
    result["halves_vs_all_reduce"] =
        json!(if all_reduce_ms > 0.0 { (halves_ms / all_reduce_ms * 1e3).round() / 1e3 } else { 0.0 });
    println!("{result}");
    for (what, ok) in [
        ("the all-reduce produced wrong sums", &result["correct"]),
        ("the reduce-scatter produced wrong sums", &result["reduce_scatter"]["correct"]),
        ("the all-gather produced wrong parts", &result["all_gather"]["correct"]),
    ] {
        if *ok != json!(true) {
            bail!("{what}");
        }
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct CheckpointArgs {
    /// Approximate state size in MiB (parameters and both AdamW moments, f32).
    #[arg(long, default_value_t = 100)]
    pub mib: usize,
    /// Where to write (path or object-store URL); a fresh prefix is used under it.
    #[arg(long, default_value = "runs/bench-checkpoint")]
    pub url: String,
}

/// Time checkpointing a model whose state is about `--mib` MiB.
pub fn checkpoint(args: &CheckpointArgs) -> Result<()> {
    use trainer::checkpoint::{self as ckpt, CheckpointData, TrainerState};
    use trainer::model::params::ParamTable;
    use trainer::model::world_model::{WorldModel, WorldModelDims};
    use trainer::optim::AdamW;
    type B = burn::backend::NdArray<f32>;

    // A d=512 backbone whose depth sets the size: params ≈ 12·d²·layers + 2·vocab·d.
    let (d, vocab) = (512usize, 4096usize);
    let params_wanted = args.mib * (1 << 20) / 12; // 3 copies × 4 bytes
    let layers = ((params_wanted.saturating_sub(2 * vocab * d)) / (12 * d * d)).max(1);
    let dims = WorldModelDims {
        model: trainer::config::ModelConfig {
            hidden_size: d,
            num_hidden_layers: layers,
            num_attention_heads: 8,
            num_key_value_heads: 8,
            intermediate_size: 4 * d,
            ..Default::default()
        },
        vocab_size: vocab,
        latent_dim: 256,
    };
    let device = Default::default();
    let model = WorldModel::<B>::new(&dims, 1, &device);
    let table = ParamTable::of(&model);
    let optim = AdamW::<B>::new(&trainer::config::OptimConfig::default(), &table, &device);

    // The pause: what the training loop does before handing the state to the uploader
    // (device → host copies only; naming and file layout happen on the upload thread).
    let t = Instant::now();
    let (model_raw, moments_raw) = (trainer::model::params::module_values(&model), optim.export_raw());
    let pause = t.elapsed().as_secs_f64();
    let data = CheckpointData {
        job: format!("bench-{}", std::process::id()),
        model: model_raw
            .into_iter()
            .zip(&table.specs)
            .map(|(v, s)| trainer::model::params::to_disk_layout(s, v))
            .collect(),
        model_config_json: trainer::checkpoint::weights::HfModelConfig::from_dims(&dims).to_json(),
        optimizer: trainer::optim::moments_to_disk(&table, moments_raw),
        optimizer_step: 0,
        states: vec![TrainerState {
            step: 1,
            sampler_position: 0,
            rng: [0; 4],
            rank: 0,
            world_size: 1,
            last_loss: None,
        }],
        config_toml: String::new(),
        config_hash: String::new(),
        stage: Some(trainer::config::Stage::Pretrain),
    };
    let bytes: usize = data.model.iter().chain(&data.optimizer).map(|t| 4 * t.data.len()).sum();
    // The floor: one plain copy of the same bytes in host memory.
    let flat: Vec<f32> = data.model.iter().chain(&data.optimizer).flat_map(|t| t.data.iter().copied()).collect();
    let t = Instant::now();
    let copy = std::hint::black_box(flat.clone());
    let copy_s = t.elapsed().as_secs_f64();
    drop(copy);

    let base = trainer::storage::Storage::open(&args.url)?;
    let report = ckpt::save_and_retain(&base, 1, &data, 0)?;
    // Raw multipart put of the same number of bytes.
    let raw: Vec<u8> = flat.iter().flat_map(|x| x.to_le_bytes()).collect();
    let t = Instant::now();
    base.put_large(&format!("{}-raw/blob.bin", data.job), raw)?;
    let raw_s = t.elapsed().as_secs_f64();
    base.delete_prefix(&data.job)?;
    base.delete_prefix(&format!("{}-raw", data.job))?;
    let mb = bytes as f64 / 1e6;
    println!(
        "{}",
        json!({
            "state_mb": (mb * 10.0).round() / 10.0,
            "parameters": table.numel(),
            "pause_ms": (pause * 1e5).round() / 100.0,
            "host_copy_ms": (copy_s * 1e5).round() / 100.0,
            "pause_vs_copy": (pause / copy_s.max(1e-9) * 100.0).round() / 100.0,
            "upload_s": (report.upload_s * 1e3).round() / 1e3,
            "upload_mb_per_s": (mb / report.upload_s * 10.0).round() / 10.0,
            "raw_put_mb_per_s": (mb / raw_s * 10.0).round() / 10.0,
            "upload_vs_raw": (raw_s / report.upload_s * 100.0).round() / 100.0,
            "store": base.url(),
        })
    );
    Ok(())
}

#[derive(Args, Debug)]
pub struct StepArgs {
    #[command(flatten)]
    pub config: crate::ConfigArgs,
    /// `cpu` (ndarray) or `cuda` (a `--features cuda` build; LOCAL_RANK picks the GPU).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// Dense peak TFLOP/s for MFU (H100 SXM bf16 datasheet: 989).
    #[arg(long, default_value_t = 989.0)]
    pub peak_tflops: f64,
    /// Float type of the model: parameters, activations and gradients. `bf16` keeps f32 master
    /// weights and Adam moments in the optimizer and computes the loss in f32 (cuda only:
    /// burn-ndarray has no bf16 kernels).
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: StepDtype,
    /// Also time the step's phases (forward, backward, gradient norm, optimizer), with a device
    /// sync after each; the sum is a little above the plain step time. On cuda also what
    /// cubecl's pools hold in use after each phase (pool_in_use_gib_after), their in-use peak
    /// sampled every millisecond all through (pool_in_use_gib_peak) and the most they reserved.
    #[arg(long)]
    pub phases: bool,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum StepDtype {
    F32,
    Bf16,
}

pub fn step(args: &StepArgs) -> Result<()> {
    let cfg = crate::commands::load_config(&args.config)?;
    match (args.device.as_str(), args.dtype) {
        ("cpu", StepDtype::F32) => step_on::<burn::backend::Autodiff<burn::backend::NdArray<f32>>>(
            &cfg,
            args,
            &Default::default(),
            "f32 params/activations",
            None,
        ),
        ("cpu", StepDtype::Bf16) => {
            bail!(
                "--dtype bf16 --device cpu: burn-ndarray has no bf16 kernels; use --dtype f32 on cpu, or --device cuda"
            )
        }
        #[cfg(feature = "cuda")]
        ("cuda", dtype) => {
            let local_rank = crate::commands::local_rank();
            let device = burn::backend::cuda::CudaDevice::new(local_rank);
            match dtype {
                StepDtype::F32 => step_on::<burn::backend::Autodiff<burn::backend::Cuda>>(
                    &cfg,
                    args,
                    &device,
                    "f32 params/activations (tf32 matmuls where cubecl picks them)",
                    Some(local_rank),
                ),
                // The device's default float type is set by the first backend that touches it,
                // here this one, so every tensor the model makes is bf16; the optimizer widens
                // its own state to f32 (trainer::optim).
                StepDtype::Bf16 => step_on::<burn::backend::Autodiff<burn::backend::Cuda<burn::tensor::bf16, i32>>>(
                    &cfg,
                    args,
                    &device,
                    "bf16 params+activations+grads; f32 master weights, Adam moments, loss and grad norm",
                    Some(local_rank),
                ),
            }
        }
        // Mesa's lavapipe (or any Vulkan device wgpu finds): the flash kernels inside a whole step.
        #[cfg(feature = "wgpu")]
        ("wgpu", StepDtype::F32) => step_on::<burn::backend::Autodiff<trainer::cuda::WgpuF32>>(
            &cfg,
            args,
            &burn::backend::wgpu::WgpuDevice::default(),
            "f32 on wgpu",
            None,
        ),
        (other, _) => {
            let known: Vec<&str> = ["`cpu`"]
                .into_iter()
                .chain(cfg!(feature = "cuda").then_some("`cuda`"))
                .chain(cfg!(feature = "wgpu").then_some("`wgpu` (f32)"))
                .collect();
            let dtype = format!("{:?}", args.dtype).to_lowercase();
            bail!("--device {other} --dtype {dtype}: this build knows {}", known.join(", "))
        }
    }
}

/// cubecl's pools on `device`, bytes in use and reserved (None off cuda).
fn pool_memory<D: Clone + 'static>(device: &D) -> Option<(u64, u64)> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    return trainer::cuda::pool_memory(device).map(|p| (p.in_use, p.reserved));
    #[cfg(not(any(feature = "cuda", feature = "wgpu")))]
    {
        let _ = device;
        None
    }
}

/// Bytes as GiB to three decimals (a MiB: the CPU-sized runs on wgpu are that small).
fn gib(bytes: u64) -> f64 {
    (bytes as f64 / f64::from(1u32 << 30) * 1000.0).round() / 1000.0
}

/// GiB in use on GPU `index` by nvidia-smi's count. Read after the timed steps: cubecl keeps the
/// blocks its pools reserved, so this is the reserved peak (the CUDA context included).
fn gpu_memory_used_gib(index: usize) -> Option<f64> {
    let out = Command::new("nvidia-smi")
        .args(["--query-gpu=memory.used", "--format=csv,noheader,nounits", "-i", &index.to_string()])
        .output()
        .ok()?;
    let mib: f64 = String::from_utf8_lossy(&out.stdout).trim().parse().ok()?;
    Some((mib / 1024.0 * 100.0).round() / 100.0)
}

/// The synthetic batch of the torch reference: random ids, targets = ids rolled by one,
/// weights 1 / λ1 / 1 over the first 10% / next 75% / last 15% of positions, Q at the middle.
fn synthetic_batch(cfg: &trainer::config::JobConfig) -> trainer::data::batch::PretrainBatch {
    use trainer::tokenize::vocab::Modality;
    let layout = cfg.tokens.layout();
    let (b, s, z) = (cfg.train.micro_batch, cfg.data.seq_len, cfg.data.latent_dim());
    let mut rng = trainer::rng::Rng::new(0);
    let vocab = layout.vocab_size() as u64;
    let input_ids: Vec<i32> = (0..b * s).map(|_| rng.below(vocab) as i32).collect();
    let mut labels = vec![0i32; b * s];
    let mut loss_weights = vec![0f32; b * s];
    let mut target_modality = vec![0u8; b * s];
    for row in 0..b {
        for i in 0..s {
            labels[row * s + i] = input_ids[row * s + (i + 1) % s];
            let (w, m) = if i < s / 10 {
                (1.0, Modality::Language)
            } else if i < s * 85 / 100 {
                (cfg.loss.lambda_vision as f32, Modality::Vision)
            } else {
                (1.0, Modality::Action)
            };
            loss_weights[row * s + i] = w;
            target_modality[row * s + i] = m as u8;
        }
    }
    trainer::data::batch::PretrainBatch {
        batch: b,
        seq_len: s,
        latent_dim: z,
        input_ids,
        labels,
        loss_weights,
        target_modality,
        q_positions: vec![(s / 2) as i32; b],
        z2: (0..b * z).map(|_| rng.normal() as f32).collect(),
    }
}

fn step_on<B: burn::tensor::backend::AutodiffBackend>(
    cfg: &trainer::config::JobConfig,
    args: &StepArgs,
    device: &B::Device,
    precision: &str,
    gpu_index: Option<usize>,
) -> Result<()> {
    use trainer::config::ActivationCheckpointing;
    use trainer::model::params::{ParamTable, assign_in_order, backward_in_order, values_in_order};
    use trainer::model::world_model::{WorldModel, WorldModelDims};
    use trainer::optim::{AdamW, clip_coefficient, global_norm};
    use trainer::stages::pretrain::loss::{
        BatchTensors, PretrainNorm, checkpointed_pretrain_gradients, pretrain_loss, total,
    };

    let checkpoint_layers = cfg.train.activation_checkpointing == ActivationCheckpointing::Layer;

    let dims = WorldModelDims {
        model: cfg.model.clone(),
        vocab_size: cfg.tokens.vocab_size() as usize,
        latent_dim: cfg.data.latent_dim(),
    };
    let mut model = WorldModel::<B>::new(&dims, cfg.job.seed, device);
    let table = ParamTable::of(&model);
    let mut optim = AdamW::<B::InnerBackend>::new(&cfg.optim, &table, device);
    let batch = synthetic_batch(cfg);
    let norm = PretrainNorm::of(&[&batch]);
    let mut times = Vec::with_capacity(args.steps);
    let mut loss = 0.0;
    let mut first_loss = 0.0; // step 1, before any update: the same weights on every device/dtype
    // Phase boundaries are device syncs only under --phases, so the plain timing is untouched.
    let mut phase_times: [Vec<f64>; 4] = Default::default();
    // cubecl's pools (cuda): bytes in use at each phase boundary of the last step (after the
    // forward every activation is live), the most reserved, and the in-use peak sampled all
    // through: what a memory plan is checked against, without the pools' slack.
    let mut pool_at: [Option<u64>; 4] = [None; 4];
    let mut reserved_max: Option<u64> = None;
    #[cfg(feature = "cuda")]
    let sampler = args.phases.then(|| trainer::cuda::PoolPeak::start(device, Duration::from_millis(1))).flatten();
    let mut mark = |phase: Option<usize>, since: &mut Instant| -> Result<()> {
        if let (true, Some(k)) = (args.phases, phase) {
            B::sync(device).map_err(|e| anyhow::anyhow!("device sync: {e:?}"))?;
            phase_times[k].push(since.elapsed().as_secs_f64());
            if let Some((in_use, reserved)) = pool_memory(device) {
                pool_at[k] = Some(in_use);
                reserved_max = Some(reserved_max.unwrap_or(0).max(reserved));
            }
            *since = Instant::now();
        }
        Ok(())
    };
    for i in 0..args.warmup + args.steps {
        let t = Instant::now();
        let mut since = t;
        let timed = |k: usize| (i >= args.warmup).then_some(k);
        let tensors = BatchTensors::<B>::new(&batch, device);
        // The one-graph step reads its terms back at the end of the step, as before.
        let mut one_graph = None;
        let (grads, sums) = if checkpoint_layers {
            // Forward and backward interleave (each layer is re-run in the backward): the
            // "forward" phase is the whole of it, the "backward" one empty.
            let out = checkpointed_pretrain_gradients(&model, &batch, &tensors, &norm, cfg.loss.lambda_latent);
            mark(timed(0), &mut since)?;
            mark(timed(1), &mut since)?;
            (out.0, Some(out.1))
        } else {
            let out = pretrain_loss(&model, &batch, &tensors, &norm, cfg.loss.lambda_latent);
            mark(timed(0), &mut since)?;
            let grads = backward_in_order::<B, _>(&model, out.loss.clone());
            mark(timed(1), &mut since)?;
            one_graph = Some(out);
            (grads, None)
        };
        let coef = clip_coefficient(global_norm(&grads), cfg.optim.grad_clip); // reads back: syncs
        mark(timed(2), &mut since)?;
        let updated = optim.update(values_in_order::<B, _>(&model), grads, coef, cfg.optim.lr);
        model = assign_in_order::<B, _>(model, updated);
        mark(timed(3), &mut since)?;
        let sums = sums.or_else(|| one_graph.take().map(|out| out.sums())).unwrap_or_default();
        loss = total(&sums, cfg.loss.lambda_latent); // device → host: the step is done
        if !loss.is_finite() {
            // A failed device op (out of memory on burn-cuda 0.21 panics a server thread and the
            // step "finishes" with garbage) must not yield a timing.
            bail!(
                "step {} on {} gave loss {loss}: the step did not run (see device errors above, e.g. \
                 out of memory; try a smaller train.micro_batch); no figures reported",
                i + 1,
                args.device
            );
        }
        if i == 0 {
            first_loss = loss;
        }
        if i >= args.warmup {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    let peak_memory_gib = gpu_index.and_then(gpu_memory_used_gib);
    #[cfg(feature = "cuda")]
    let pool_peak = sampler.map(|s| gib(s.stop()));
    #[cfg(not(feature = "cuda"))]
    let pool_peak: Option<f64> = None;
    let pool_in_use = pool_at.iter().any(Option::is_some).then(|| {
        let names = ["forward", "backward", "grad_norm", "optimizer"];
        let at: serde_json::Map<String, Value> =
            names.iter().zip(pool_at).map(|(name, b)| (name.to_string(), json!(b.map(gib)))).collect();
        Value::Object(at)
    });
    let phase_ms = args.phases.then(|| {
        let names = ["forward", "backward", "grad_norm", "optimizer"];
        let ms: serde_json::Map<String, Value> = names
            .iter()
            .zip(phase_times.iter_mut())
            .map(|(name, v)| {
                v.sort_by(f64::total_cmp);
                (name.to_string(), json!((v[v.len() / 2] * 1e5).round() / 100.0))
            })
            .collect();
        Value::Object(ms)
    });
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let tokens = (batch.batch * batch.seq_len) as f64;
    let embed = dims.vocab_size * dims.model.hidden_size;
    let n = (table.numel() - embed) as f64;
    let flops_per_token =
        6.0 * n + 6.0 * (dims.model.num_hidden_layers * batch.seq_len * dims.model.hidden_size) as f64;
    let tflops = flops_per_token * tokens / median / 1e12;
    println!(
        "{}",
        json!({
            "impl": "hyworld",
            "device": args.device,
            "params_m": (table.numel() as f64 / 1e5).round() / 10.0,
            "tokens_per_step": tokens,
            "step_ms_median": (median * 1e5).round() / 100.0,
            "step_ms_min": (times[0] * 1e5).round() / 100.0,
            "tokens_per_s": (tokens / median).round(),
            "model_tflops": (tflops * 10.0).round() / 10.0,
            "mfu_vs_peak": (tflops / args.peak_tflops * 1e3).round() / 1e3,
            "dtype": format!("{:?}", args.dtype).to_lowercase(),
            "precision": precision,
            "activation_checkpointing": checkpoint_layers,
            "matmul_kernel": trainer::model::kernels::matmul_kernel_name(),
            "softmax_kernel": trainer::model::kernels::softmax_kernel_name(),
            "cross_entropy_kernel": trainer::model::kernels::cross_entropy_kernel_name(),
            "attention_kernel": trainer::model::kernels::attention_kernel_name(),
            "fused_kernels": trainer::model::kernels::fused_kernel_names(),
            "flash_plan": trainer::model::kernels::flash_last_plan(),
            "flash_nvrtc_calls": trainer::model::kernels::flash_nvrtc_calls(),
            "peak_memory_gib": peak_memory_gib,
            "peak_memory_source": gpu_index.map(|_| "nvidia-smi memory.used after the timed steps (cubecl pools keep their blocks)"),
            "phase_ms_median": phase_ms,
            "pool_in_use_gib_after": pool_in_use,
            "pool_in_use_gib_peak": pool_peak,
            "pool_reserved_gib_max": reserved_max.map(gib),
            "first_loss": (first_loss * 1e4).round() / 1e4,
            "final_loss": (loss * 1e4).round() / 1e4,
        })
    );
    Ok(())
}
