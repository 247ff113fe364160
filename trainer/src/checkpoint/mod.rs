//! Checkpoints: everything needed to resume exactly (model, optimizer, step, sampler position,
//! RNG, config), written through object storage as
//! `<base>/<job>/step-NNNNNNNNN/{model.safetensors, optimizer.safetensors, state-rank-00000.json,
//! config.toml, MANIFEST.json}` for one rank, and for a world of N ranks with the tensors split
//! across them by size: `model-0000r-of-0000N.safetensors`, `optimizer-0000r-of-0000N.safetensors`
//! and `state-rank-0000r.json` from every rank r (numbered from 1 in the shard names, like HF).
//!
//! Every rank uploads its share ([`save_shard`]) and reports its files; whoever collects the
//! reports ([`commit::Committer`]: rank 0 through the store, or the coordinator) writes
//! `MANIFEST.json` (sizes and SHA-256 of every file) last with a conditional create: a checkpoint
//! exists iff its manifest exists and verifies, so a crash mid-save leaves the previous checkpoint
//! the newest valid one.

pub mod commit;
pub mod weights;

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::config::{JobConfig, Stage};
use crate::model::params::HostTensor;
use crate::storage::{Storage, sha256_hex};
use crate::tensorfile::{NamedTensor, TensorFile, TensorHeader, write_tensors};
use crate::{Error, Result};

/// Version of the checkpoint layout.
pub const FORMAT_VERSION: u32 = 1;
pub const MANIFEST: &str = "MANIFEST.json";
pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const CONFIG_FILE: &str = "config.toml";

/// Directory name of the checkpoint at `step`.
pub fn step_dir(step: u64) -> String {
    format!("step-{step:09}")
}

/// Model shard of `rank` in a world of `world` (`model.safetensors` for a world of one).
pub fn model_file(rank: usize, world: usize) -> String {
    if world == 1 { MODEL_FILE.to_string() } else { format!("model-{:05}-of-{world:05}.safetensors", rank + 1) }
}

/// Optimizer shard of `rank` in a world of `world`.
pub fn optimizer_file(rank: usize, world: usize) -> String {
    if world == 1 { OPTIMIZER_FILE.to_string() } else { format!("optimizer-{:05}-of-{world:05}.safetensors", rank + 1) }
}

/// Which rank saves each parameter: largest first onto the least-loaded rank (ties to the
/// lower index and rank), so shares differ by at most one parameter's size and every rank
/// computes the same plan.
pub fn shard_owners(sizes: &[usize], world: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    order.sort_by(|&a, &b| sizes[b].cmp(&sizes[a]).then(a.cmp(&b)));
    let mut load = vec![0usize; world.max(1)];
    let mut owner = vec![0; sizes.len()];
    for i in order {
        let r = (0..load.len()).min_by_key(|&r| (load[r], r)).unwrap_or(0);
        owner[i] = r;
        load[r] += sizes[i];
    }
    owner
}

/// Per-rank state file name.
pub fn state_file(rank: usize) -> String {
    format!("state-rank-{rank:05}.json")
}

/// Small per-rank resume state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    /// Optimizer steps completed.
    pub step: u64,
    /// Samples of the global order consumed.
    pub sampler_position: u64,
    /// RNG state of the rank's random stream.
    pub rng: [u64; 4],
    pub rank: usize,
    pub world_size: usize,
    /// The loss of the last completed step: `loss` (the total) and the stage's terms, by their
    /// metrics names.
    pub last_loss: Option<BTreeMap<String, f64>>,
}

/// One file of a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    pub name: String,
    pub size: u64,
    pub sha256: String,
}

/// `MANIFEST.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointManifest {
    pub format_version: u32,
    pub job: String,
    pub step: u64,
    pub world_size: usize,
    pub config_hash: String,
    /// The training stage that wrote it (absent in manifests written before it was recorded:
    /// then the stored config's `job.stage` says).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<Stage>,
    pub files: Vec<FileEntry>,
}

/// Everything a checkpoint holds, on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointData {
    pub job: String,
    /// Model parameters in file layout with HF names.
    pub model: Vec<HostTensor>,
    /// JSON model config stored in the model file's metadata under `config`.
    pub model_config_json: String,
    /// Optimizer moments (`exp_avg.<name>`, `exp_avg_sq.<name>`).
    pub optimizer: Vec<HostTensor>,
    /// AdamW's update count.
    pub optimizer_step: u64,
    pub states: Vec<TrainerState>,
    pub config_toml: String,
    pub config_hash: String,
    /// The stage its manifest records, if it records one.
    pub stage: Option<Stage>,
}

impl CheckpointData {
    /// The job config the checkpoint stored, with `overrides` applied (`url` names it in errors).
    pub fn job_config(&self, url: &str, overrides: &[String]) -> Result<JobConfig> {
        JobConfig::from_toml_with_overrides(&self.config_toml, &format!("{url} (config.toml)"), overrides)
    }

    /// The training stage that wrote it: the manifest's record, or for a checkpoint from before
    /// manifests recorded it, its stored config's `job.stage`.
    pub fn stage(&self, url: &str) -> Result<Stage> {
        match self.stage {
            Some(stage) => Ok(stage),
            None => Ok(self.job_config(url, &[])?.job.stage),
        }
    }
}

