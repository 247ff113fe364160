//! Committing a checkpoint written by several ranks: each rank uploads its share and reports
//! its files; one party writes the manifest once every rank has reported, then applies
//! retention. [`StorageCommitter`] does this through the store itself (rank 0 collects), for
//! single-process and static-ring jobs; the worker crate's coordinator committer sends the
//! reports to the coordinator, which commits.
//!
//! Every rank's report returns once the checkpoint is committed (or has failed), so every rank
//! knows the outcome.

use std::time::{Duration, Instant};

use super::{CommitInfo, FileEntry, MANIFEST, checkpoint_dir, commit, retain};
use crate::config::Stage;
use crate::storage::Storage;
use crate::{Error, Result};

/// A committed checkpoint.
#[derive(Clone, Debug, PartialEq)]
pub struct Committed {
    pub url: String,
    /// Checkpoints deleted by retention after this commit (known to the committing party only).
    pub deleted: Vec<String>,
}

/// Takes one rank's files of a checkpoint; returns when the checkpoint is committed.
pub trait Committer: Send + Sync {
    fn report(&self, step: u64, rank: usize, files: Vec<FileEntry>) -> Result<Committed>;
}

impl std::fmt::Debug for dyn Committer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Committer")
    }
}

/// Collects the reports through the checkpoint directory: rank r writes `files-rank-r.json`;
/// rank 0 waits for all of them, writes the manifest and applies retention; the others wait for
/// the manifest.
pub struct StorageCommitter {
    pub base: Storage,
    pub job: String,
    pub world_size: usize,
    pub config_hash: String,
    pub stage: Stage,
    pub keep_last: usize,
    /// How long a rank waits for the others.
    pub timeout: Duration,
}

/// The report file of `rank`.
pub fn report_file(rank: usize) -> String {
    format!("files-rank-{rank:05}.json")
}

