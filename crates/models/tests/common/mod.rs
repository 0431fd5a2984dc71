//! Shared helpers of the parity tests: fixture paths, golden loading, tolerances.
#![allow(dead_code)]

use models::checkpoint::read_safetensors;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor};

pub fn fixtures() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures"))
}

/// The two config layouts' tiny checkpoints and goldens, each written by its own transformers
/// (`python/goldens/make_goldens.py` run in each goldens venv): (label, fixture root).
pub fn layouts() -> [(&'static str, PathBuf); 2] {
    [
        ("transformers 4.57.6", fixtures()),
        ("transformers 5.27.1", fixtures().join("tf5")),
    ]
}

pub struct Golden {
    pub name: String,
    tensors: HashMap<String, Tensor>,
}

impl Golden {
    pub fn load(case: &str) -> Self {
        Self::load_in(&fixtures(), case)
    }

    /// A golden case of the layout whose fixtures live under `root`.
    pub fn load_in(root: &Path, case: &str) -> Self {
        let path = root.join("goldens").join(format!("{case}.safetensors"));
        let tensors = read_safetensors(&path).unwrap_or_else(|e| panic!("golden {case}: {e}"));
        Self {
            name: case.to_owned(),
            tensors,
        }
    }

    pub fn get(&self, key: &str) -> Tensor {
        self.tensors
            .get(key)
            .unwrap_or_else(|| panic!("golden {} has no tensor `{key}`", self.name))
            .shallow_clone()
    }

    pub fn has(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    pub fn i64_rows(&self, key: &str) -> Vec<Vec<i64>> {
        let t = self.get(key);
        let cols = *t.size().last().unwrap() as usize;
        let flat: Vec<i64> = Vec::<i64>::try_from(t.flatten(0, -1)).unwrap();
        flat.chunks(cols).map(<[i64]>::to_vec).collect()
    }
}

/// max |a - b| over positions where `mask` ([B, L], nonzero = compare) is set; `a`, `b` are
/// `[B, L, ...]`.
pub fn max_abs_diff_masked(a: &Tensor, b: &Tensor, mask: Option<&Tensor>) -> f64 {
    assert_eq!(a.size(), b.size(), "shapes differ");
    let diff = (a.to_kind(Kind::Double) - b.to_kind(Kind::Double)).abs();
    let diff = match mask {
        Some(m) => {
            let mut m = m.ne(0).to_kind(Kind::Double);
            while m.dim() < diff.dim() {
                m = m.unsqueeze(-1);
            }
            diff * m
        }
        None => diff,
    };
    diff.max().double_value(&[])
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    max_abs_diff_masked(a, b, None)
}

/// max |a - b| / max |b|: a scale-free figure for gradients.
pub fn rel_diff(a: &Tensor, b: &Tensor) -> f64 {
    let scale = b
        .to_kind(Kind::Double)
        .abs()
        .max()
        .double_value(&[])
        .max(1e-30);
    max_abs_diff(a, b) / scale
}

/// Parity tolerance in f32 for hidden states and logits.
pub const TOL: f64 = 1e-4;