fn tensors_file(tensors: &[HostTensor], meta: BTreeMap<String, String>) -> Result<Vec<u8>> {
    let named: Vec<NamedTensor> =
        tensors.iter().map(|t| NamedTensor::f32(t.name.clone(), t.shape.clone(), t.data.clone())).collect();
    write_tensors(&named, &meta)
}

/// Read every F32 tensor of a safetensors file.
pub fn read_host_tensors(file: &TensorFile<'_>) -> Result<Vec<HostTensor>> {
    file.names()
        .into_iter()
        .map(|name| {
            let (shape, data) = file.f32(&name)?;
            Ok(HostTensor { name, shape, data })
        })
        .collect()
}

/// One rank's part of a checkpoint, on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct ShardData {
    pub job: String,
    pub rank: usize,
    pub world: usize,
    /// This rank's share of the parameters, file layout, HF names.
    pub model: Vec<HostTensor>,
    pub model_config_json: String,
    /// The moments of the same parameters.
    pub optimizer: Vec<HostTensor>,
    pub optimizer_step: u64,
    pub state: TrainerState,
    /// The job config; rank 0 writes it.
    pub config_toml: Option<String>,
}

/// The checkpoint directory of `job` at `step`.
pub fn checkpoint_dir(base: &Storage, job: &str, step: u64) -> Storage {
    base.child(&format!("{job}/{}", step_dir(step)))
}

/// Upload one rank's files (multipart for the large ones); returns their manifest entries.
/// The checkpoint is not visible until [`commit`] writes the manifest.
pub fn save_shard(base: &Storage, step: u64, shard: &ShardData) -> Result<Vec<FileEntry>> {
    let dir = checkpoint_dir(base, &shard.job, step);
    if dir.exists(MANIFEST)? {
        return Err(Error::Invalid(format!("checkpoint {} already exists", dir.url())));
    }
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    let model_meta = BTreeMap::from([
        ("format".to_string(), "pt".to_string()),
        ("config".to_string(), shard.model_config_json.clone()),
    ]);
    files.push((model_file(shard.rank, shard.world), tensors_file(&shard.model, model_meta)?));
    let opt_meta = BTreeMap::from([("step".to_string(), shard.optimizer_step.to_string())]);
    files.push((optimizer_file(shard.rank, shard.world), tensors_file(&shard.optimizer, opt_meta)?));
    let json = serde_json::to_vec_pretty(&shard.state).map_err(|e| Error::Invalid(e.to_string()))?;
    files.push((state_file(shard.rank), json));
    if let Some(config) = &shard.config_toml {
        files.push((CONFIG_FILE.to_string(), config.clone().into_bytes()));
    }
    let mut entries = Vec::with_capacity(files.len());
    for (name, bytes) in files {
        entries.push(FileEntry { name: name.clone(), size: bytes.len() as u64, sha256: sha256_hex(&bytes) });
        dir.put_large(&name, bytes).map_err(|e| Error::Invalid(format!("rank {}: {e}", shard.rank)))?;
    }
    Ok(entries)
}

/// After a failed save: delete the files `shard` wrote (or began to write) for `step`, unless
/// the checkpoint was committed after all — a partial `model.safetensors` must not stay behind
/// looking like data. Best effort: what cannot be deleted is logged.
pub fn discard_uncommitted_shard(base: &Storage, step: u64, shard: &ShardData) {
    let dir = checkpoint_dir(base, &shard.job, step);
    if dir.exists(MANIFEST).unwrap_or(true) {
        return;
    }
    let mut names =
        vec![model_file(shard.rank, shard.world), optimizer_file(shard.rank, shard.world), state_file(shard.rank)];
    if shard.config_toml.is_some() {
        names.push(CONFIG_FILE.to_string());
    }
    for name in names {
        if let Err(e) = dir.delete(&name) {
            tracing::warn!(file = %dir.url_of(&name), error = %e, "could not delete a file of the failed checkpoint");
        }
    }
}

/// What the manifest says besides the files.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CommitInfo {
    pub job: String,
    pub step: u64,
    pub world_size: usize,
    pub config_hash: String,
    pub stage: Stage,
}

/// Write the manifest over every rank's reported files (rank order), making the checkpoint
/// exist. Refuses an incomplete set: every rank's model, optimizer and state file and the config
/// must be listed.
pub fn commit(base: &Storage, info: &CommitInfo, files: Vec<FileEntry>) -> Result<String> {
    let dir = checkpoint_dir(base, &info.job, info.step);
    let names: std::collections::BTreeSet<&str> = files.iter().map(|f| f.name.as_str()).collect();
    let world = info.world_size;
    for rank in 0..world {
        for needed in [model_file(rank, world), optimizer_file(rank, world), state_file(rank)] {
            if !names.contains(needed.as_str()) {
                return Err(Error::Invalid(format!("checkpoint {}: no rank reported {needed}", dir.url())));
            }
        }
    }
    if !names.contains(CONFIG_FILE) {
        return Err(Error::Invalid(format!("checkpoint {}: no rank reported {CONFIG_FILE}", dir.url())));
    }
    let manifest = CheckpointManifest {
        format_version: FORMAT_VERSION,
        job: info.job.clone(),
        step: info.step,
        world_size: world,
        config_hash: info.config_hash.clone(),
        stage: Some(info.stage),
        files,
    };
    let json = serde_json::to_vec_pretty(&manifest).map_err(|e| Error::Invalid(e.to_string()))?;
    if !dir.put_if_absent(MANIFEST, json)? {
        return Err(Error::Invalid(format!("checkpoint {} was committed concurrently", dir.url())));
    }
    Ok(dir.url().to_string())
}

