//! The sweep file (`configs/ablation-tiny.toml`): two job configs (a pre-training and the
//! co-fine-tuning that starts from it), the seeds, the corruptions to evaluate under, and the
//! variants, each a list of `--set` overrides of either job.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::config::JobConfig;
use crate::sim::corrupt::Corruption;
use crate::{Error, Result};

/// The whole sweep file.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    pub sweep: SweepSection,
    #[serde(rename = "variant")]
    pub variants: Vec<Variant>,
}

/// `[sweep]`: what every cell shares.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSection {
    /// Names the cells' jobs (`<name>-<variant>-s<seed>-pretrain`, …).
    pub name: String,
    /// Where the cells' checkpoints, metrics and results go (relative to the working directory).
    pub dir: String,
    /// The pre-training job config, relative to the sweep file.
    pub pretrain: String,
    /// The co-fine-tuning job config (its `init.url` is set to the cell's pre-training), relative
    /// to the sweep file.
    pub cofinetune: String,
    /// One cell per variant and seed (`job.seed` of both jobs).
    pub seeds: Vec<u64>,
    /// Every cell's policy is also evaluated on these corrupted scenes (fog, rain, dark, blur).
    #[serde(default)]
    pub corruptions: Vec<String>,
    /// Overrides of every cell's pre-training / co-fine-tuning (e.g. shorter runs).
    #[serde(default)]
    pub pretrain_set: Vec<String>,
    #[serde(default)]
    pub cofinetune_set: Vec<String>,
}

/// `[[variant]]`: one row of the table.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    /// Short name (cell and job names): letters, digits, `-` and `_`.
    pub name: String,
    /// What the row is, for the table.
    #[serde(default)]
    pub label: String,
    /// Overrides of this variant's pre-training, after `[sweep].pretrain_set`.
    #[serde(default)]
    pub pretrain: Vec<String>,
    /// Overrides of this variant's co-fine-tuning, after `[sweep].cofinetune_set`.
    #[serde(default)]
    pub cofinetune: Vec<String>,
}

/// A parsed, checked sweep: the job configs' texts and where they came from.
#[derive(Clone, Debug)]
pub struct Sweep {
    pub file: SweepFile,
    pub location: String,
    pub pretrain: (String, PathBuf),
    pub cofinetune: (String, PathBuf),
    pub corruptions: Vec<(String, Corruption)>,
}

/// One (variant, seed) cell.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    pub variant: usize,
    pub seed: u64,
    /// `<variant>-s<seed>`.
    pub name: String,
}

impl Sweep {
    /// Read and check the sweep file at `path` and the two job configs it names.
    pub fn open(path: &Path) -> Result<Sweep> {
        let location = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Sweep::parse(&text, &location, path.parent().unwrap_or(Path::new(".")))
    }

