//! The memory plan of a job: what one rank holds, term by term — parameters, gradients, f32
//! master weights and AdamW moments (as `cluster.zero_stage` spreads them), activations (with
//! the attention implementation the run would use, at the config's micro-batch and sequence
//! length), logits and cross-entropy, the exchange's buffers — against the device it assumes
//! (`cluster.device_memory_gib`), and the host RAM beside it. Activations are those of per-layer
//! checkpointing when `train.activation_checkpointing = "layer"`; otherwise the total is shown
//! beside what that would leave.
//!
//! The figures are a model, not a measurement: activation terms count the tensors the backward
//! keeps per layer (read off `model/layers.rs`), not the allocator's pools and workspaces.

use crate::config::{ActivationCheckpointing, CollectiveBackend, JobConfig, Precision};

/// The shape of a stage's model, as the plan needs it.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelShape {
    /// Parameters in all.
    pub parameters: usize,
    /// The largest single parameter (the host exchange keeps one at a time).
    pub largest_parameter: usize,
    /// The transformer towers the step runs, each over its own tokens per sample.
    pub towers: Vec<Tower>,
    /// Rows of the LM head whose logits the loss takes at every token (0: no token CE).
    pub logits_vocab: usize,
    /// Tokens per sample the logits cover.
    pub logits_tokens: usize,
}

/// One transformer tower (the backbone, the action expert).
#[derive(Clone, Debug, PartialEq)]
pub struct Tower {
    pub name: &'static str,
    pub layers: usize,
    pub hidden: usize,
    pub intermediate: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    /// Tokens per sample its queries run over, and the keys they attend to.
    pub tokens: usize,
    pub keys: usize,
    /// Whether `train.activation_checkpointing = "layer"` recomputes its layers (the action
    /// expert keeps its graph).
    pub recomputed: bool,
    /// Values per token and layer the checkpointed forward keeps besides the layer's input (the
    /// co-fine-tuning backbone's keys and values, which the expert attends to).
    pub kept_per_token: usize,
}

/// Which attention the activation terms assume.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionKind {
    /// The explicit form: scores and probabilities [b, h, s, s] kept for the backward.
    Explicit,
    /// Flash attention (`HYWORLD_ATTENTION=flash`): the output and a log-sum-exp per row.
    Flash,
}

/// One figure of the plan.
#[derive(Clone, Debug, PartialEq)]
pub struct Term {
    pub name: String,
    pub bytes: f64,
    /// What the figure is made of, in words.
    pub how: String,
}

/// Per-rank device memory and host RAM of a job.
#[derive(Clone, Debug, PartialEq)]
pub struct MemoryPlan {
    pub device: Vec<Term>,
    pub host: Vec<Term>,
    pub device_capacity: f64,
    /// The activation terms if every transformer layer kept only its input (and one layer were
    /// recomputed at a time): what `train.activation_checkpointing = "layer"` keeps.
    pub checkpointed_activations: f64,
    /// Whether the device terms already assume that checkpointing.
    pub checkpointing: bool,
}

const GIB: f64 = (1u64 << 30) as f64;

impl MemoryPlan {
    pub fn device_total(&self) -> f64 {
        self.device.iter().map(|t| t.bytes).sum()
    }

    pub fn host_total(&self) -> f64 {
        self.host.iter().map(|t| t.bytes).sum()
    }

    /// [`MemoryPlan::device_total`] with the activations checkpointed per layer.
    pub fn checkpointed_total(&self) -> f64 {
        let activations: f64 = self.device.iter().filter(|t| t.name.starts_with("activations")).map(|t| t.bytes).sum();
        self.device_total() - activations + self.checkpointed_activations
    }

    pub fn fits(&self) -> bool {
        self.device_total() <= self.device_capacity
    }

    /// The largest device term.
    pub fn largest(&self) -> Option<&Term> {
        self.device.iter().max_by(|a, b| a.bytes.total_cmp(&b.bytes))
    }