/// Write a whole checkpoint from one process (a world of one); returns its URL.
pub fn save(base: &Storage, step: u64, data: &CheckpointData) -> Result<String> {
    let state = data.states.first().cloned().ok_or_else(|| Error::Invalid("a checkpoint needs a rank state".into()))?;
    let shard = ShardData {
        job: data.job.clone(),
        rank: 0,
        world: 1,
        model: data.model.clone(),
        model_config_json: data.model_config_json.clone(),
        optimizer: data.optimizer.clone(),
        optimizer_step: data.optimizer_step,
        state,
        config_toml: Some(data.config_toml.clone()),
    };
    let files = save_shard(base, step, &shard)?;
    let info = CommitInfo {
        job: data.job.clone(),
        step,
        world_size: 1,
        config_hash: data.config_hash.clone(),
        stage: data
            .stage
            .ok_or_else(|| Error::Invalid(format!("checkpoint of job {}: no stage recorded", data.job)))?,
    };
    commit(base, &info, files)
}

/// The files a committed checkpoint of `world` ranks holds: every rank's model, optimizer and
/// state file, and the config.
pub fn expected_files(world: usize) -> Vec<String> {
    let mut names: Vec<String> =
        (0..world).flat_map(|r| [model_file(r, world), optimizer_file(r, world), state_file(r)]).collect();
    names.push(CONFIG_FILE.to_string());
    names
}

/// A checkpoint directory whose manifest has been read and found to list every expected file;
/// each file is then read once, checked against the manifest, and parsed from those same bytes.
struct Verified {
    dir: Storage,
    manifest: CheckpointManifest,
}

impl Verified {
    fn open(dir: &Storage) -> Result<Self> {
        let location = dir.url_of(MANIFEST);
        let manifest: CheckpointManifest =
            serde_json::from_slice(&dir.get(MANIFEST)?).map_err(|e| Error::format(&location, e.to_string()))?;
        if manifest.format_version != FORMAT_VERSION {
            return Err(Error::format(
                &location,
                format!("format_version {} is not supported", manifest.format_version),
            ));
        }
        if manifest.world_size == 0 {
            return Err(Error::format(&location, "world_size is 0"));
        }
        // A checkpoint of N ranks lists 3N + 1 files: a world_size beyond the length of the
        // list is refused before anything is sized by it (one of 2^63 ranks made
        // `expected_files` ask for 300 GB); below that, the first missing file is named.
        let listed = manifest.files.len();
        if manifest.world_size > listed {
            return Err(Error::format(
                &location,
                format!(
                    "world_size {} but only {listed} files listed (a checkpoint of N ranks lists 3N + 1)",
                    manifest.world_size
                ),
            ));
        }
        let names: BTreeSet<&str> = manifest.files.iter().map(|f| f.name.as_str()).collect();
        for name in expected_files(manifest.world_size) {
            if !names.contains(name.as_str()) {
                return Err(Error::format(
                    &location,
                    format!("lists no {name} (a checkpoint of {} ranks has it)", manifest.world_size),
                ));
            }
        }
        Ok(Verified { dir: dir.clone(), manifest })
    }

    /// The manifest's entry of file `name`.
    fn entry(&self, name: &str) -> Result<&FileEntry> {
        self.manifest
            .files
            .iter()
            .find(|f| f.name == name)
            .ok_or_else(|| Error::format(self.dir.url_of(MANIFEST), format!("lists no {name}")))
    }

    /// The bytes of `name`, which must match the manifest's size and checksum.
    fn read(&self, name: &str) -> Result<Vec<u8>> {
        let entry = self.entry(name)?;
        let bytes = self.dir.get(name)?;
        if bytes.len() as u64 != entry.size || sha256_hex(&bytes) != entry.sha256 {
            return Err(Error::format(self.dir.url_of(name), "size or checksum differs from MANIFEST.json"));
        }
        Ok(bytes)
    }

    /// The header of the safetensors file `name` alone: two ranged reads (the 8-byte length,
    /// then the JSON), bounded by the size the manifest records. Not checksummed (the whole file
    /// is, when it is read): a header that lies only makes a file read or passed over, and what
    /// the reader then lacks is an error naming it.
    fn header(&self, name: &str) -> Result<TensorHeader> {
        let location = self.dir.url_of(name);
        let size = self.entry(name)?.size;
        let len = TensorHeader::json_len(&self.dir.get_range(name, 0..8.min(size))?, &location)?;
        if len > size - 8 {
            return Err(Error::format(&location, format!("safetensors header: {len} bytes in a file of {size}")));
        }
        TensorHeader::parse(&self.dir.get_range(name, 8..8 + len)?, &location)
    }

