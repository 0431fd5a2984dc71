//! Hugging Face checkpoint directories: `config.json` parsing with errors that name the field,
//! and safetensors weights (single file or sharded through `model.safetensors.index.json`),
//! memory-mapped and copied name-for-name into a `VarStore`.

use crate::{ModelError, Result};
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

/// Reads and deserialises a JSON file; a missing or mistyped field is reported by its full path
/// (`text_config.hidden_size`).
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    parse_json(&read_text(path)?, path)
}

/// A text file's contents; the error names the file.
pub fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|source| ModelError::Io {
        path: path.to_owned(),
        source,
    })
}

/// As [`read_json`], from text already read (`path` is only used in messages).
pub fn parse_json<T: serde::de::DeserializeOwned>(text: &str, path: &Path) -> Result<T> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let field = match e.path().to_string() {
            root if root == "." => "(top level)".to_owned(),
            field => field,
        };
        let inner = e.into_inner();
        if inner.is_syntax() || inner.is_eof() {
            ModelError::Json {
                path: path.to_owned(),
                source: inner,
            }
        } else {
            ModelError::Config {
                path: path.to_owned(),
                field,
                message: inner.to_string(),
            }
        }
    })
}

/// The weight files of one checkpoint directory, memory-mapped.
pub struct Weights {
    dir: PathBuf,
    files: Vec<(PathBuf, memmap2::Mmap)>,
    index: HashMap<String, Entry>,
}

/// Where one tensor lives: file, dtype, shape and byte range inside the mapped file.
struct Entry {
    file: usize,
    dtype: Dtype,
    shape: Vec<i64>,
    bytes: std::ops::Range<usize>,
}

#[derive(serde::Deserialize)]
struct ShardIndex {
    weight_map: BTreeMap<String, String>,
}

impl Weights {
    /// Values over all tensors of the checkpoint (its parameter count).
    pub fn numel_total(&self) -> u64 {
        self.index
            .values()
            .map(|e| e.shape.iter().product::<i64>().max(0) as u64)
            .sum()
    }