impl StorageCommitter {
    fn wait_for(&self, dir: &Storage, name: &str, deadline: Instant, what: &str) -> Result<()> {
        while !dir.exists(name)? {
            if Instant::now() > deadline {
                return Err(Error::Invalid(format!(
                    "checkpoint {}: {what} did not appear within {:.0} s",
                    dir.url(),
                    self.timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(())
    }
}

impl Committer for StorageCommitter {
    fn report(&self, step: u64, rank: usize, files: Vec<FileEntry>) -> Result<Committed> {
        let dir = checkpoint_dir(&self.base, &self.job, step);
        let info = CommitInfo {
            job: self.job.clone(),
            step,
            world_size: self.world_size,
            config_hash: self.config_hash.clone(),
            stage: self.stage,
        };
        let deadline = Instant::now() + self.timeout;
        if self.world_size > 1 {
            let json = serde_json::to_vec(&files).map_err(|e| Error::Invalid(e.to_string()))?;
            dir.put(&report_file(rank), json)?;
        }
        if rank != 0 {
            self.wait_for(&dir, MANIFEST, deadline, "the manifest (rank 0 commits)")?;
            return Ok(Committed { url: dir.url().to_string(), deleted: Vec::new() });
        }
        let mut all = files;
        for r in 1..self.world_size {
            let name = report_file(r);
            self.wait_for(&dir, &name, deadline, &format!("rank {r}'s report"))?;
            let theirs: Vec<FileEntry> = serde_json::from_slice(&dir.get(&name)?)
                .map_err(|e| Error::format(dir.url_of(&name), e.to_string()))?;
            all.extend(theirs);
        }
        let url = commit(&self.base, &info, all)?;
        let deleted = retain(&self.base, &self.job, self.keep_last)?;
        Ok(Committed { url, deleted })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::{ShardData, TrainerState, load, save_shard, shard_owners};
    use crate::model::params::HostTensor;
    use std::sync::Arc;

    fn shard(job: &str, rank: usize, world: usize, tensors: &[(&str, Vec<f32>)]) -> ShardData {
        let host = |prefix: &str| {
            tensors
                .iter()
                .map(|(n, v)| HostTensor { name: format!("{prefix}{n}"), shape: vec![v.len()], data: v.clone() })
                .collect()
        };
        ShardData {
            job: job.into(),
            rank,
            world,
            model: host(""),
            model_config_json: "{}".into(),
            optimizer: host("exp_avg."),
            optimizer_step: 7,
            state: TrainerState {
                step: 7,
                sampler_position: 56,
                rng: [1, 2, 3, 4],
                rank,
                world_size: world,
                last_loss: None,
            },
            config_toml: (rank == 0).then(|| "x = 1\n".to_string()),
        }
    }

    fn committer(base: &Storage, world: usize, timeout: Duration) -> Arc<StorageCommitter> {
        Arc::new(StorageCommitter {
            base: base.clone(),
            job: "j".into(),
            world_size: world,
            config_hash: crate::storage::sha256_hex(b"x = 1\n"),
            stage: Stage::Pretrain,
            keep_last: 0,
            timeout,
        })
    }

    #[test]
    fn ranks_save_their_shares_and_rank_0_commits_the_whole() {
        let dir = tempfile::tempdir().unwrap();
        let base = Storage::open(dir.path().to_str().unwrap()).unwrap();
        let names = ["a", "b", "c", "d", "e"];
        let sizes = [5, 1, 4, 2, 3];
        let owners = shard_owners(&sizes, 3);
        let c = committer(&base, 3, Duration::from_secs(20));
        let handles: Vec<_> = (0..3)
            .map(|rank| {
                let (base, c) = (base.clone(), c.clone());
                let mine: Vec<(&str, Vec<f32>)> =
                    (0..5).filter(|&i| owners[i] == rank).map(|i| (names[i], vec![i as f32; sizes[i]])).collect();
                let s = shard("j", rank, 3, &mine);
                std::thread::spawn(move || {
                    let files = save_shard(&base, 7, &s).unwrap();
                    c.report(7, rank, files).unwrap()
                })
            })
            .collect();
        let urls: Vec<Committed> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        assert!(urls.iter().all(|u| u.url == urls[0].url), "every rank learns the commit");
        let data = load(&urls[0].url).unwrap();
        let mut got: Vec<(String, Vec<f32>)> = data.model.into_iter().map(|t| (t.name, t.data)).collect();
        got.sort_by(|a, b| a.0.cmp(&b.0));
        let want: Vec<(String, Vec<f32>)> = (0..5).map(|i| (names[i].to_string(), vec![i as f32; sizes[i]])).collect();
        assert_eq!(got, want);
        assert_eq!(data.optimizer.len(), 5);
        assert_eq!(data.states.len(), 3);
    }

    #[test]
    fn a_rank_that_never_reports_fails_the_commit_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let base = Storage::open(dir.path().to_str().unwrap()).unwrap();
        let c = committer(&base, 2, Duration::from_millis(300));
        let files = save_shard(&base, 3, &shard("j", 0, 2, &[("a", vec![1.0])])).unwrap();
        let err = c.report(3, 0, files).unwrap_err().to_string();
        assert!(err.contains("rank 1's report did not appear"), "{err}");
        assert!(!base.child("j/step-000000003").exists(crate::checkpoint::MANIFEST).unwrap());
    }

    #[test]
    fn shares_are_balanced_and_cover_every_parameter() {
        let sizes: Vec<usize> = (0..40).map(|i| (i * 7919) % 1000 + 1).collect();
        for world in 1..=6 {
            let owners = shard_owners(&sizes, world);
            let mut load = vec![0; world];
            for (i, &r) in owners.iter().enumerate() {
                load[r] += sizes[i];
            }
            let (lo, hi) = (*load.iter().min().unwrap(), *load.iter().max().unwrap());
            assert!(hi - lo <= *sizes.iter().max().unwrap(), "world {world}: {load:?}");
            assert_eq!(owners, shard_owners(&sizes, world), "deterministic");
        }
    }
}
