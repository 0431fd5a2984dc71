//! Tokenizer (the checkpoint's `tokenizer.json`, through the `tokenizers` crate) and the
//! Qwen3-VL chat prompt with image placeholders.

use crate::{ModelError, Result};
use std::path::{Path, PathBuf};

pub const IM_START: &str = "<|im_start|>";
pub const IM_END: &str = "<|im_end|>";
pub const VISION_START: &str = "<|vision_start|>";
pub const VISION_END: &str = "<|vision_end|>";
pub const IMAGE_PAD: &str = "<|image_pad|>";

pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
    path: PathBuf,
}

impl Tokenizer {
    pub fn from_file(path: &Path) -> Result<Self> {
        if !path.is_file() {
            return Err(ModelError::Io {
                path: path.to_owned(),
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "tokenizer.json not found",
                ),
            });
        }
        let inner = tokenizers::Tokenizer::from_file(path).map_err(|e| ModelError::Tokenizer {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        Ok(Self {
            inner,
            path: path.to_owned(),
        })
    }

    /// Ids of `text`; special tokens written in the text (`<|im_start|>`) become their ids, and
    /// nothing is added around it (Qwen has no BOS).
    pub fn encode(&self, text: &str) -> Result<Vec<i64>> {
        let enc = self.inner.encode(text, false).map_err(|e| self.err(e))?;
        Ok(enc.get_ids().iter().map(|&i| i64::from(i)).collect())
    }

    pub fn decode(&self, ids: &[i64], skip_special: bool) -> Result<String> {
        let ids: Vec<u32> = ids
            .iter()
            .map(|&i| {
                u32::try_from(i).map_err(|_| ModelError::input(format!("token id {i} is negative")))
            })
            .collect::<Result<_>>()?;
        self.inner
            .decode(&ids, skip_special)
            .map_err(|e| self.err(e))
    }

    /// The id of a token string such as `<|image_pad|>`.
    pub fn token_id(&self, token: &str) -> Result<i64> {
        self.inner
            .token_to_id(token)
            .map(i64::from)
            .ok_or_else(|| ModelError::Tokenizer {
                path: self.path.clone(),
                message: format!("no token `{token}` in the vocabulary"),
            })
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    fn err(&self, e: tokenizers::Error) -> ModelError {
        ModelError::Tokenizer {
            path: self.path.clone(),
            message: e.to_string(),
        }
    }
}

/// The Qwen3-VL chat template for one user turn of one image followed by text, with the
/// generation prompt.
pub fn single_image_prompt(text: &str) -> String {
    format!("{IM_START}user\n{VISION_START}{IMAGE_PAD}{VISION_END}{text}{IM_END}\n{IM_START}assistant\n")
}

/// Repeats the `k`-th `image_pad` id `counts[k]` times (the number of merged vision tokens of
/// image k), as the processor expands the placeholder.
pub fn expand_image_pads(ids: &[i64], image_pad: i64, counts: &[i64]) -> Result<Vec<i64>> {
    let found = ids.iter().filter(|&&t| t == image_pad).count();
    if found != counts.len() {
        return Err(ModelError::input(format!(
            "the prompt has {found} image placeholders but {} images were given",
            counts.len()
        )));
    }
    let mut out = Vec::with_capacity(ids.len() + counts.iter().sum::<i64>() as usize);
    let mut next = counts.iter();
    for &t in ids {
        if t == image_pad {
            let n = next.next().copied().unwrap_or(0);
            out.extend(std::iter::repeat_n(image_pad, n.max(0) as usize));
        } else {
            out.push(t);
        }
    }
    Ok(out)
}