    /// The plan as a table (GiB per term), ending in the verdict.
    pub fn render(&self) -> Vec<String> {
        let mut out = vec![format!("{:<34} {:>10}  {}", "per rank, device", "GiB", "")];
        for t in &self.device {
            out.push(format!("{:<34} {:>10.2}  {}", t.name, t.bytes / GIB, t.how));
        }
        out.push(format!(
            "{:<34} {:>10.2}  of {:.0} GiB: {}",
            "device total",
            self.device_total() / GIB,
            self.device_capacity / GIB,
            if self.fits() { "fits".to_string() } else { self.overflow_message() }
        ));
        if !self.checkpointing {
            out.push(format!(
                "{:<34} {:>10.2}  with train.activation_checkpointing = \"layer\": activations {:.2} GiB",
                "device total, checkpointed",
                self.checkpointed_total() / GIB,
                self.checkpointed_activations / GIB
            ));
        }
        out.push(format!("{:<34} {:>10}", "per rank, host RAM", "GiB"));
        for t in &self.host {
            out.push(format!("{:<34} {:>10.2}  {}", t.name, t.bytes / GIB, t.how));
        }
        out.push(format!("{:<34} {:>10.2}", "host total", self.host_total() / GIB));
        out
    }

    /// Why the plan does not fit, naming the largest term.
    pub fn overflow_message(&self) -> String {
        let largest = self
            .largest()
            .map_or(String::new(), |t| format!("; the largest term is {} ({:.1} GiB)", t.name, t.bytes / GIB));
        format!(
            "exceeds cluster.device_memory_gib = {:.0} by {:.1} GiB{largest}",
            self.device_capacity / GIB,
            (self.device_total() - self.device_capacity) / GIB
        )
    }
}

/// Bytes of memory this machine has available now (Linux `MemAvailable`); `None` elsewhere.
pub fn host_memory_available() -> Option<f64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = meminfo.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024.0)
}

/// Refuse a CPU job whose plan (`ranks_here` ranks in this process) needs more memory than
/// `available`, naming the figure and the largest term, before anything is allocated (a
/// `model.hidden_size = 65536` aborted on allocation).
pub fn check_host_fits(plan: &MemoryPlan, ranks_here: usize, available: f64) -> crate::Result<()> {
    let need = plan.device_total() * ranks_here as f64;
    if need <= available {
        return Ok(());
    }
    let largest = plan
        .largest()
        .map_or(String::new(), |t| format!("; the largest term is {} ({:.1} GiB)", t.name, t.bytes / GIB));
    Err(crate::Error::Invalid(format!(
        "this job needs about {:.1} GiB of memory ({ranks_here} rank(s) in this process × {:.1} GiB{largest}; \
         `hyworld plan` shows every term) and this machine has {:.1} GiB available: shrink the model \
         (model.hidden_size, model.num_hidden_layers) or train.micro_batch",
        need / GIB,
        plan.device_total() / GIB,
        available / GIB
    )))
}

/// The kernels whose choice changes what a step keeps for its backward.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanKernels {
    pub attention: AttentionKind,
    /// The fused token cross-entropy (`HYWORLD_CE=fused`), else burn's composition.
    pub fused_ce: bool,
    /// The fused RMSNorm (`HYWORLD_FUSED` naming `norm`): no x · r kept.
    pub fused_norm: bool,
    /// The fused SwiGLU (`HYWORLD_FUSED` naming `swiglu`): none of SiLU's intermediates kept.
    pub fused_swiglu: bool,
}

impl PlanKernels {
    /// burn's own kernels throughout, with `attention`.
    pub fn burn(attention: AttentionKind) -> Self {
        PlanKernels { attention, fused_ce: false, fused_norm: false, fused_swiglu: false }
    }
}