    /// Opens `model.safetensors.index.json` (sharded) or `model.safetensors` in `dir`, or a
    /// single `.safetensors` file given directly.
    pub fn open(path: &Path) -> Result<Self> {
        let is_file = path.is_file() || path.extension().is_some_and(|e| e == "safetensors");
        let (dir, file_names): (PathBuf, Vec<String>) = if is_file {
            let dir = path.parent().unwrap_or(Path::new(".")).to_owned();
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            (dir, vec![name])
        } else {
            let index_path = path.join("model.safetensors.index.json");
            if index_path.is_file() {
                let index: ShardIndex = read_json(&index_path)?;
                let mut names: Vec<String> = index.weight_map.values().cloned().collect();
                names.sort();
                names.dedup();
                (path.to_owned(), names)
            } else if path.join("model.safetensors").is_file() {
                (path.to_owned(), vec!["model.safetensors".to_owned()])
            } else {
                return Err(ModelError::Io {
                    path: path.join("model.safetensors"),
                    source: std::io::Error::new(
                        std::io::ErrorKind::NotFound,
                        "no model.safetensors or model.safetensors.index.json in the checkpoint directory",
                    ),
                });
            }
        };
        let mut files = Vec::new();
        let mut index = HashMap::new();
        for name in file_names {
            let file_path = dir.join(&name);
            let file = std::fs::File::open(&file_path).map_err(|source| ModelError::Io {
                path: file_path.clone(),
                source,
            })?;
            // SAFETY: the map is read-only and lives as long as `Weights`; a checkpoint file
            // changed underneath a running process is outside what we can guard against.
            let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|source| ModelError::Io {
                path: file_path.clone(),
                source,
            })?;
            let st = SafeTensors::deserialize(&mmap).map_err(|e| ModelError::Safetensors {
                path: file_path.clone(),
                message: e.to_string(),
            })?;
            let base = mmap.as_ptr() as usize;
            for (key, view) in st.tensors() {
                let start = view.data().as_ptr() as usize - base;
                index.insert(
                    key,
                    Entry {
                        file: files.len(),
                        dtype: view.dtype(),
                        shape: view.shape().iter().map(|&d| d as i64).collect(),
                        bytes: start..start + view.data().len(),
                    },
                );
            }
            files.push((file_path, mmap));
        }
        Ok(Self { dir, files, index })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn contains(&self, key: &str) -> bool {
        self.index.contains_key(key)
    }

    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.index.keys().map(String::as_str)
    }

    /// The tensor stored under `key`, on the CPU in its stored dtype.
    pub fn tensor(&self, key: &str) -> Result<Tensor> {
        let entry = self
            .index
            .get(key)
            .ok_or_else(|| ModelError::MissingTensor {
                key: key.to_owned(),
                expected: vec![],
                dir: self.dir.clone(),
            })?;
        let (path, mmap) = &self.files[entry.file];
        let kind = kind_of(entry.dtype).ok_or_else(|| ModelError::UnsupportedDtype {
            key: key.to_owned(),
            file: path.clone(),
            dtype: format!("{:?}", entry.dtype),
        })?;
        let data = &mmap[entry.bytes.clone()];
        Ok(Tensor::f_from_data_size(data, &entry.shape, kind)?)
    }

    /// The stored shape of `key`, if present.
    pub fn shape(&self, key: &str) -> Option<&[i64]> {
        self.index.get(key).map(|e| e.shape.as_slice())
    }

    fn file_of(&self, key: &str) -> PathBuf {
        self.index
            .get(key)
            .map(|e| self.files[e.file].0.clone())
            .unwrap_or_else(|| self.dir.clone())
    }

    /// Copies every variable of `vs` whose name starts with `prefix` from the checkpoint,
    /// converting dtype and device. A variable `prefix + name` is looked up under `name`, then
    /// under each of `aliases(name)` (for checkpoints saved with an older key layout). Returns
    /// the checkpoint keys that were not used (e.g. a vision tower a text-only model ignores).
    pub fn load_into(
        &self,
        vs: &VarStore,
        prefix: &str,
        aliases: impl Fn(&str) -> Vec<String>,
    ) -> Result<Vec<String>> {
        let _no_grad = tch::no_grad_guard();
        let mut used = std::collections::HashSet::new();
        let mut variables: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter_map(|(name, t)| Some((name.strip_prefix(prefix)?.to_owned(), t)))
            .collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, mut var) in variables {
            let key = std::iter::once(name.clone())
                .chain(aliases(&name))
                .find(|k| self.contains(k))
                .ok_or_else(|| ModelError::MissingTensor {
                    key: name.clone(),
                    expected: var.size(),
                    dir: self.dir.clone(),
                })?;
            let found = self.shape(&key).unwrap_or_default().to_vec();
            if found != var.size() {
                return Err(ModelError::ShapeMismatch {
                    key: key.clone(),
                    file: self.file_of(&key),
                    expected: var.size(),
                    found,
                });
            }
            let stored = self.tensor(&key)?;
            let stored = stored.f_to_kind(var.kind())?.f_to_device(var.device())?;
            var.f_copy_(&stored)?;
            used.insert(key);
        }
        let mut unused: Vec<String> = self
            .keys()
            .filter(|k| !used.contains(*k))
            .map(str::to_owned)
            .collect();
        unused.sort();
        Ok(unused)
    }
}

fn kind_of(dtype: Dtype) -> Option<Kind> {
    Some(match dtype {
        Dtype::F32 => Kind::Float,
        Dtype::F16 => Kind::Half,
        Dtype::BF16 => Kind::BFloat16,
        Dtype::F64 => Kind::Double,
        Dtype::I64 => Kind::Int64,
        Dtype::I32 => Kind::Int,
        Dtype::I16 => Kind::Int16,
        Dtype::I8 => Kind::Int8,
        Dtype::U8 => Kind::Uint8,
        Dtype::BOOL => Kind::Bool,
        _ => return None,
    })
}

fn dtype_of(kind: Kind) -> Option<Dtype> {
    Some(match kind {
        Kind::Float => Dtype::F32,
        Kind::Half => Dtype::F16,
        Kind::BFloat16 => Dtype::BF16,
        Kind::Double => Dtype::F64,
        Kind::Int64 => Dtype::I64,
        Kind::Int => Dtype::I32,
        Kind::Int16 => Dtype::I16,
        Kind::Int8 => Dtype::I8,
        Kind::Uint8 => Dtype::U8,
        Kind::Bool => Dtype::BOOL,
        _ => return None,
    })
}