    /// Rank `rank`'s state, which must be that rank's at the manifest's step.
    fn state(&self, rank: usize) -> Result<TrainerState> {
        let name = state_file(rank);
        let location = self.dir.url_of(&name);
        let state: TrainerState =
            serde_json::from_slice(&self.read(&name)?).map_err(|e| Error::format(&location, e.to_string()))?;
        let m = &self.manifest;
        if state.step != m.step || state.rank != rank || state.world_size != m.world_size {
            return Err(Error::format(
                &location,
                format!(
                    "says step {} rank {} of {}; MANIFEST.json says step {} with {} ranks",
                    state.step, state.rank, state.world_size, m.step, m.world_size
                ),
            ));
        }
        Ok(state)
    }

    /// Every rank's model file, parsed: the tensors and the model config JSON.
    fn model(&self) -> Result<(Vec<HostTensor>, String)> {
        let world = self.manifest.world_size;
        let (mut model, mut model_config_json) = (Vec::new(), String::new());
        for rank in 0..world {
            let name = model_file(rank, world);
            let bytes = self.read(&name)?;
            let file = TensorFile::parse(&bytes, &self.dir.url_of(&name))?;
            model_config_json = file.meta("config")?.to_string();
            model.extend(read_host_tensors(&file)?);
        }
        Ok((model, model_config_json))
    }

    /// config.toml, whose hash must be the manifest's `config_hash`.
    fn config(&self) -> Result<String> {
        let bytes = self.read(CONFIG_FILE)?;
        let location = self.dir.url_of(CONFIG_FILE);
        if sha256_hex(&bytes) != self.manifest.config_hash {
            return Err(Error::format(&location, "its hash is not MANIFEST.json's config_hash"));
        }
        String::from_utf8(bytes).map_err(|_| Error::format(location, "not UTF-8"))
    }
}

/// Check a checkpoint: its manifest lists every file a checkpoint of its world size has, every
/// listed file has the recorded size and SHA-256, every rank's state is at the manifest's step,
/// and config.toml hashes to the recorded config hash.
pub fn verify(dir: &Storage) -> Result<CheckpointManifest> {
    let v = Verified::open(dir)?;
    let states: BTreeSet<String> = (0..v.manifest.world_size).map(state_file).collect();
    for entry in &v.manifest.files {
        if !states.contains(&entry.name) && entry.name != CONFIG_FILE {
            v.read(&entry.name)?;
        }
    }
    for rank in 0..v.manifest.world_size {
        v.state(rank)?;
    }
    v.config()?;
    Ok(v.manifest)
}

/// URL of the newest checkpoint of `job` under `base` whose manifest verifies.
pub fn latest(base: &Storage, job: &str) -> Result<Option<String>> {
    Ok(latest_verified(base, job)?.map(|(url, _)| url))
}

/// [`latest`] with the manifest its verification read.
pub fn latest_verified(base: &Storage, job: &str) -> Result<Option<(String, CheckpointManifest)>> {
    let job_dir = base.child(job);
    let mut steps = job_dir.list_dirs("")?;
    steps.retain(|d| d.starts_with("step-"));
    for name in steps.iter().rev() {
        let dir = job_dir.child(name);
        match verify(&dir) {
            Ok(manifest) => return Ok(Some((dir.url().to_string(), manifest))),
            Err(e) => tracing::warn!(checkpoint = %dir.url(), error = %e, "skipping incomplete checkpoint"),
        }
    }
    Ok(None)
}

/// The newest checkpoint of `job` under `base` that loads, and its URL: each file read once and
/// verified on the bytes that are parsed (where [`latest`] then [`load`] reads every file
/// twice); a newer checkpoint that fails is named in a warning and the next older one tried.
pub fn load_latest(base: &Storage, job: &str) -> Result<Option<(String, CheckpointData)>> {
    load_latest_with(base, job, None)
}

/// Which optimizer tensors a loading rank needs, by name and element count
/// (`exp_avg.<param>`, `exp_avg_sq.<param>@<first element>`, `master.…`): an optimizer file
/// that holds none of them is not read, only its header (a ranged read). A sharded optimizer
/// reads only the files that overlap its slice — one of N when it resumes at the world size and
/// stage that saved — instead of every rank's moments.
pub type OptimizerWanted<'a> = &'a dyn Fn(&str, usize) -> bool;

/// [`load_latest`] reading only the optimizer files `wanted` needs (all of them when `None`).
pub fn load_latest_with(
    base: &Storage,
    job: &str,
    wanted: Option<OptimizerWanted<'_>>,
) -> Result<Option<(String, CheckpointData)>> {
    let job_dir = base.child(job);
    let mut steps = job_dir.list_dirs("")?;
    steps.retain(|d| d.starts_with("step-"));
    for name in steps.iter().rev() {
        let url = job_dir.child(name).url().to_string();
        match load_with(&url, wanted) {
            Ok(data) => return Ok(Some((url, data))),
            Err(e) => tracing::warn!(checkpoint = %url, error = %e, "skipping a checkpoint that does not load"),
        }
    }
    Ok(None)
}