/// The plan of `cfg` for a model of `shape`, with `kernels`.
pub fn plan(cfg: &JobConfig, shape: &ModelShape, kernels: PlanKernels) -> MemoryPlan {
    let fused_ce = kernels.fused_ce;
    let c = &cfg.cluster;
    let (p, world, stage) = (shape.parameters as f64, c.world_size() as f64, c.zero_stage);
    let param_bytes = match c.precision {
        Precision::Bf16 => 2.0,
        Precision::F32 => 4.0,
    };
    let half = param_bytes < 4.0;
    let share = if stage == 0 { 1.0 } else { 1.0 / world };
    let b = cfg.train.micro_batch as f64;
    let device_nccl = c.collective == CollectiveBackend::Nccl;
    let mut device = vec![
        Term { name: "parameters".into(), bytes: p * param_bytes, how: format!("{} × {param_bytes} B", count(p)) },
        Term {
            name: "gradients".into(),
            bytes: p * param_bytes,
            how: "every parameter's, at the end of the backward (burn hands them over together)".into(),
        },
        Term {
            name: "f32 master weights".into(),
            bytes: if half { 4.0 * p * share } else { 0.0 },
            how: match (stage, half) {
                (_, false) => "none: f32 parameters are their own masters".into(),
                (0, true) => "every parameter, f32".into(),
                _ => format!("the rank's 1/{world} slice (ZeRO-{stage}), f32"),
            },
        },
        Term {
            name: "AdamW moments".into(),
            bytes: 8.0 * p * share,
            how: if stage == 0 {
                "two f32 per parameter".into()
            } else {
                format!("two f32 per parameter of the 1/{world} slice")
            },
        },
    ];
    device.push(Term {
        name: "gradient exchange".into(),
        bytes: if device_nccl && stage == 0 { 4.0 * p } else { 0.0 },
        how: if device_nccl && stage == 0 {
            "every gradient cast to f32 and concatenated for one NCCL all-reduce".into()
        } else {
            "on the host (see below)".into()
        },
    });
    let mut checkpointed_activations = 0.0;
    let checkpointing = cfg.train.activation_checkpointing == ActivationCheckpointing::Layer;
    for tower in &shape.towers {
        let (per_layer, how) = layer_activations(tower, b, param_bytes, &kernels);
        let layers = tower.layers as f64;
        let kept = (tower.hidden + tower.kept_per_token) as f64;
        let inputs = layers * b * tower.tokens as f64 * kept * param_bytes;
        let recomputed = if tower.recomputed { inputs + per_layer } else { layers * per_layer };
        checkpointed_activations += recomputed;
        device.push(if checkpointing && tower.recomputed {
            let what = if tower.kept_per_token > 0 { "layer inputs and keys/values" } else { "layer inputs" };
            Term {
                name: format!("activations: {}", tower.name),
                bytes: recomputed,
                how: format!("checkpointed: {} {what} + one layer's graph ({how})", tower.layers),
            }
        } else {
            Term {
                name: format!("activations: {}", tower.name),
                bytes: layers * per_layer,
                how: format!("{} layers × ({how})", tower.layers),
            }
        });
    }
    if shape.logits_vocab > 0 {
        let logits = b * shape.logits_tokens as f64 * shape.logits_vocab as f64;
        let (bytes, how) = if fused_ce {
            (
                2.0 * logits * param_bytes,
                "logits and their gradient; the fused CE keeps a log-sum-exp per row".to_string(),
            )
        } else {
            (
                logits * (param_bytes + 8.0),
                "logits, and their f32 widening and log-softmax kept for the backward".to_string(),
            )
        };
        device.push(Term { name: "logits and cross-entropy".into(), bytes, how });
    }
    let bucket = 4.0 * c.bucket_elems() as f64;
    let largest = 4.0 * shape.largest_parameter as f64;
    let mut host = vec![Term {
        name: "gradient exchange".into(),
        bytes: match (device_nccl && stage == 0, stage) {
            (true, _) => 0.0,
            (false, 1) => 4.0 * p,
            (false, 0) => bucket + largest,
            (false, _) => bucket + largest + 4.0 * p / world,
        },
        how: match (device_nccl && stage == 0, stage) {
            (true, _) => "none: NCCL reduces in GPU memory".into(),
            (false, 0) => "one bucket and one parameter's f32 copy at a time".into(),
            (false, 1) => "the whole gradient flattened in f32, then reduce-scattered".into(),
            (false, _) => "one bucket, one parameter, and the rank's f32 gradient slice".into(),
        },
    }];
    if stage > 0 {
        host.push(Term {
            name: "parameter all-gather".into(),
            bytes: bucket + largest,
            how: "one bucket and one parameter being assembled".into(),
        });
    }
    host.push(Term {
        name: "checkpoint copy".into(),
        bytes: (4.0 + 8.0) * p / world + if stage > 0 && half { 4.0 * p / world } else { 0.0 },
        how: "the rank's share of the f32 model and the moments, while it uploads".into(),
    });
    MemoryPlan { device, host, device_capacity: c.device_memory_gib * GIB, checkpointed_activations, checkpointing }
}