    /// The same from the file's text; job config paths are relative to `base`.
    pub fn parse(text: &str, location: &str, base: &Path) -> Result<Sweep> {
        let file: SweepFile = toml::from_str(text).map_err(|e| Error::format(location, e.to_string()))?;
        let field = |f: &str, m: String| Error::format(location, format!("{f} {m}"));
        let s = &file.sweep;
        check_name(&s.name).map_err(|m| field("sweep.name", m))?;
        if s.dir.is_empty() {
            return Err(field("sweep.dir", "is empty".into()));
        }
        if s.seeds.is_empty() {
            return Err(field("sweep.seeds", "is empty: list at least one seed".into()));
        }
        if let Some(seed) = s.seeds.iter().enumerate().find_map(|(i, x)| s.seeds[..i].contains(x).then_some(x)) {
            return Err(field("sweep.seeds", format!("lists {seed} twice")));
        }
        if file.variants.is_empty() {
            return Err(field("[[variant]]", "none: a sweep needs at least one variant".into()));
        }
        for (i, v) in file.variants.iter().enumerate() {
            check_name(&v.name).map_err(|m| field(&format!("variant[{i}].name"), m))?;
            if file.variants[..i].iter().any(|o| o.name == v.name) {
                return Err(field(&format!("variant[{i}].name"), format!("{:?} is used twice", v.name)));
            }
        }
        let corruptions = s
            .corruptions
            .iter()
            .map(|c| {
                c.parse()
                    .map(|k| (c.clone(), k))
                    .map_err(|_| field("sweep.corruptions", format!("{c:?}: expected fog, rain, dark or blur")))
            })
            .collect::<Result<Vec<_>>>()?;
        let read = |f: &str, p: &str| -> Result<(String, PathBuf)> {
            let path = base.join(p);
            let text = std::fs::read_to_string(&path)
                .map_err(|e| field(&format!("sweep.{f}"), format!("= {p:?}: cannot read {}: {e}", path.display())))?;
            Ok((text, path))
        };
        let sweep = Sweep {
            pretrain: read("pretrain", &s.pretrain)?,
            cofinetune: read("cofinetune", &s.cofinetune)?,
            corruptions,
            location: location.to_string(),
            file,
        };
        // Every cell's configs must parse and validate before the first one trains for minutes.
        for cell in sweep.cells() {
            let pretrain = sweep.pretrain_config(&cell)?;
            let cofinetune = sweep.cofinetune_config(&cell, "")?;
            if pretrain.job.stage != crate::config::Stage::Pretrain {
                return Err(field(
                    "sweep.pretrain",
                    format!("= {:?} is not a pre-training job", sweep.file.sweep.pretrain),
                ));
            }
            if cofinetune.job.stage != crate::config::Stage::Cofinetune {
                return Err(field(
                    "sweep.cofinetune",
                    format!("= {:?} is not a co-fine-tuning job", sweep.file.sweep.cofinetune),
                ));
            }
            if pretrain.data.url != cofinetune.data.url {
                return Err(field(
                    "sweep.cofinetune",
                    format!(
                        "reads data.url {:?} but the pre-training reads {:?}: the cells need one dataset",
                        cofinetune.data.url, pretrain.data.url
                    ),
                ));
            }
        }
        Ok(sweep)
    }

    /// Every cell, seed by seed (so a partial sweep has whole rows of the first seeds).
    pub fn cells(&self) -> Vec<Cell> {
        let mut out = Vec::new();
        for &seed in &self.file.sweep.seeds {
            for (variant, v) in self.file.variants.iter().enumerate() {
                out.push(Cell { variant, seed, name: format!("{}-s{seed}", v.name) });
            }
        }
        out
    }

    /// Where the sweep's files go.
    pub fn dir(&self) -> PathBuf {
        PathBuf::from(&self.file.sweep.dir)
    }

    /// The job name of `cell`'s `stage` ("pretrain" or "cofinetune").
    pub fn job_name(&self, cell: &Cell, stage: &str) -> String {
        format!("{}-{}-{stage}", self.file.sweep.name, cell.name)
    }

    /// The pre-training config of `cell`: the file, `[sweep].pretrain_set`, the variant's
    /// overrides, then the cell's name, seed and locations.
    pub fn pretrain_config(&self, cell: &Cell) -> Result<JobConfig> {
        let v = &self.file.variants[cell.variant];
        let sets =
            [self.file.sweep.pretrain_set.clone(), v.pretrain.clone(), self.cell_sets(cell, "pretrain")].concat();
        self.config(&self.pretrain, &sets, cell, "pretrain")
    }

    /// The co-fine-tuning config of `cell`, starting from the pre-training checkpoint `init`.
    pub fn cofinetune_config(&self, cell: &Cell, init: &str) -> Result<JobConfig> {
        let v = &self.file.variants[cell.variant];
        let mut sets =
            [self.file.sweep.cofinetune_set.clone(), v.cofinetune.clone(), self.cell_sets(cell, "cofinetune")].concat();
        sets.push(format!("init.url={}", toml_string(init)));
        self.config(&self.cofinetune, &sets, cell, "cofinetune")
    }

    fn config(&self, (text, path): &(String, PathBuf), sets: &[String], cell: &Cell, stage: &str) -> Result<JobConfig> {
        JobConfig::from_toml_with_overrides(text, &path.display().to_string(), sets)
            .map_err(|e| Error::Invalid(format!("{}: cell {} ({stage}): {e}", self.location, cell.name)))
    }

    fn cell_sets(&self, cell: &Cell, stage: &str) -> Vec<String> {
        let dir = self.dir();
        vec![
            format!("job.name={}", toml_string(&self.job_name(cell, stage))),
            format!("job.seed={}", cell.seed),
            format!("job.run_dir={}", toml_string(&dir.join("runs").display().to_string())),
            format!("checkpoint.url={}", toml_string(&dir.join("checkpoints").display().to_string())),
        ]
    }
}