/// Load a checkpoint from its directory URL, every file verified on the bytes that are parsed
/// (as [`verify`] checks them).
pub fn load(url: &str) -> Result<CheckpointData> {
    load_from(&Storage::open(url)?)
}

/// [`load`] reading only the optimizer files `wanted` needs (all of them when `None`); the
/// optimizer tensors of the others are absent from the result.
pub fn load_with(url: &str, wanted: Option<OptimizerWanted<'_>>) -> Result<CheckpointData> {
    load_from_with(&Storage::open(url)?, wanted)
}

/// [`load`] from an opened checkpoint directory.
pub fn load_from(dir: &Storage) -> Result<CheckpointData> {
    load_from_with(dir, None)
}

/// [`load_with`] from an opened checkpoint directory.
pub fn load_from_with(dir: &Storage, wanted: Option<OptimizerWanted<'_>>) -> Result<CheckpointData> {
    let v = Verified::open(dir)?;
    let world = v.manifest.world_size;
    let (model, model_config_json) = v.model()?;
    let (mut optimizer, mut optimizer_step) = (Vec::new(), None);
    let mut read = 0;
    for rank in 0..world {
        let name = optimizer_file(rank, world);
        if let Some(wanted) = wanted {
            let header = v.header(&name)?;
            if !header.tensors.iter().any(|(tensor, numel)| wanted(tensor, *numel)) {
                optimizer_step = optimizer_step.or(header.metadata.get("step").and_then(|s| s.parse().ok()));
                continue;
            }
        }
        read += 1;
        let bytes = v.read(&name)?;
        let file = TensorFile::parse(&bytes, &dir.url_of(&name))?;
        optimizer_step = Some(
            file.meta("step")?
                .parse()
                .map_err(|_| Error::format(dir.url_of(&name), "metadata `step` is not an integer"))?,
        );
        optimizer.extend(read_host_tensors(&file)?);
    }
    if read < world {
        tracing::debug!(checkpoint = %dir.url(), read, of = world, "optimizer files this rank needs");
    }
    let optimizer_step = optimizer_step
        .ok_or_else(|| Error::format(dir.url_of(&optimizer_file(0, world)), "metadata has no integer `step` entry"))?;
    let states = (0..world).map(|rank| v.state(rank)).collect::<Result<Vec<_>>>()?;
    let config_toml = v.config()?;
    let Verified { manifest, .. } = v;
    Ok(CheckpointData {
        job: manifest.job,
        model,
        model_config_json,
        optimizer,
        optimizer_step,
        states,
        config_toml,
        config_hash: manifest.config_hash,
        stage: manifest.stage,
    })
}

/// A checkpoint's model and config, without its optimizer and training state.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointModel {
    pub model: Vec<HostTensor>,
    pub model_config_json: String,
    pub config_toml: String,
    pub stage: Option<Stage>,
}

/// The model tensors of a committed checkpoint, its model config and its job config, and
/// nothing else: the optimizer and state files are not read (what `--init` and `export` need).
/// Each file is checked against the manifest on the very bytes that are then parsed.
pub fn load_model(url: &str) -> Result<CheckpointModel> {
    load_model_from(&Storage::open(url)?)
}

/// [`load_model`] from an opened checkpoint directory.
pub fn load_model_from(dir: &Storage) -> Result<CheckpointModel> {
    let v = Verified::open(dir)?;
    let (model, model_config_json) = v.model()?;
    let config_toml = v.config()?;
    Ok(CheckpointModel { model, model_config_json, config_toml, stage: v.manifest.stage })
}

/// Delete committed checkpoints of `job` beyond the newest `keep_last` (0 keeps all), and
/// uncommitted leftovers older than the oldest one kept. Runs only after a commit; the newest
/// committed checkpoint is never deleted. Returns the directories deleted.
pub fn retain(base: &Storage, job: &str, keep_last: usize) -> Result<Vec<String>> {
    if keep_last == 0 {
        return Ok(Vec::new());
    }
    let job_dir = base.child(job);
    let steps: Vec<String> = job_dir.list_dirs("")?.into_iter().filter(|d| d.starts_with("step-")).collect();
    let mut committed = Vec::new();
    for d in &steps {
        if job_dir.child(d).exists(MANIFEST)? {
            committed.push(d.clone());
        }
    }
    if committed.len() <= keep_last {
        return Ok(Vec::new());
    }
    let oldest_kept = committed[committed.len() - keep_last].clone();
    let mut deleted = Vec::new();
    for d in steps.iter().filter(|d| **d < oldest_kept) {
        // The manifest goes first: a checkpoint stops existing before its files do.
        let dir = job_dir.child(d);
        dir.delete(MANIFEST)?;
        job_dir.delete_prefix(d)?;
        deleted.push(dir.url().to_string());
    }
    Ok(deleted)
}

/// What one save did.
#[derive(Clone, Debug)]
pub struct SaveReport {
    pub step: u64,
    pub url: String,
    pub bytes: u64,
    pub upload_s: f64,
    pub deleted: Vec<String>,
}

