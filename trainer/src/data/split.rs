//! Which samples a job trains on and which it holds out (the samples of the last
//! `data.holdout_clips` clips), and the check that a dataset is the one the config describes.

use super::shards::TokenDataset;
use crate::config::JobConfig;
use crate::tokenize::vocab::VocabLayout;
use crate::{Error, Result};

/// The dataset indices training draws from: all but the samples of the last
/// `data.holdout_clips` clips.
pub fn training_indices(cfg: &JobConfig, dataset: &TokenDataset) -> Result<Vec<usize>> {
    split_holdout(cfg, dataset).map(|(train, _)| train)
}

/// (training, held-out) dataset indices by `data.holdout_clips`: the samples of the dataset's
/// last clips are held out. The clip count is the dataset's own (its samples know their clip),
/// and a `data.num_clips` that disagrees is refused: it would say the data is another one (a
/// converted dataset of 64 clips once had clips 40–63 "held out" by the default 48).
pub fn split_holdout(cfg: &JobConfig, dataset: &TokenDataset) -> Result<(Vec<usize>, Vec<usize>)> {
    let holdout = cfg.data.holdout_clips;
    if holdout == 0 {
        return Ok(((0..dataset.len()).collect(), Vec::new()));
    }
    let mut clips = Vec::with_capacity(dataset.len());
    for i in 0..dataset.len() {
        let (clip, _) = dataset.get(i)?.origin.ok_or_else(|| {
            Error::config(
                "data.holdout_clips",
                format!(
                    "needs samples that know their clip, but {} predates that; re-tokenize",
                    dataset.storage().url()
                ),
            )
        })?;
        clips.push(clip);
    }
    let count = clips.iter().max().map_or(0, |&c| c as usize + 1);
    if count != cfg.data.num_clips {
        return Err(Error::config(
            "data.num_clips",
            format!(
                "is {}, but {} holds samples of {count} clips: set data.num_clips = {count} (the held-out clips are the last data.holdout_clips of them)",
                cfg.data.num_clips,
                dataset.storage().url()
            ),
        ));
    }
    let first_held = count.saturating_sub(holdout) as u32;
    let (mut train, mut held) = (Vec::new(), Vec::new());
    for (i, &clip) in clips.iter().enumerate() {
        if clip >= first_held { held.push(i) } else { train.push(i) }
    }
    if train.is_empty() || held.is_empty() {
        return Err(Error::config(
            "data.holdout_clips",
            format!("({holdout}) leaves {} training and {} held-out samples", train.len(), held.len()),
        ));
    }
    Ok((train, held))
}

/// The dataset must match the config's sequence length, latent shape and vocabulary.
pub fn check_dataset(cfg: &JobConfig, dataset: &TokenDataset) -> Result<VocabLayout> {
    let index = &dataset.index;
    let layout = cfg.tokens.layout();
    let url = dataset.storage().url();
    if index.seq_len != cfg.data.seq_len {
        return Err(Error::config(
            "data.seq_len",
            format!("is {}, but {url} holds sequences of {} tokens", cfg.data.seq_len, index.seq_len),
        ));
    }
    if index.latent_shape != cfg.data.latent_shape() {
        return Err(Error::config(
            "data.latent_channels",
            format!(
                "and the image size give z2 shape {:?}, but {url} holds {:?}",
                cfg.data.latent_shape(),
                index.latent_shape
            ),
        ));
    }
    if index.vocab != layout {
        return Err(Error::config(
            "tokens",
            format!("describe vocabulary {layout:?}, but {url} was tokenized with {:?}", index.vocab),
        ));
    }
    // The same ranges filled by another language tokenizer would train on ids that mean other
    // words.
    let theirs = super::pipeline::dataset_language_tokenizer(dataset.storage())?;
    if theirs != super::pipeline::configured_language_tokenizer(cfg)? {
        return Err(Error::config(
            "tokens.language_tokenizer",
            format!(
                "is {:?}, but {url} was tokenized with {}; re-tokenize it (`hyworld data tokenize --set data.url=NEW`)",
                cfg.tokens.language_tokenizer,
                if theirs.is_some() {
                    "another tokenizer.json (the one its tokenizer.json holds)"
                } else {
                    "the word list"
                }
            ),
        ));
    }
    Ok(layout)
}

/// `scenes` when given (each checked against the dataset), else the held-out clips' samples.
pub fn scenes_or_held_out(cfg: &JobConfig, dataset: &TokenDataset, scenes: &[usize]) -> Result<Vec<usize>> {
    if let Some(bad) = scenes.iter().find(|&&i| i >= dataset.len()) {
        return Err(Error::Invalid(format!("--scene {bad}: the dataset has {} samples", dataset.len())));
    }
    if !scenes.is_empty() {
        return Ok(scenes.to_vec());
    }
    let (_, held) = split_holdout(cfg, dataset)?;
    if held.is_empty() {
        return Err(Error::Invalid(
            "the checkpoint's job holds out no clips (data.holdout_clips = 0): name scenes with --scene I".into(),
        ));
    }
    Ok(held)
}
