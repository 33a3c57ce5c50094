//! Tokenization through the `tokenizers` crate, the library behind transformers' fast
//! tokenizers, so a checkpoint's `tokenizer.json` gives the ids transformers gives.

use std::path::{Path, PathBuf};

use crate::error::ModelError;

use super::byte_tokenizer;

/// A Qwen-style tokenizer with the ids of the tokens the prompt builder needs.
pub struct QwenTokenizer {
    inner: tokenizers::Tokenizer,
    source: PathBuf,
    pub pad_id: i64,
}

impl QwenTokenizer {
    /// Loads a checkpoint's `tokenizer.json`.
    pub fn from_file(path: &Path) -> Result<Self, ModelError> {
        let inner =
            tokenizers::Tokenizer::from_file(path).map_err(|err| ModelError::Tokenizer {
                path: path.to_path_buf(),
                message: err.to_string(),
            })?;
        Self::with_inner(inner, path.to_path_buf())
    }

    /// The embedded byte-level tokenizer of the small presets.
    pub fn byte_level() -> Self {
        let json = byte_tokenizer::tokenizer_json().to_string();
        let inner: tokenizers::Tokenizer = json.parse().expect("the embedded tokenizer is valid");
        Self::with_inner(inner, PathBuf::from("<embedded byte tokenizer>"))
            .expect("has <|endoftext|>")
    }

    /// A tokenizer from the text of a `tokenizer.json`; `source` names it in errors.
    pub fn from_json(json: &str, source: &str) -> Result<Self, ModelError> {
        let inner: tokenizers::Tokenizer =
            json.parse()
                .map_err(|err: tokenizers::Error| ModelError::Tokenizer {
                    path: PathBuf::from(source),
                    message: err.to_string(),
                })?;
        Self::with_inner(inner, PathBuf::from(source))
    }

    /// The tokens of `text` and the pre-token (word) each belongs to; special tokens have
    /// none.
    pub fn pre_tokenized(&self, text: &str) -> Result<(Vec<String>, Vec<Option<u32>>), ModelError> {
        let encoding = self.encoding(text)?;
        Ok((
            encoding.get_tokens().to_vec(),
            encoding.get_word_ids().to_vec(),
        ))
    }

    fn with_inner(inner: tokenizers::Tokenizer, source: PathBuf) -> Result<Self, ModelError> {
        let pad_id = inner
            .token_to_id("<|endoftext|>")
            .ok_or_else(|| ModelError::Tokenizer {
                path: source.clone(),
                message: "has no <|endoftext|> token (used for padding)".into(),
            })?;
        Ok(Self {
            inner,
            source,
            pad_id: pad_id as i64,
        })
    }

    /// Token ids of `text`, special tokens recognised, with whatever post-processing the
    /// tokenizer file declares (none for Qwen: no BOS).
    pub fn encode(&self, text: &str) -> Result<Vec<i64>, ModelError> {
        let encoding = self.encoding(text)?;
        Ok(encoding.get_ids().iter().map(|&id| id as i64).collect())
    }

    fn encoding(&self, text: &str) -> Result<tokenizers::Encoding, ModelError> {
        self.inner
            .encode(text, true)
            .map_err(|err| ModelError::Tokenizer {
                path: self.source.clone(),
                message: err.to_string(),
            })
    }

    /// The id of a (special) token, if the vocabulary has it.
    pub fn token_id(&self, token: &str) -> Option<i64> {
        self.inner.token_to_id(token).map(|id| id as i64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_tokenizer_maps_bytes_and_keeps_special_tokens_whole() {
        let tokenizer = QwenTokenizer::byte_level();
        let ids = tokenizer
            .encode("<|vision_start|><|image_pad|><|vision_end|>hi é")
            .unwrap();
        assert_eq!(
            &ids[..3],
            &[
                byte_tokenizer::VISION_START_ID,
                byte_tokenizer::IMAGE_PAD_ID,
                byte_tokenizer::VISION_END_ID
            ]
        );
        // "hi é" = h, i, space, 0xC3, 0xA9 as byte tokens.
        assert_eq!(&ids[3..], &[104, 105, 32, 0xC3, 0xA9]);
        assert_eq!(tokenizer.pad_id, byte_tokenizer::ENDOFTEXT_ID);
    }
}
