//! Hugging Face model directories on any storage: safetensors files read tensor by tensor with
//! ranged reads (the header first, then only the byte ranges of the tensors asked for — an 8 B
//! model's vision tower or optimizer never crosses the network), the shard index
//! `model.safetensors.index.json`, and writing a directory as sharded files plus that index.

use std::collections::BTreeMap;

use crate::model::params::HostTensor;
use crate::storage::Storage;
use crate::tensorfile::{NamedTensor, write_tensors};
use crate::{Error, Result};

pub const CONFIG_FILE: &str = "config.json";
pub const INDEX_FILE: &str = "model.safetensors.index.json";
pub const SINGLE_FILE: &str = "model.safetensors";
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// The safetensors format's own bound on the JSON header.
const MAX_HEADER_BYTES: u64 = 100 << 20;

/// Element types weights may have on disk; all are read as f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DiskDtype {
    F32,
    F16,
    BF16,
}

impl DiskDtype {
    fn parse(name: &str) -> Option<Self> {
        match name {
            "F32" => Some(DiskDtype::F32),
            "F16" => Some(DiskDtype::F16),
            "BF16" => Some(DiskDtype::BF16),
            _ => None,
        }
    }

    pub fn bytes(self) -> usize {
        match self {
            DiskDtype::F32 => 4,
            DiskDtype::F16 | DiskDtype::BF16 => 2,
        }
    }

    fn decode(self, bytes: &[u8]) -> Vec<f32> {
        match self {
            DiskDtype::F32 => bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
            DiskDtype::F16 => bytes.chunks_exact(2).map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
            DiskDtype::BF16 => {
                bytes.chunks_exact(2).map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32()).collect()
            }
        }
    }
}

/// Where one tensor's bytes are in its file.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorEntry {
    /// `None` for dtypes weights cannot have (integers, f64, …): named when asked for.
    pub dtype: Option<DiskDtype>,
    pub dtype_name: String,
    pub shape: Vec<usize>,
    /// Absolute byte range in the file.
    pub start: u64,
    pub end: u64,
}

/// A safetensors file whose header has been read and checked; tensors are fetched on demand.
pub struct LazyTensorFile {
    storage: Storage,
    name: String,
    pub tensors: BTreeMap<String, TensorEntry>,
    pub metadata: BTreeMap<String, String>,
}

impl LazyTensorFile {
    /// Read and check the header of `name` under `storage`: every tensor's byte range lies in
    /// the file and matches its shape and dtype, so a later read cannot run past the end.
    pub fn open(storage: &Storage, name: &str) -> Result<Self> {
        let location = storage.url_of(name);
        let size = storage.size(name)?;
        if size < 8 {
            return Err(Error::format(&location, format!("{size} bytes: too short for a safetensors file")));
        }
        let n = u64::from_le_bytes(storage.get_range(name, 0..8)?.try_into().unwrap_or([0; 8]));
        if n > MAX_HEADER_BYTES || 8 + n > size {
            return Err(Error::format(&location, format!("header length {n} does not fit the {size}-byte file")));
        }
        let header = storage.get_range(name, 8..8 + n)?;
        let json: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&header)
            .map_err(|e| Error::format(&location, format!("not a safetensors header: {e}")))?;
        let data_start = 8 + n;
        let mut tensors = BTreeMap::new();
        let mut metadata = BTreeMap::new();
        for (key, value) in json {
            if key == "__metadata__" {
                if let Some(map) = value.as_object() {
                    for (k, v) in map {
                        metadata.insert(k.clone(), v.as_str().unwrap_or_default().to_string());
                    }
                }
                continue;
            }
            let bad = |what: &str| Error::format(&location, format!("tensor `{key}`: {what}"));
            let dtype_name = value["dtype"].as_str().ok_or_else(|| bad("no dtype"))?.to_string();
            let shape: Vec<usize> = value["shape"]
                .as_array()
                .ok_or_else(|| bad("no shape"))?
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize).ok_or_else(|| bad("a dimension is not a count")))
                .collect::<Result<_>>()?;
            let offsets = value["data_offsets"].as_array().ok_or_else(|| bad("no data_offsets"))?;
            let (a, b) = match offsets.as_slice() {
                [a, b] => (a.as_u64().ok_or_else(|| bad("bad offset"))?, b.as_u64().ok_or_else(|| bad("bad offset"))?),
                _ => return Err(bad("data_offsets is not [begin, end]")),
            };
            let dtype = DiskDtype::parse(&dtype_name);
            let elem = dtype.map_or_else(|| elem_bytes(&dtype_name), |d| Some(d.bytes()));
            let numel =
                shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)).ok_or_else(|| bad("shape overflows"))?;
            if b < a || data_start.checked_add(b).is_none_or(|end| end > size) {
                return Err(bad(&format!("bytes {a}..{b} lie outside the file's {} data bytes", size - data_start)));
            }
            if let Some(elem) = elem
                && (b - a) as u128 != numel as u128 * elem as u128
            {
                return Err(bad(&format!("{} bytes do not hold shape {shape:?} of {dtype_name}", b - a)));
            }
            tensors.insert(key, TensorEntry { dtype, dtype_name, shape, start: data_start + a, end: data_start + b });
        }
        Ok(LazyTensorFile { storage: storage.clone(), name: name.to_string(), tensors, metadata })
    }

    pub fn location(&self) -> String {
        self.storage.url_of(&self.name)
    }

    /// One tensor as f32 (file layout), read by itself.
    pub fn read(&self, tensor: &str) -> Result<HostTensor> {
        let entry =
            self.tensors.get(tensor).ok_or_else(|| Error::format(self.location(), format!("no tensor `{tensor}`")))?;
        let dtype = entry.dtype.ok_or_else(|| {
            Error::format(
                self.location(),
                format!("tensor `{tensor}` has dtype {}; weights must be F32, F16 or BF16", entry.dtype_name),
            )
        })?;
        let bytes = self.storage.get_range(&self.name, entry.start..entry.end)?;
        Ok(HostTensor { name: tensor.to_string(), shape: entry.shape.clone(), data: dtype.decode(&bytes) })
    }
}