impl SaveReport {
    pub fn mb_per_s(&self) -> f64 {
        self.bytes as f64 / 1e6 / self.upload_s.max(1e-9)
    }
}

/// Save, then apply retention; measures the upload.
pub fn save_and_retain(base: &Storage, step: u64, data: &CheckpointData, keep_last: usize) -> Result<SaveReport> {
    let started = std::time::Instant::now();
    let url = save(base, step, data)?;
    let upload_s = started.elapsed().as_secs_f64();
    let bytes = data.model.iter().chain(&data.optimizer).map(|t| 4 * t.data.len() as u64).sum();
    let deleted = retain(base, &data.job, keep_last)?;
    Ok(SaveReport { step, url, bytes, upload_s, deleted })
}

/// Checkpoints written in the background: the training loop hands over a host copy of the
/// state and goes on; the next checkpoint first waits for the previous one.
pub struct AsyncCheckpointer {
    base: Storage,
    pending: Option<(u64, std::thread::JoinHandle<Result<SaveReport>>)>,
}

impl Drop for AsyncCheckpointer {
    fn drop(&mut self) {
        match self.wait() {
            Some(Ok(r)) => tracing::info!(checkpoint = %r.url, step = r.step, "checkpoint committed"),
            Some(Err(e)) => tracing::error!(error = %e, "checkpoint failed"),
            None => {}
        }
    }
}

impl AsyncCheckpointer {
    pub fn new(base: Storage) -> Self {
        AsyncCheckpointer { base, pending: None }
    }

    /// Wait for the checkpoint in flight, if any.
    ///
    /// Also runs on drop, so a loop that fails mid-run still finishes (or fails) its upload
    /// before anyone looks for the latest checkpoint.
    pub fn wait(&mut self) -> Option<Result<SaveReport>> {
        let (step, handle) = self.pending.take()?;
        Some(
            handle
                .join()
                .unwrap_or_else(|_| Err(Error::Invalid(format!("checkpoint {step}: the upload thread panicked")))),
        )
    }

    /// Start saving this rank's share at `step`: `build` runs on the upload thread, then the
    /// files go up and `committer` takes the report (returning once the checkpoint is
    /// committed). Returns the previous save's outcome.
    pub fn submit_shard(
        &mut self,
        step: u64,
        build: impl FnOnce() -> ShardData + Send + 'static,
        committer: std::sync::Arc<dyn commit::Committer>,
    ) -> Option<Result<SaveReport>> {
        let previous = self.wait();
        let base = self.base.clone();
        let handle = std::thread::spawn(move || {
            let started = std::time::Instant::now();
            let shard = build();
            let bytes = shard.model.iter().chain(&shard.optimizer).map(|t| 4 * t.data.len() as u64).sum();
            let saved = save_shard(&base, step, &shard)
                .and_then(|files| committer.report(step, shard.rank, files))
                .map(|committed| {
                    let upload_s = started.elapsed().as_secs_f64();
                    SaveReport { step, url: committed.url, bytes, upload_s, deleted: committed.deleted }
                });
            if saved.is_err() {
                discard_uncommitted_shard(&base, step, &shard);
            }
            saved
        });
        self.pending = Some((step, handle));
        previous
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(job: &str) -> CheckpointData {
        sample_at(job, 3)
    }

    fn sample_at(job: &str, step: u64) -> CheckpointData {
        CheckpointData {
            job: job.into(),
            model: vec![HostTensor { name: "w".into(), shape: vec![2], data: vec![1.0, 2.0] }],
            model_config_json: "{}".into(),
            optimizer: vec![HostTensor { name: "exp_avg.w".into(), shape: vec![2], data: vec![0.5, 0.25] }],
            optimizer_step: 3,
            states: vec![TrainerState {
                step,
                sampler_position: 24,
                rng: [1, 2, 3, 4],
                rank: 0,
                world_size: 1,
                last_loss: None,
            }],
            config_toml: "x = 1\n".into(),
            config_hash: sha256_hex(b"x = 1\n"),
            stage: Some(Stage::Vq),
        }
    }

    /// A 4-rank checkpoint whose optimizer files each hold one rank's pieces of `w` (4 elements
    /// apiece, as a ZeRO run writes them), committed under `base`; its URL.
    fn four_rank_sharded(base: &Storage) -> String {
        let mut files = Vec::new();
        for rank in 0..4 {
            let piece = |kind: &str| HostTensor {
                name: format!("{kind}.w@{}", 4 * rank),
                shape: vec![4],
                data: (0..4).map(|i| (10 * rank + i) as f32).collect(),
            };
            let model = if rank == 0 {
                vec![HostTensor { name: "w".into(), shape: vec![16], data: (0..16).map(|i| i as f32).collect() }]
            } else {
                Vec::new()
            };
            let shard = ShardData {
                job: "z".into(),
                rank,
                world: 4,
                model,
                model_config_json: "{}".into(),
                optimizer: vec![piece("exp_avg"), piece("exp_avg_sq")],
                optimizer_step: 7,
                state: TrainerState { step: 7, sampler_position: 0, rng: [0; 4], rank, world_size: 4, last_loss: None },
                config_toml: (rank == 0).then(|| "x = 1\n".to_string()),
            };
            files.extend(save_shard(base, 7, &shard).unwrap());
        }
        let info = CommitInfo {
            job: "z".into(),
            step: 7,
            world_size: 4,
            config_hash: sha256_hex(b"x = 1\n"),
            stage: Stage::Pretrain,
        };
        commit(base, &info, files).unwrap()
    }

    /// A rank that needs only elements 4..8 reads only rank 1's optimizer file: the other three
    /// files' bodies are corrupted (same size, so only their checksum could tell) and it still
    /// loads, with rank 1's tensors and the step from the headers; a load of everything refuses.
    #[test]
    fn a_rank_reads_only_the_optimizer_files_that_hold_its_slice() {
        let dir = tempfile::tempdir().unwrap();
        let base = Storage::open(dir.path().to_str().unwrap()).unwrap();
        let url = four_rank_sharded(&base);
        let ckpt = Storage::open(&url).unwrap();
        let whole = load(&url).unwrap();
        assert_eq!(whole.optimizer.len(), 8);
        for rank in [0, 2, 3] {
            let name = optimizer_file(rank, 4);
            let mut bytes = ckpt.get(&name).unwrap();
            *bytes.last_mut().unwrap() ^= 0x40;
            ckpt.put(&name, bytes).unwrap();
        }
        let wanted = |tensor: &str, numel: usize| {
            let first: usize = tensor.rsplit_once('@').map_or(0, |(_, s)| s.parse().unwrap());
            first < 8 && 4 < first + numel
        };
        let mine = load_with(&url, Some(&wanted)).unwrap();
        let names: Vec<&str> = mine.optimizer.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["exp_avg.w@4", "exp_avg_sq.w@4"]);
        assert_eq!(mine.optimizer[0].data, [10.0, 11.0, 12.0, 13.0]);
        assert_eq!((mine.optimizer_step, &mine.model, &mine.states), (7, &whole.model, &whole.states));
        let err = load(&url).unwrap_err().to_string();
        assert!(err.contains("optimizer-00001-of-00004") && err.contains("checksum"), "{err}");
        // A rank whose slice lies in a corrupted file is refused, naming that file.
        let err = load_with(&url, Some(&|t: &str, _: usize| t.ends_with("@0"))).unwrap_err().to_string();
        assert!(err.contains("optimizer-00001-of-00004"), "{err}");
    }

