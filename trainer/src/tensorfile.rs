//! Reading and writing named host tensors as safetensors bytes (little-endian, row-major),
//! with a string metadata map — the one file format of checkpoints, shards and debug batches.

use std::collections::BTreeMap;

use safetensors::tensor::{Dtype, Metadata, SafeTensors, TensorView};

use crate::{Error, Result};

/// Values of one tensor.
#[derive(Clone, Debug, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    I32(Vec<i32>),
    U8(Vec<u8>),
    /// bf16 / f16 bit patterns (exported weights; read back as f32 by `hf::files`).
    BF16(Vec<u16>),
    F16(Vec<u16>),
}

impl Values {
    fn dtype(&self) -> Dtype {
        match self {
            Values::F32(_) => Dtype::F32,
            Values::I32(_) => Dtype::I32,
            Values::U8(_) => Dtype::U8,
            Values::BF16(_) => Dtype::BF16,
            Values::F16(_) => Dtype::F16,
        }
    }

    /// Size of the little-endian data in bytes.
    pub fn byte_len(&self) -> usize {
        match self {
            Values::F32(v) => 4 * v.len(),
            Values::I32(v) => 4 * v.len(),
            Values::U8(v) => v.len(),
            Values::BF16(v) | Values::F16(v) => 2 * v.len(),
        }
    }

    fn bytes(&self) -> Vec<u8> {
        match self {
            Values::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Values::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Values::U8(v) => v.clone(),
            Values::BF16(v) | Values::F16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

/// A named tensor to write.
#[derive(Clone, Debug, PartialEq)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub values: Values,
}

impl NamedTensor {
    pub fn f32(name: impl Into<String>, shape: Vec<usize>, v: Vec<f32>) -> Self {
        NamedTensor { name: name.into(), shape, values: Values::F32(v) }
    }
    pub fn i32(name: impl Into<String>, shape: Vec<usize>, v: Vec<i32>) -> Self {
        NamedTensor { name: name.into(), shape, values: Values::I32(v) }
    }
    pub fn u8(name: impl Into<String>, shape: Vec<usize>, v: Vec<u8>) -> Self {
        NamedTensor { name: name.into(), shape, values: Values::U8(v) }
    }
}

/// Serialise tensors and metadata to safetensors bytes.
///
/// Written by hand rather than with `safetensors::serialize`, whose metadata is a `HashMap` and so
/// comes out in a different order in every process: checkpoint bytes (and their checksums) must
/// be a function of their contents alone. The layout is the safetensors one — u64 LE header
/// length, a JSON header (`__metadata__`, then tensors in name order with dtype, shape and
/// data_offsets), space-padded to 8 bytes, then the concatenated little-endian data.
pub fn write_tensors(tensors: &[NamedTensor], metadata: &BTreeMap<String, String>) -> Result<Vec<u8>> {
    let mut sorted: Vec<&NamedTensor> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.name.cmp(&b.name));
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        let meta: serde_json::Map<String, serde_json::Value> =
            metadata.iter().map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone()))).collect();
        header.insert("__metadata__".to_string(), serde_json::Value::Object(meta));
    }
    let mut data = Vec::new();
    for t in sorted {
        let bytes = t.values.bytes();
        let numel: usize = t.shape.iter().product();
        let elem = match t.values.dtype() {
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::BF16 | Dtype::F16 => 2,
            _ => 1,
        };
        if bytes.len() != numel * elem {
            return Err(Error::format(&t.name, format!("{} bytes do not match shape {:?}", bytes.len(), t.shape)));
        }
        if header.contains_key(&t.name) {
            return Err(Error::format(&t.name, "duplicate tensor name"));
        }
        let dtype = match t.values.dtype() {
            Dtype::F32 => "F32",
            Dtype::I32 => "I32",
            Dtype::BF16 => "BF16",
            Dtype::F16 => "F16",
            _ => "U8",
        };
        header.insert(
            t.name.clone(),
            serde_json::json!({ "dtype": dtype, "shape": t.shape, "data_offsets": [data.len(), data.len() + bytes.len()] }),
        );
        data.extend_from_slice(&bytes);
    }
    // serde_json's Map keeps keys sorted unless `preserve_order` is on; put __metadata__ first
    // explicitly either way by writing it by hand.
    let mut text = String::from("{");
    let mut first = true;
    for (key, value) in
        header.iter().filter(|(k, _)| *k == "__metadata__").chain(header.iter().filter(|(k, _)| *k != "__metadata__"))
    {
        if !first {
            text.push(',');
        }
        first = false;
        text.push_str(&serde_json::to_string(key).map_err(|e| Error::Invalid(e.to_string()))?);
        text.push(':');
        text.push_str(&serde_json::to_string(value).map_err(|e| Error::Invalid(e.to_string()))?);
    }
    text.push('}');
    while text.len() % 8 != 0 {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + data.len());
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&data);
    Ok(out)
}

/// A safetensors file's header without its data, for a reader that fetches only the first bytes
/// of a large file: the length in the first 8 bytes ([`TensorHeader::json_len`]), then that
/// much JSON ([`TensorHeader::parse`]).
pub struct TensorHeader {
    /// Every tensor's name and element count.
    pub tensors: Vec<(String, usize)>,
    pub metadata: BTreeMap<String, String>,
}

impl TensorHeader {
    /// Bytes of JSON after the 8-byte length, from a file's first 8 bytes.
    pub fn json_len(first: &[u8], location: &str) -> Result<u64> {
        let len: [u8; 8] =
            first.try_into().map_err(|_| Error::format(location, "safetensors header: shorter than 8 bytes"))?;
        Ok(u64::from_le_bytes(len))
    }

