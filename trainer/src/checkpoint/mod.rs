//! Checkpoints: everything needed to resume exactly (model, optimizer, step, sampler position,
//! RNG, config), written through object storage as
//! `<base>/<job>/step-NNNNNNNNN/{model.safetensors, optimizer.safetensors, state-rank-00000.json,
//! config.toml, MANIFEST.json}`.
//!
//! `MANIFEST.json` (sizes and SHA-256 of every file) is written last with a conditional create:
//! a checkpoint exists iff its manifest exists and verifies, so a crash mid-save leaves the
//! previous checkpoint the newest valid one.

pub mod weights;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::data::shards::sha256_hex;
use crate::model::params::HostTensor;
use crate::step::LossTerms;
use crate::storage::Storage;
use crate::tensorfile::{NamedTensor, TensorFile, write_tensors};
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
    /// Loss terms of the last completed step.
    pub last_loss: Option<LossTerms>,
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

/// Write a checkpoint under `base/<job>/step-NNNNNNNNN/`; returns its URL.
pub fn save(base: &Storage, step: u64, data: &CheckpointData) -> Result<String> {
    let dir = base.child(&format!("{}/{}", data.job, step_dir(step)));
    if dir.exists(MANIFEST)? {
        return Err(Error::Invalid(format!("checkpoint {} already exists", dir.url())));
    }
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    let model_meta = BTreeMap::from([
        ("format".to_string(), "pt".to_string()),
        ("config".to_string(), data.model_config_json.clone()),
    ]);
    files.push((MODEL_FILE.to_string(), tensors_file(&data.model, model_meta)?));
    let opt_meta = BTreeMap::from([("step".to_string(), data.optimizer_step.to_string())]);
    files.push((OPTIMIZER_FILE.to_string(), tensors_file(&data.optimizer, opt_meta)?));
    for state in &data.states {
        let json = serde_json::to_vec_pretty(state).map_err(|e| Error::Invalid(e.to_string()))?;
        files.push((state_file(state.rank), json));
    }
    files.push((CONFIG_FILE.to_string(), data.config_toml.clone().into_bytes()));
    let mut entries = Vec::with_capacity(files.len());
    for (name, bytes) in files {
        entries.push(FileEntry { name: name.clone(), size: bytes.len() as u64, sha256: sha256_hex(&bytes) });
        dir.put_large(&name, bytes)?;
    }
    let manifest = CheckpointManifest {
        format_version: FORMAT_VERSION,
        job: data.job.clone(),
        step,
        world_size: data.states.len(),
        config_hash: data.config_hash.clone(),
        files: entries,
    };
    let json = serde_json::to_vec_pretty(&manifest).map_err(|e| Error::Invalid(e.to_string()))?;
    if !dir.put_if_absent(MANIFEST, json)? {
        return Err(Error::Invalid(format!("checkpoint {} was committed concurrently", dir.url())));
    }
    Ok(dir.url().to_string())
}

/// Read and verify the manifest of the checkpoint at `dir`; every file must match its entry.
pub fn verify(dir: &Storage) -> Result<CheckpointManifest> {
    let location = dir.url_of(MANIFEST);
    let manifest: CheckpointManifest =
        serde_json::from_slice(&dir.get(MANIFEST)?).map_err(|e| Error::format(&location, e.to_string()))?;
    if manifest.format_version != FORMAT_VERSION {
        return Err(Error::format(&location, format!("format_version {} is not supported", manifest.format_version)));
    }
    for entry in &manifest.files {
        let bytes = dir.get(&entry.name)?;
        if bytes.len() as u64 != entry.size || sha256_hex(&bytes) != entry.sha256 {
            return Err(Error::format(dir.url_of(&entry.name), "size or checksum differs from MANIFEST.json"));
        }
    }
    Ok(manifest)
}