/// Bytes one layer keeps for the backward at micro-batch `b`, and how they are made up: the
/// activations of `model/layers.rs` (input, norms, q/k/v before and after RoPE, the grouped
/// k/v repeated per head, the attention output, the residual, the SwiGLU's gate, up, SiLU and
/// product), plus the attention's own. The fused norm and SwiGLU keep less than burn's
/// compositions by what was measured in cubecl's pools (docs/perf.md, round 19: 2 d for the
/// two norms' x · r, 3 FFN for SiLU's intermediates, per token; 5.16 GiB at bench b 8 on an
/// H100 against 5.13 counted so).
fn layer_activations(t: &Tower, b: f64, bytes: f64, kernels: &PlanKernels) -> (f64, String) {
    let (s, keys, d, i) = (t.tokens as f64, t.keys as f64, t.hidden as f64, t.intermediate as f64);
    let (q, kv) = ((t.heads * t.head_dim) as f64, (t.kv_heads * t.head_dim) as f64);
    let mut rows = 5.0 * d + 2.0 * q + 3.0 * kv + 2.0 * q + 4.0 * i;
    let mut fused = Vec::new();
    if kernels.fused_norm {
        rows -= 2.0 * d;
        fused.push("norm");
    }
    if kernels.fused_swiglu {
        rows -= 3.0 * i;
        fused.push("SwiGLU");
    }
    let dense = b * s * rows * bytes;
    let heads = t.heads as f64;
    let (attn, how) = match kernels.attention {
        AttentionKind::Explicit => (2.0 * b * heads * s * keys * bytes, "scores and probabilities [b, h, s, s]"),
        AttentionKind::Flash => (b * heads * s * 4.0, "flash: a log-sum-exp per row"),
    };
    let fused = if fused.is_empty() { String::new() } else { format!(" (fused {})", fused.join(", ")) };
    (dense + attn, format!("{:.0} values per token{fused} + {how}", rows))
}