fn elem_bytes(dtype: &str) -> Option<usize> {
    match dtype {
        "F64" | "I64" | "U64" => Some(8),
        "I32" | "U32" => Some(4),
        "I16" | "U16" => Some(2),
        "I8" | "U8" | "BOOL" | "F8_E4M3" | "F8_E5M2" => Some(1),
        _ => None,
    }
}

/// An HF model directory's weights: which file holds each tensor, and the files' headers.
pub struct WeightFiles {
    storage: Storage,
    files: BTreeMap<String, LazyTensorFile>,
    /// Tensor name → file name.
    pub weight_map: BTreeMap<String, String>,
}

impl WeightFiles {
    /// The shards `model.safetensors.index.json` lists (each must be there and hold the tensors
    /// the index puts in it), or the one `model.safetensors`.
    pub fn open(storage: &Storage) -> Result<Self> {
        let mut files = BTreeMap::new();
        let mut weight_map = BTreeMap::new();
        if storage.exists(INDEX_FILE)? {
            let location = storage.url_of(INDEX_FILE);
            let index: serde_json::Value = serde_json::from_slice(&storage.get(INDEX_FILE)?)
                .map_err(|e| Error::format(&location, format!("not JSON: {e}")))?;
            let map =
                index["weight_map"].as_object().ok_or_else(|| Error::format(&location, "no `weight_map` object"))?;
            for (tensor, file) in map {
                let file =
                    file.as_str().filter(|f| !f.is_empty() && !f.contains("..") && !f.starts_with('/')).ok_or_else(
                        || Error::format(&location, format!("`{tensor}`: not a file name in this directory")),
                    )?;
                weight_map.insert(tensor.clone(), file.to_string());
            }
            for file in weight_map.values() {
                if files.contains_key(file) {
                    continue;
                }
                if !storage.exists(file)? {
                    let first = weight_map.iter().find(|(_, f)| *f == file).map(|(t, _)| t.as_str()).unwrap_or("");
                    return Err(Error::format(
                        storage.url_of(file),
                        format!("listed in {INDEX_FILE} (for `{first}` and others) but not there"),
                    ));
                }
                files.insert(file.clone(), LazyTensorFile::open(storage, file)?);
            }
            for (tensor, file) in &weight_map {
                if !files[file].tensors.contains_key(tensor) {
                    return Err(Error::format(
                        storage.url_of(file),
                        format!("{INDEX_FILE} puts `{tensor}` here but the file has no such tensor"),
                    ));
                }
            }
        } else if storage.exists(SINGLE_FILE)? {
            let file = LazyTensorFile::open(storage, SINGLE_FILE)?;
            for tensor in file.tensors.keys() {
                weight_map.insert(tensor.clone(), SINGLE_FILE.to_string());
            }
            files.insert(SINGLE_FILE.to_string(), file);
        } else {
            return Err(Error::format(storage.url(), format!("neither {INDEX_FILE} nor {SINGLE_FILE} is there")));
        }
        Ok(WeightFiles { storage: storage.clone(), files, weight_map })
    }

    pub fn url(&self) -> &str {
        self.storage.url()
    }

    /// Header entry of a tensor (shape and dtype without reading it).
    pub fn entry(&self, tensor: &str) -> Option<&TensorEntry> {
        self.files.get(self.weight_map.get(tensor)?)?.tensors.get(tensor)
    }

    /// URL of the file holding `tensor`.
    pub fn location_of(&self, tensor: &str) -> String {
        self.weight_map.get(tensor).map_or_else(|| self.storage.url().to_string(), |f| self.storage.url_of(f))
    }