    /// A header claiming more bytes than the file has is an error naming the file, not a read
    /// past its end.
    #[test]
    fn an_optimizer_header_longer_than_its_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let base = Storage::open(dir.path().to_str().unwrap()).unwrap();
        let url = four_rank_sharded(&base);
        let ckpt = Storage::open(&url).unwrap();
        let name = optimizer_file(2, 4);
        let mut bytes = ckpt.get(&name).unwrap();
        bytes[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
        ckpt.put(&name, bytes).unwrap();
        let err = load_with(&url, Some(&|_: &str, _: usize| false)).unwrap_err().to_string();
        assert!(err.contains("optimizer-00003-of-00004") && err.contains("header"), "{err}");
    }

    #[test]
    fn save_load_round_trip_and_latest_skips_a_checkpoint_without_manifest() {
        let dir = tempfile::tempdir().unwrap();
        let base = Storage::open(dir.path().to_str().unwrap()).unwrap();
        let data = sample("j");
        let url = save(&base, 3, &data).unwrap();
        assert!(url.ends_with("j/step-000000003"));
        assert_eq!(load(&url).unwrap(), data);
        // A later step whose manifest never got written is not a checkpoint.
        base.put("j/step-000000009/model.safetensors", vec![1, 2, 3]).unwrap();
        assert_eq!(latest(&base, "j").unwrap(), Some(url.clone()));
        assert!(save(&base, 3, &data).is_err());
    }

    #[test]
    fn retention_keeps_the_newest_k_committed_and_background_saves_commit() {
        let dir = tempfile::tempdir().unwrap();
        let base = Storage::open(dir.path().to_str().unwrap()).unwrap();
        let mut saver = AsyncCheckpointer::new(base.clone());
        let committer = std::sync::Arc::new(commit::StorageCommitter {
            base: base.clone(),
            job: "r".into(),
            world_size: 1,
            config_hash: sha256_hex(b"x = 1\n"),
            stage: Stage::Pretrain,
            keep_last: 2,
            timeout: std::time::Duration::from_secs(10),
        });
        for step in [2, 4, 6, 8] {
            let data = sample_at("r", step);
            let build = move || ShardData {
                job: data.job,
                rank: 0,
                world: 1,
                model: data.model,
                model_config_json: data.model_config_json,
                optimizer: data.optimizer,
                optimizer_step: data.optimizer_step,
                state: data.states[0].clone(),
                config_toml: Some(data.config_toml),
            };
            if let Some(previous) = saver.submit_shard(step, build, committer.clone()) {
                previous.unwrap();
            }
        }
        let last = saver.wait().unwrap().unwrap();
        assert!(last.url.ends_with("step-000000008") && last.bytes == 16);
        assert_eq!(base.child("r").list_dirs("").unwrap(), vec!["step-000000006".to_string(), "step-000000008".into()]);
        assert_eq!(latest(&base, "r").unwrap(), Some(last.url));
        assert!(retain(&base, "r", 0).unwrap().is_empty());
    }