/// Writes named tensors as one safetensors file, through a temporary file renamed into place so
/// a crash never leaves a half-written file under the final name.
pub fn save_safetensors(
    path: &Path,
    tensors: &[(&str, &Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let views = tensors
        .iter()
        .map(|(name, t)| {
            let kind = t.f_kind()?;
            let dtype = dtype_of(kind).ok_or_else(|| ModelError::UnsupportedDtype {
                key: (*name).to_owned(),
                file: path.to_owned(),
                dtype: format!("{kind:?}"),
            })?;
            Ok(((*name).to_owned(), TensorBytes::new(t, dtype)?))
        })
        .collect::<Result<Vec<_>>>()?;
    // streamed tensor by tensor: a checkpoint never sits in memory a second time
    write_via_tmp(path, |tmp| {
        safetensors::serialize_to_file(views, metadata, tmp).map_err(|e| ModelError::Safetensors {
            path: path.to_owned(),
            message: e.to_string(),
        })
    })
}

/// One tensor's bytes for the safetensors writer: borrowed from a contiguous CPU tensor, or a
/// host copy made up front (a CUDA or strided tensor), so writing cannot fail half-way.
struct TensorBytes {
    tensor: Tensor,
    host: Option<Vec<u8>>,
    dtype: Dtype,
    shape: Vec<usize>,
    len: usize,
}

impl TensorBytes {
    fn new(t: &Tensor, dtype: Dtype) -> Result<Self> {
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        let len = t.numel() * t.f_kind()?.elt_size_in_bytes();
        let host = if t.device() == tch::Device::Cpu && t.is_contiguous() {
            None
        } else {
            let c = t.f_to_device(tch::Device::Cpu)?.f_contiguous()?;
            let mut bytes = vec![0u8; len];
            c.f_copy_data_u8(&mut bytes, c.numel())?;
            Some(bytes)
        };
        Ok(Self {
            tensor: t.shallow_clone(),
            host,
            dtype,
            shape,
            len,
        })
    }
}

impl safetensors::View for TensorBytes {
    fn dtype(&self) -> Dtype {
        self.dtype
    }

    fn shape(&self) -> &[usize] {
        &self.shape
    }

    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        if let Some(bytes) = &self.host {
            return std::borrow::Cow::Borrowed(bytes);
        }
        if self.len == 0 {
            return std::borrow::Cow::Borrowed(&[]);
        }
        let ptr = self.tensor.data_ptr() as *const u8;
        // SAFETY: a contiguous CPU tensor's storage holds `len` bytes from its data pointer,
        // and `self` keeps the tensor (and so the storage) alive while the writer reads it
        std::borrow::Cow::Borrowed(unsafe { std::slice::from_raw_parts(ptr, self.len) })
    }

    fn data_len(&self) -> usize {
        self.len
    }
}

/// Writes `bytes` to `path` via `path.tmp` + rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_via_tmp(path, |tmp| {
        std::fs::write(tmp, bytes).map_err(|source| ModelError::Io {
            path: path.to_owned(),
            source,
        })
    })
}

/// Creates `path`'s directory, has `write` fill `path.tmp`, then renames it to `path`.
fn write_via_tmp(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let io = |source| ModelError::Io {
        path: path.to_owned(),
        source,
    };
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io)?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    write(&tmp)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// Reads every tensor of a safetensors file into memory (fixtures, `--out` files).
pub fn read_safetensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    let weights = Weights::open(path)?;
    weights
        .keys()
        .map(|k| Ok((k.to_owned(), weights.tensor(k)?)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn safetensors_round_trip_contiguous_strided_bf16_int_and_empty_tensors() {
        let dir = std::env::temp_dir().join(format!("dualcot-st-{}", std::process::id()));
        let path = dir.join("t.safetensors");
        let f = Tensor::arange(12, (Kind::Float, Device::Cpu)).view([3, 4]);
        let strided = f.transpose(0, 1); // not contiguous: copied before writing
        let bf16 = (&f / 7.0).to_kind(Kind::BFloat16);
        let ints = Tensor::arange(5, (Kind::Int64, Device::Cpu));
        let empty = Tensor::zeros([0, 3], (Kind::Float, Device::Cpu));
        let named = [
            ("f", &f),
            ("strided", &strided),
            ("bf16", &bf16),
            ("ints", &ints),
            ("empty", &empty),
        ];
        save_safetensors(&path, &named, None).unwrap();
        assert!(
            !dir.join("t.safetensors.tmp").exists(),
            "written via a temporary, renamed"
        );
        let back = read_safetensors(&path).unwrap();
        for (name, t) in named {
            let b = &back[name];
            assert_eq!((b.size(), b.kind()), (t.size(), t.kind()), "{name}");
            assert!(b.equal(t), "{name}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