    /// Read one tensor (f32, file layout).
    pub fn read(&self, tensor: &str) -> Result<HostTensor> {
        let file = self
            .weight_map
            .get(tensor)
            .ok_or_else(|| Error::format(self.storage.url(), format!("no tensor `{tensor}` in the model's files")))?;
        self.files[file].read(tensor)
    }
}

/// Write `tensors` under `out` as `model-0000i-of-0000n.safetensors` files of at most
/// `max_shard_bytes` each (a larger tensor gets a file alone), tensors in name order, plus
/// `model.safetensors.index.json`. Each file's metadata says `format: pt`, which transformers
/// requires. Returns the file names written.
pub fn write_shards(out: &Storage, tensors: Vec<NamedTensor>, max_shard_bytes: u64) -> Result<Vec<String>> {
    let mut tensors = tensors;
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    let mut groups: Vec<Vec<NamedTensor>> = Vec::new();
    let mut current_bytes = 0u64;
    let mut total = 0u64;
    for t in tensors {
        let bytes = t.values.byte_len() as u64;
        total += bytes;
        if groups.is_empty() || (current_bytes > 0 && current_bytes + bytes > max_shard_bytes) {
            groups.push(Vec::new());
            current_bytes = 0;
        }
        current_bytes += bytes;
        if let Some(g) = groups.last_mut() {
            g.push(t);
        }
    }
    let n = groups.len();
    let meta = BTreeMap::from([("format".to_string(), "pt".to_string())]);
    let mut weight_map = serde_json::Map::new();
    let mut names = Vec::with_capacity(n + 1);
    for (i, group) in groups.into_iter().enumerate() {
        let file = format!("model-{:05}-of-{n:05}.safetensors", i + 1);
        for t in &group {
            weight_map.insert(t.name.clone(), serde_json::Value::String(file.clone()));
        }
        out.put_large(&file, write_tensors(&group, &meta)?)?;
        names.push(file);
    }
    let index = serde_json::json!({ "metadata": { "total_size": total }, "weight_map": weight_map });
    out.put(INDEX_FILE, serde_json::to_vec_pretty(&index).map_err(|e| Error::Invalid(e.to_string()))?)?;
    names.push(INDEX_FILE.to_string());
    Ok(names)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensorfile::Values;

    fn storage() -> (tempfile::TempDir, Storage) {
        let dir = tempfile::tempdir().unwrap();
        let s = Storage::open(dir.path().to_str().unwrap()).unwrap();
        (dir, s)
    }

    #[test]
    fn shards_round_trip_through_the_index_reading_each_tensor_alone_in_any_float_dtype() {
        let (_d, s) = storage();
        let a: Vec<f32> = (0..12).map(|i| i as f32 * 0.25 - 1.0).collect();
        let tensors = vec![
            NamedTensor::f32("a", vec![3, 4], a.clone()),
            NamedTensor { name: "b".into(), shape: vec![2], values: Values::BF16(vec![0x3f80, 0xc040]) },
            NamedTensor { name: "c".into(), shape: vec![2], values: Values::F16(vec![0x3c00, 0x3800]) },
        ];
        // 48 + 4 + 4 bytes with 50 per shard: two files.
        let names = write_shards(&s, tensors, 50).unwrap();
        assert_eq!(names, ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors", INDEX_FILE]);
        let files = WeightFiles::open(&s).unwrap();
        assert_eq!(files.weight_map["b"], "model-00002-of-00002.safetensors");
        assert_eq!(files.read("a").unwrap().data, a);
        assert_eq!(files.read("b").unwrap().data, vec![1.0, -3.0]);
        assert_eq!(files.read("c").unwrap().data, vec![1.0, 0.5]);
        assert!(files.read("zz").unwrap_err().to_string().contains("zz"));
    }

    #[test]
    fn a_missing_shard_or_a_tensor_outside_its_file_is_named() {
        let (_d, s) = storage();
        write_shards(
            &s,
            vec![NamedTensor::f32("x", vec![4], vec![1.0; 4]), NamedTensor::f32("y", vec![4], vec![2.0; 4])],
            16,
        )
        .unwrap();
        s.delete("model-00002-of-00002.safetensors").unwrap();
        let e = WeightFiles::open(&s).err().unwrap().to_string();
        assert!(e.contains("model-00002-of-00002.safetensors") && e.contains("`y`"), "{e}");

        // A header whose offsets claim more bytes than the file has.
        let (_d, s) = storage();
        let mut bytes = write_tensors(&[NamedTensor::f32("w", vec![2], vec![1.0, 2.0])], &BTreeMap::new()).unwrap();
        bytes.truncate(bytes.len() - 4);
        s.put(SINGLE_FILE, bytes).unwrap();
        let e = WeightFiles::open(&s).err().unwrap().to_string();
        assert!(e.contains(SINGLE_FILE) && e.contains("`w`") && e.contains("outside"), "{e}");
    }
}