/// URL of the newest checkpoint of `job` under `base` whose manifest verifies.
pub fn latest(base: &Storage, job: &str) -> Result<Option<String>> {
    let job_dir = base.child(job);
    let mut steps = job_dir.list_dirs("")?;
    steps.retain(|d| d.starts_with("step-"));
    for name in steps.iter().rev() {
        let dir = job_dir.child(name);
        match verify(&dir) {
            Ok(_) => return Ok(Some(dir.url().to_string())),
            Err(e) => tracing::warn!(checkpoint = %dir.url(), error = %e, "skipping incomplete checkpoint"),
        }
    }
    Ok(None)
}

/// Load a verified checkpoint from its directory URL.
pub fn load(url: &str) -> Result<CheckpointData> {
    let dir = Storage::open(url)?;
    let manifest = verify(&dir)?;
    let model_bytes = dir.get(MODEL_FILE)?;
    let model_file = TensorFile::parse(&model_bytes, &dir.url_of(MODEL_FILE))?;
    let model_config_json = model_file.meta("config")?.to_string();
    let model = read_host_tensors(&model_file)?;
    let opt_bytes = dir.get(OPTIMIZER_FILE)?;
    let opt_file = TensorFile::parse(&opt_bytes, &dir.url_of(OPTIMIZER_FILE))?;
    let optimizer_step = opt_file
        .meta("step")?
        .parse()
        .map_err(|_| Error::format(dir.url_of(OPTIMIZER_FILE), "metadata `step` is not an integer"))?;
    let optimizer = read_host_tensors(&opt_file)?;
    let mut states = Vec::with_capacity(manifest.world_size);
    for rank in 0..manifest.world_size {
        let name = state_file(rank);
        let state: TrainerState =
            serde_json::from_slice(&dir.get(&name)?).map_err(|e| Error::format(dir.url_of(&name), e.to_string()))?;
        states.push(state);
    }
    let config_toml =
        String::from_utf8(dir.get(CONFIG_FILE)?).map_err(|_| Error::format(dir.url_of(CONFIG_FILE), "not UTF-8"))?;
    Ok(CheckpointData {
        job: manifest.job,
        model,
        model_config_json,
        optimizer,
        optimizer_step,
        states,
        config_toml,
        config_hash: manifest.config_hash,
    })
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
    keep_last: usize,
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
    pub fn new(base: Storage, keep_last: usize) -> Self {
        AsyncCheckpointer { base, keep_last, pending: None }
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

    /// Start saving `data` at `step` (after the previous save finished); returns the previous
    /// save's outcome.
    pub fn submit(&mut self, step: u64, data: CheckpointData) -> Option<Result<SaveReport>> {
        self.submit_with(step, move || data)
    }

    /// Like [`AsyncCheckpointer::submit`], but the checkpoint is assembled on the upload thread
    /// (layout changes, naming), so the caller pauses only for what `build` captured.
    pub fn submit_with(
        &mut self,
        step: u64,
        build: impl FnOnce() -> CheckpointData + Send + 'static,
    ) -> Option<Result<SaveReport>> {
        let previous = self.wait();
        let (base, keep_last) = (self.base.clone(), self.keep_last);
        let handle = std::thread::spawn(move || save_and_retain(&base, step, &build(), keep_last));
        self.pending = Some((step, handle));
        previous
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(job: &str) -> CheckpointData {
        CheckpointData {
            job: job.into(),
            model: vec![HostTensor { name: "w".into(), shape: vec![2], data: vec![1.0, 2.0] }],
            model_config_json: "{}".into(),
            optimizer: vec![HostTensor { name: "exp_avg.w".into(), shape: vec![2], data: vec![0.5, 0.25] }],
            optimizer_step: 3,
            states: vec![TrainerState {
                step: 3,
                sampler_position: 24,
                rng: [1, 2, 3, 4],
                rank: 0,
                world_size: 1,
                last_loss: None,
            }],
            config_toml: "x = 1\n".into(),
            config_hash: "abc".into(),
        }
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
        let mut saver = AsyncCheckpointer::new(base.clone(), 2);
        for step in [2, 4, 6, 8] {
            if let Some(previous) = saver.submit(step, sample("r")) {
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
}
