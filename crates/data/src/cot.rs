//! Where a frame's chain-of-thought text comes from. Frames without CoT are `None`, never a
//! made-up string.
//!
//! - a per-frame text column;
//! - a per-frame token-id column decoded with a given `tokenizer.json` (DeepThinkVLA's LIBERO
//!   CoT: PaliGemma ids, pad-filled where a frame has none), re-encoded later with the VLM's
//!   tokenizer;
//! - a JSONL sidecar of `{episode_index, frame_index, cot}` lines.

use crate::dataset::LeRobotDataset;
use crate::meta::read_jsonl;
use crate::{DataError, Result};
use models::prompt::Tokenizer;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::PathBuf;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CotSource {
    #[default]
    None,
    Text {
        column: String,
    },
    TokenIds {
        column: String,
        tokenizer: PathBuf,
        pad_id: i64,
    },
    Sidecar {
        path: PathBuf,
    },
}

pub struct CotReader {
    source: CotSource,
    tokenizer: Option<Tokenizer>,
    sidecar: HashMap<(i64, i64), String>,
}

#[derive(Deserialize)]
struct SidecarLine {
    episode_index: i64,
    frame_index: i64,
    cot: String,
}

impl CotReader {
    pub fn new(source: CotSource) -> Result<Self> {
        let mut tokenizer = None;
        let mut sidecar = HashMap::new();
        match &source {
            CotSource::TokenIds {
                tokenizer: path, ..
            } => tokenizer = Some(Tokenizer::from_file(path)?),
            CotSource::Sidecar { path } => {
                for line in read_jsonl::<SidecarLine>(path)? {
                    sidecar.insert((line.episode_index, line.frame_index), line.cot);
                }
            }
            _ => {}
        }
        Ok(Self {
            source,
            tokenizer,
            sidecar,
        })
    }

    /// The CoT text of frame `index`, or None when that frame has none.
    pub fn cot(&self, ds: &LeRobotDataset, index: usize) -> Result<Option<String>> {
        match &self.source {
            CotSource::None => Ok(None),
            CotSource::Text { column } => Ok(ds.text(column, index)?.map(str::to_owned)),
            CotSource::TokenIds { column, pad_id, .. } => {
                let ids: Vec<i64> = ds
                    .ids(column, index)?
                    .iter()
                    .copied()
                    .filter(|&t| t != *pad_id)
                    .collect();
                if ids.is_empty() {
                    return Ok(None);
                }
                let tok = self
                    .tokenizer
                    .as_ref()
                    .ok_or_else(|| DataError::input("token-id CoT without a tokenizer"))?;
                let text = tok.decode(&ids, true)?;
                Ok(Some(text).filter(|t| !t.trim().is_empty()))
            }
            CotSource::Sidecar { .. } => {
                let f = ds.frame(index)?;
                Ok(self.sidecar.get(&(f.episode_index, f.frame_index)).cloned())
            }
        }
    }
}