    #[test]
    fn a_corrupted_file_fails_verification_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let base = Storage::open(dir.path().to_str().unwrap()).unwrap();
        let url = save(&base, 1, &sample("k")).unwrap();
        // One flipped byte in the middle of a tensor file, same length.
        let mut bytes = base.get("k/step-000000001/optimizer.safetensors").unwrap();
        let mid = bytes.len() - 3;
        bytes[mid] ^= 0x40;
        base.put("k/step-000000001/optimizer.safetensors", bytes).unwrap();
        let err = load(&url).unwrap_err().to_string();
        assert!(err.contains("optimizer.safetensors") && err.contains("checksum"), "{err}");
        assert_eq!(latest(&base, "k").unwrap(), None);
    }

    /// Rewrite a checkpoint's manifest (and re-hash the files it lists): what a user editing or
    /// an unlucky tool produces.
    fn rewrite_manifest(base: &Storage, dir: &str, edit: impl FnOnce(&mut CheckpointManifest)) {
        let path = format!("{dir}/{MANIFEST}");
        let mut m: CheckpointManifest = serde_json::from_slice(&base.get(&path).unwrap()).unwrap();
        edit(&mut m);
        for f in &mut m.files {
            let bytes = base.get(&format!("{dir}/{}", f.name)).unwrap();
            f.size = bytes.len() as u64;
            f.sha256 = sha256_hex(&bytes);
        }
        base.put(&path, serde_json::to_vec(&m).unwrap()).unwrap();
    }

    #[test]
    fn a_manifest_claiming_more_ranks_than_it_lists_files_for_is_refused_before_sizing_anything() {
        // Found by tests/fuzz.rs: `"world_size": 9223372036854775807` made verification build
        // the list of 3 × 2^63 expected file names (a capacity-overflow panic, or with a smaller
        // number an allocation of hundreds of GB).
        let tmp = tempfile::tempdir().unwrap();
        let base = Storage::open(tmp.path().to_str().unwrap()).unwrap();
        let dir = "w/step-000000003";
        save(&base, 3, &sample("w")).unwrap();
        for world in [i64::MAX as usize, 1 << 36, 5] {
            rewrite_manifest(&base, dir, |m| m.world_size = world);
            let e = verify(&base.child(dir)).unwrap_err().to_string();
            assert!(e.contains(&format!("world_size {world} but only 4 files listed")), "{e}");
            assert!(load(base.child(dir).url()).is_err());
        }
        // Within the list's length, the first file such a world would have is named.
        rewrite_manifest(&base, dir, |m| m.world_size = 2);
        let e = verify(&base.child(dir)).unwrap_err().to_string();
        assert!(e.contains("lists no model-00001-of-00002.safetensors"), "{e}");
    }

    #[test]
    fn a_manifest_missing_a_file_a_state_at_another_step_or_another_config_does_not_verify() {
        let tmp = tempfile::tempdir().unwrap();
        let base = Storage::open(tmp.path().to_str().unwrap()).unwrap();
        let dir = "m/step-000000003";
        save(&base, 3, &sample("m")).unwrap();
        verify(&base.child(dir)).unwrap();

        rewrite_manifest(&base, dir, |m| m.files.retain(|f| f.name != MODEL_FILE));
        let e = verify(&base.child(dir)).unwrap_err().to_string();
        assert!(e.contains("lists no model.safetensors"), "{e}");
        assert!(load(&base.child(dir).url().to_string()).is_err());

        save(&base, 4, &sample_at("m", 4)).unwrap();
        let dir = "m/step-000000004";
        base.put(&format!("{dir}/{}", state_file(0)), serde_json::to_vec(&sample_at("m", 999).states[0]).unwrap())
            .unwrap();
        rewrite_manifest(&base, dir, |_| {});
        let e = load(&base.child(dir).url().to_string()).unwrap_err().to_string();
        assert!(e.contains("state-rank-00000.json") && e.contains("step 999") && e.contains("step 4"), "{e}");

        save(&base, 5, &sample_at("m", 5)).unwrap();
        let dir = "m/step-000000005";
        base.put(&format!("{dir}/{CONFIG_FILE}"), b"x = 2\n".to_vec()).unwrap();
        rewrite_manifest(&base, dir, |_| {});
        let e = verify(&base.child(dir)).unwrap_err().to_string();
        assert!(e.contains("config.toml") && e.contains("config_hash"), "{e}");
        assert_eq!(latest(&base, "m").unwrap(), None, "no checkpoint of m verifies");
        assert!(load_latest(&base, "m").unwrap().is_none(), "no checkpoint of m loads");
        // A good older one under broken newer ones is the one loaded.
        save(&base, 2, &sample_at("m", 2)).unwrap();
        let (url, data) = load_latest(&base, "m").unwrap().unwrap();
        assert!(url.ends_with("m/step-000000002"), "{url}");
        assert_eq!(data.states[0].step, 2);
    }
}