/// A name usable in job names and file names.
fn check_name(name: &str) -> std::result::Result<(), String> {
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        return Err(format!("{name:?}: use letters, digits, '-' and '_'"));
    }
    Ok(())
}

/// `s` as a TOML string value (for `--set` overrides).
fn toml_string(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    const JOBS: &str = "../configs";

    fn sweep_text(extra: &str) -> String {
        format!(
            r#"[sweep]
name = "t"
dir = "/tmp/never-written"
pretrain = "tiny-cpu-pretrain-192.toml"
cofinetune = "tiny-cpu-cofinetune.toml"
seeds = [3, 4]
corruptions = ["fog"]
pretrain_set = ["train.steps=7"]
{extra}
[[variant]]
name = "hybrid"
[[variant]]
name = "wam"
pretrain = ["loss.lambda_latent=0", "pretrain.query_token=false"]
"#
        )
    }

    fn parse(text: &str) -> Result<Sweep> {
        Sweep::parse(text, "sweep.toml", &Path::new(env!("CARGO_MANIFEST_DIR")).join(JOBS))
    }

    #[test]
    fn cells_go_seed_by_seed_and_carry_their_variant_and_seed() {
        let sweep = parse(&sweep_text("")).unwrap();
        let names: Vec<String> = sweep.cells().iter().map(|c| c.name.clone()).collect();
        assert_eq!(names, ["hybrid-s3", "wam-s3", "hybrid-s4", "wam-s4"]);
        let wam = &sweep.cells()[1];
        let pre = sweep.pretrain_config(wam).unwrap();
        assert_eq!((pre.job.seed, pre.train.steps, pre.loss.lambda_latent), (3, 7, 0.0));
        assert!(!pre.pretrain.query_token && pre.pretrain.future_vision);
        assert_eq!(pre.job.name, "t-wam-s3-pretrain");
        assert_eq!(pre.checkpoint.url, "/tmp/never-written/checkpoints");
        let co = sweep.cofinetune_config(wam, "/x/step-000000007").unwrap();
        assert_eq!(
            (co.job.seed, co.init.url.as_str(), co.job.name.as_str()),
            (3, "/x/step-000000007", "t-wam-s3-cofinetune")
        );
        // The co-fine-tuning is the same for every variant.
        let hybrid = sweep.cofinetune_config(&sweep.cells()[0], "/x/step-000000007").unwrap();
        assert_eq!(hybrid.cofinetune, co.cofinetune);
    }

    #[test]
    fn bad_sweeps_are_refused_naming_the_field() {
        let err = |extra: &str, text: Option<String>| {
            parse(&text.unwrap_or_else(|| sweep_text(extra))).unwrap_err().to_string()
        };
        let e = err("", Some(sweep_text("").replace("[3, 4]", "[3, 3]")));
        assert!(e.contains("sweep.seeds lists 3 twice"), "{e}");
        let e = err("", Some(sweep_text("").replace("\"fog\"", "\"snow\"")));
        assert!(e.contains("sweep.corruptions") && e.contains("snow"), "{e}");
        let e = err("", Some(sweep_text("").replace("name = \"wam\"", "name = \"hybrid\"")));
        assert!(e.contains("variant[1].name"), "{e}");
        let e = err("", Some(sweep_text("").replace("tiny-cpu-cofinetune.toml", "missing.toml")));
        assert!(e.contains("sweep.cofinetune") && e.contains("missing.toml"), "{e}");
        // A variant override that the job config refuses names the cell.
        let e = err("", Some(sweep_text("").replace("\"loss.lambda_latent=0\", ", "")));
        assert!(e.contains("cell wam-s3") && e.contains("loss.lambda_latent"), "{e}");
        let e = err(
            "",
            Some(sweep_text("").replace("pretrain = \"tiny-cpu-pretrain-192.toml\"", "pretrain = \"tiny-cpu.toml\"")),
        );
        assert!(e.contains("data.url"), "{e}");
        let e = err("bogus = 1", None);
        assert!(e.contains("bogus"), "{e}");
    }
}
