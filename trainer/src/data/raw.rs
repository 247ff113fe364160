//! Raw datasets: the clips a dataset starts from, one safetensors file per clip under a storage
//! prefix with an `index.json` listing them (written last, so a half-written dataset has none).
//! `synthesize` records them from the simulator's procedural world; clips converted from other
//! sources are read the same way.

use serde::{Deserialize, Serialize};

use super::Progress;
use super::shards::INDEX_FILE;
use crate::config::JobConfig;
use crate::sim::clip::Clip;
use crate::sim::world::{WorldConfig, synth_clip};
use crate::storage::Storage;
use crate::{Error, Result};

/// Format tag of the raw clip index.
pub const RAW_INDEX_FORMAT: &str = "hyworld-raw-index-v1";

/// The raw dataset's `index.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RawIndex {
    pub format: String,
    pub clips: Vec<String>,
}

/// The world generator's settings from the job config.
pub fn world_config(cfg: &JobConfig) -> WorldConfig {
    WorldConfig {
        height: cfg.data.image_height,
        width: cfg.data.image_width,
        seconds: cfg.data.clip_seconds,
        hz: cfg.data.hz,
        max_agents: cfg.data.max_agents,
        mix: cfg.data.world.clone(),
        ..WorldConfig::default()
    }
}

/// Generate `data.num_clips` clips into `raw` (clip files first, `index.json` last).
pub fn synthesize(cfg: &JobConfig, raw: &Storage, progress: Progress<'_>) -> Result<RawIndex> {
    let world = world_config(cfg);
    world.validate("data")?;
    let n = cfg.data.num_clips;
    let mut clips = Vec::with_capacity(n);
    for i in 0..n {
        let id = format!("clip-{i:06}");
        let clip = synth_clip(&world, crate::rng::Rng::derive(cfg.job.seed, "clip", i as u64).next_u64(), &id);
        let file = format!("{id}.safetensors");
        raw.put(&file, clip.to_safetensors()?)?;
        clips.push(file);
        progress("synthesize clips", i + 1, n);
    }
    let index = RawIndex { format: RAW_INDEX_FORMAT.into(), clips };
    raw.put(INDEX_FILE, serde_json::to_vec_pretty(&index).map_err(|e| Error::Invalid(e.to_string()))?)?;
    Ok(index)
}

/// Read the raw index and every clip.
pub fn read_raw(raw: &Storage, progress: Progress<'_>) -> Result<Vec<Clip>> {
    let location = raw.url_of(INDEX_FILE);
    let index: RawIndex =
        serde_json::from_slice(&raw.get(INDEX_FILE)?).map_err(|e| Error::format(&location, e.to_string()))?;
    if index.format != RAW_INDEX_FORMAT {
        return Err(Error::format(&location, format!("format is `{}`, expected `{RAW_INDEX_FORMAT}`", index.format)));
    }
    let mut clips = Vec::with_capacity(index.clips.len());
    for (i, file) in index.clips.iter().enumerate() {
        clips.push(Clip::from_safetensors(&raw.get(file)?, &raw.url_of(file))?);
        progress("read clips", i + 1, index.clips.len());
    }
    Ok(clips)
}