    /// The header from its JSON (the bytes after the length).
    pub fn parse(json: &[u8], location: &str) -> Result<Self> {
        let meta: Metadata = serde_json::from_slice(json)
            .map_err(|e| Error::format(location, format!("bad safetensors header: {e}")))?;
        let tensors = meta.tensors().into_iter().map(|(name, info)| (name, info.shape.iter().product())).collect();
        let metadata = meta.metadata().clone().unwrap_or_default().into_iter().collect();
        Ok(TensorHeader { tensors, metadata })
    }
}

/// A parsed safetensors file; `location` names it in every error.
pub struct TensorFile<'a> {
    location: String,
    file: SafeTensors<'a>,
    metadata: BTreeMap<String, String>,
}

impl<'a> TensorFile<'a> {
    pub fn parse(bytes: &'a [u8], location: &str) -> Result<Self> {
        let file = SafeTensors::deserialize(bytes)
            .map_err(|e| Error::format(location, format!("not a safetensors file: {e}")))?;
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::format(location, format!("bad safetensors header: {e}")))?;
        let metadata = meta.metadata().clone().unwrap_or_default().into_iter().collect();
        Ok(TensorFile { location: location.to_string(), file, metadata })
    }

    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// A required metadata entry.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| Error::format(&self.location, format!("metadata has no `{key}` entry")))
    }

    pub fn names(&self) -> Vec<String> {
        let mut n: Vec<String> = self.file.names().into_iter().map(str::to_string).collect();
        n.sort();
        n
    }

    pub fn contains(&self, name: &str) -> bool {
        self.file.tensor(name).is_ok()
    }

    fn view(&self, name: &str, dtype: Dtype) -> Result<TensorView<'a>> {
        let view =
            self.file.tensor(name).map_err(|_| Error::format(&self.location, format!("missing tensor `{name}`")))?;
        if view.dtype() != dtype {
            return Err(Error::format(
                &self.location,
                format!("tensor `{name}` has dtype {:?}, expected {dtype:?}", view.dtype()),
            ));
        }
        Ok(view)
    }

    /// An F32 tensor: (shape, values).
    pub fn f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let v = self.view(name, Dtype::F32)?;
        let data = v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok((v.shape().to_vec(), data))
    }

    /// An I32 tensor: (shape, values).
    pub fn i32(&self, name: &str) -> Result<(Vec<usize>, Vec<i32>)> {
        let v = self.view(name, Dtype::I32)?;
        let data = v.data().chunks_exact(4).map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok((v.shape().to_vec(), data))
    }

    /// A U8 tensor: (shape, values).
    pub fn u8(&self, name: &str) -> Result<(Vec<usize>, Vec<u8>)> {
        let v = self.view(name, Dtype::U8)?;
        Ok((v.shape().to_vec(), v.data().to_vec()))
    }

    /// A tensor whose shape must be exactly `shape`.
    pub fn f32_shaped(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let (s, v) = self.f32(name)?;
        self.check_shape(name, &s, shape)?;
        Ok(v)
    }

    pub fn check_shape(&self, name: &str, got: &[usize], want: &[usize]) -> Result<()> {
        if got != want {
            return Err(Error::format(&self.location, format!("tensor `{name}` has shape {got:?}, expected {want:?}")));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_depend_only_on_contents() {
        let meta = BTreeMap::from([("b".to_string(), "2".to_string()), ("a".to_string(), "1".to_string())]);
        let t = [NamedTensor::f32("y", vec![1], vec![1.0]), NamedTensor::f32("x", vec![2], vec![2.0, 3.0])];
        let one = write_tensors(&t, &meta).unwrap();
        let two = write_tensors(&[t[1].clone(), t[0].clone()], &meta).unwrap();
        assert_eq!(one, two);
        // And the reference reader accepts it.
        let f = TensorFile::parse(&one, "mem").unwrap();
        assert_eq!(f.meta("a").unwrap(), "1");
        assert_eq!(f.f32("x").unwrap().1, vec![2.0, 3.0]);
    }

    #[test]
    fn tensors_and_metadata_round_trip_and_errors_name_the_tensor() {
        let meta = BTreeMap::from([("format".to_string(), "x".to_string())]);
        let bytes = write_tensors(
            &[
                NamedTensor::f32("a", vec![2, 2], vec![1.0, 2.0, 3.0, -4.5]),
                NamedTensor::i32("b", vec![3], vec![-1, 0, 7]),
                NamedTensor::u8("c", vec![1], vec![9]),
            ],
            &meta,
        )
        .unwrap();
        let f = TensorFile::parse(&bytes, "t.safetensors").unwrap();
        assert_eq!(f.meta("format").unwrap(), "x");
        assert_eq!(f.f32("a").unwrap(), (vec![2, 2], vec![1.0, 2.0, 3.0, -4.5]));
        assert_eq!(f.i32("b").unwrap().1, vec![-1, 0, 7]);
        assert_eq!(f.u8("c").unwrap().1, vec![9]);
        let e = f.f32("b").unwrap_err().to_string();
        assert!(e.contains("t.safetensors") && e.contains("`b`"), "{e}");
        let e = f.f32("zzz").unwrap_err().to_string();
        assert!(e.contains("zzz"), "{e}");
        assert!(f.meta("nope").is_err());
    }
}