/// A count with its order of magnitude (8.5 B, 284 M).
fn count(n: f64) -> String {
    match n {
        n if n >= 1e9 => format!("{:.2} B", n / 1e9),
        n if n >= 1e6 => format!("{:.0} M", n / 1e6),
        n => format!("{n:.0}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape() -> ModelShape {
        ModelShape {
            parameters: 1_000_000,
            largest_parameter: 100_000,
            towers: vec![Tower {
                name: "backbone",
                layers: 2,
                hidden: 64,
                intermediate: 128,
                heads: 4,
                kv_heads: 2,
                head_dim: 16,
                tokens: 256,
                keys: 256,
                recomputed: true,
                kept_per_token: 0,
            }],
            logits_vocab: 1000,
            logits_tokens: 256,
        }
    }

    fn flash_fused_ce() -> PlanKernels {
        PlanKernels { fused_ce: true, ..PlanKernels::burn(AttentionKind::Flash) }
    }

    /// The fused norm and SwiGLU take 2 d and 3 FFN values per token off each layer, what the
    /// pools measured; nothing else changes.
    #[test]
    fn the_fused_norm_and_swiglu_keep_less_per_layer() {
        let mut cfg = JobConfig::default();
        cfg.train.micro_batch = 2;
        let burn = plan(&cfg, &shape(), flash_fused_ce());
        let norm = plan(&cfg, &shape(), PlanKernels { fused_norm: true, ..flash_fused_ce() });
        let both = plan(&cfg, &shape(), PlanKernels { fused_norm: true, fused_swiglu: true, ..flash_fused_ce() });
        let (tokens, layers) = (2.0 * 256.0, 2.0);
        let saved = |p: &MemoryPlan| bytes(&burn, "activations: backbone") - bytes(p, "activations: backbone");
        assert_eq!(saved(&norm), layers * tokens * 2.0 * 64.0 * 4.0);
        assert_eq!(saved(&both), layers * tokens * (2.0 * 64.0 + 3.0 * 128.0) * 4.0);
        assert_eq!(burn.device_total() - both.device_total(), saved(&both));
        let how = &both.device.iter().find(|t| t.name == "activations: backbone").unwrap().how;
        assert!(how.contains("fused norm, SwiGLU"), "{how}");
    }

    fn bytes(plan: &MemoryPlan, name: &str) -> f64 {
        plan.device.iter().find(|t| t.name == name).map(|t| t.bytes).unwrap_or_else(|| panic!("no term {name}"))
    }

    #[test]
    fn sharding_divides_the_optimizer_by_the_world_and_flash_drops_the_score_matrices() {
        let mut cfg = JobConfig::default();
        cfg.cluster.workers_per_node = 4;
        cfg.train.micro_batch = 2;
        let replicated = plan(&cfg, &shape(), PlanKernels::burn(AttentionKind::Explicit));
        assert_eq!(bytes(&replicated, "AdamW moments"), 8e6);
        assert_eq!(bytes(&replicated, "f32 master weights"), 0.0);
        cfg.cluster.zero_stage = 2;
        let sharded = plan(&cfg, &shape(), PlanKernels::burn(AttentionKind::Explicit));
        assert_eq!(bytes(&sharded, "AdamW moments"), 2e6);
        assert_eq!(bytes(&sharded, "f32 master weights"), 0.0);
        cfg.cluster.precision = Precision::Bf16;
        let half = plan(&cfg, &shape(), PlanKernels::burn(AttentionKind::Explicit));
        assert_eq!(bytes(&half, "f32 master weights"), 1e6);
        assert_eq!(bytes(&half, "parameters"), 2e6);
        cfg.cluster.precision = Precision::F32;
        // Per layer: 2 × 256 tokens × (5·64 + 4·64 + 3·32 + 4·128) values × 4 B, and the scores
        // and probabilities 2 × 4 heads × 256² × 4 B each.
        let dense = 2.0 * 256.0 * (5.0 * 64.0 + 4.0 * 64.0 + 3.0 * 32.0 + 4.0 * 128.0) * 4.0;
        let scores = 2.0 * 2.0 * 4.0 * 256.0 * 256.0 * 4.0;
        assert_eq!(bytes(&sharded, "activations: backbone"), 2.0 * (dense + scores));
        let flash = plan(&cfg, &shape(), flash_fused_ce());
        assert_eq!(bytes(&flash, "activations: backbone"), 2.0 * (dense + 2.0 * 4.0 * 256.0 * 4.0));
        assert_eq!(bytes(&flash, "logits and cross-entropy"), 2.0 * 2.0 * 256.0 * 1000.0 * 4.0);
        assert!(flash.checkpointed_total() < flash.device_total());
        // With checkpointing on, the device terms are the checkpointed ones.
        cfg.train.activation_checkpointing = ActivationCheckpointing::Layer;
        let checkpointed = plan(&cfg, &shape(), flash_fused_ce());
        assert_eq!(bytes(&checkpointed, "activations: backbone"), flash.checkpointed_activations);
        assert_eq!(checkpointed.device_total(), flash.checkpointed_total());
        // Two layer inputs of 2 × 256 × 64 f32, and one layer's graph.
        assert_eq!(flash.checkpointed_activations, 2.0 * 2.0 * 256.0 * 64.0 * 4.0 + (dense + 2.0 * 4.0 * 256.0 * 4.0));
        cfg.train.activation_checkpointing = ActivationCheckpointing::None;
        cfg.cluster.device_memory_gib = 1e-4;
        let tight = plan(&cfg, &shape(), flash_fused_ce());
        // 2 layers × 2.4 MB of activations outweigh the 4.1 MB of logits.
        // The host check: 3 ranks in one process need 3 × the total.
        let total = tight.device_total();
        assert!(check_host_fits(&tight, 3, 3.0 * total).is_ok());
        let refused = check_host_fits(&tight, 3, 3.0 * total - 1.0).unwrap_err().to_string();
        assert!(refused.contains("3 rank(s) in this process") && refused.contains("largest term"), "{refused}");
        let message = tight.overflow_message();
        assert!(!tight.fits() && message.contains("largest term is activations: backbone"), "{message}");
    }
}
