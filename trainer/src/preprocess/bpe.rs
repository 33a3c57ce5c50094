//! Byte-level BPE trained on a training set's instructions, for presets that start from
//! random weights (`model.backbone.tokenizer: {kind: bpe}`).
//!
//! The byte tokenizer makes a small model read "pick up the red block" one letter at a time;
//! Qwen's own vocabulary has each of those words as one token. Training merges on the data's
//! instructions gives a random-init backbone the same footing: Sennrich et al.'s algorithm
//! (count adjacent symbol pairs inside each pre-token, weighted by frequency; merge the most
//! frequent; repeat) over Qwen3.5's pipeline (NFC, its split regex, byte-level mapping), so
//! the result is an ordinary `tokenizer.json` and a word it has never seen still encodes, as
//! bytes.

use std::collections::HashMap;

use serde_json::Value;

use super::byte_tokenizer::{self, VOCAB_SIZE};
use super::tokenizer::QwenTokenizer;
use crate::error::ModelError;

/// A merge: the two symbols joined, in the order they were learned (their rank).
pub type Merge = (String, String);

/// Learns merges on `texts` until every pre-token they contain is one token or the
/// vocabulary holds `vocab_size` ids, and returns the `tokenizer.json` document. The first
/// [`VOCAB_SIZE`] ids stay the byte tokenizer's (bytes and special tokens), so the preset's
/// special ids hold; merged tokens follow. Deterministic: ties go to the pair that sorts
/// first.
pub fn train(texts: &[String], vocab_size: i64) -> Result<Value, ModelError> {
    let merges = learn_merges(
        &pre_tokens(texts)?,
        (vocab_size - VOCAB_SIZE).max(0) as usize,
    );
    Ok(byte_tokenizer::tokenizer_json_with_merges(&merges))
}

/// The trained tokenizer of [`train`] and its `tokenizer.json` text, which checkpoints keep.
pub fn train_tokenizer(
    texts: &[String],
    vocab_size: i64,
) -> Result<(QwenTokenizer, String), ModelError> {
    let json = train(texts, vocab_size)?.to_string();
    let tokenizer = QwenTokenizer::from_json(&json, "<trained byte-level BPE>")?;
    Ok((tokenizer, json))
}

/// Every pre-token of `texts` as its byte-level symbols, with how often it occurs, in order
/// of first appearance. The byte tokenizer's own encoding gives them, so they split exactly
/// as the trained tokenizer will split its input.
fn pre_tokens(texts: &[String]) -> Result<Vec<(Vec<String>, u64)>, ModelError> {
    let bytes = QwenTokenizer::byte_level();
    let mut index: HashMap<Vec<String>, usize> = HashMap::new();
    let mut words: Vec<(Vec<String>, u64)> = Vec::new();
    for text in texts {
        let (tokens, word_ids) = bytes.pre_tokenized(text)?;
        let mut current: Option<(u32, Vec<String>)> = None;
        let mut finished = Vec::new();
        for (token, word) in tokens.into_iter().zip(word_ids) {
            // Special tokens have no word and never merge.
            let Some(word) = word else { continue };
            match &mut current {
                Some((id, symbols)) if *id == word => symbols.push(token),
                _ => {
                    finished.extend(current.take().map(|(_, s)| s));
                    current = Some((word, vec![token]));
                }
            }
        }
        finished.extend(current.map(|(_, s)| s));
        for symbols in finished {
            match index.get(&symbols) {
                Some(&i) => words[i].1 += 1,
                None => {
                    index.insert(symbols.clone(), words.len());
                    words.push((symbols, 1));
                }
            }
        }
    }
    Ok(words)
}

/// At most `limit` merges over `words`, most frequent pair first.
fn learn_merges(words: &[(Vec<String>, u64)], limit: usize) -> Vec<Merge> {
    let mut words: Vec<(Vec<String>, u64)> = words.to_vec();
    let mut merges = Vec::new();
    while merges.len() < limit {
        let mut counts: HashMap<(&str, &str), u64> = HashMap::new();
        for (symbols, count) in &words {
            for pair in symbols.windows(2) {
                *counts.entry((&pair[0], &pair[1])).or_default() += count;
            }
        }
        let Some(((left, right), _)) = counts
            .into_iter()
            .max_by(|(a, ca), (b, cb)| ca.cmp(cb).then_with(|| b.cmp(a)))
        else {
            break;
        };
        let merge = (left.to_string(), right.to_string());
        for (symbols, _) in &mut words {
            apply(symbols, &merge);
        }
        merges.push(merge);
    }
    merges
}

/// Joins every left-to-right occurrence of `merge` in `symbols`.
fn apply(symbols: &mut Vec<String>, (left, right): &Merge) {
    let mut i = 0;
    while i + 1 < symbols.len() {
        if &symbols[i] == left && &symbols[i + 1] == right {
            let joined = format!("{left}{right}");
            symbols.splice(i..i + 2, [joined]);
        }
        i += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::byte_tokenizer::{IMAGE_PAD_ID, VISION_START_ID};

    fn instructions() -> Vec<String> {
        [
            "pick up the red block on the left and place it on the plate",
            "pick up the blue cylinder and place it in the bowl",
            "put the red block in the bowl",
        ]
        .map(String::from)
        .to_vec()
    }

    #[test]
    fn every_word_of_the_instructions_becomes_one_token() {
        let (tokenizer, _) = train_tokenizer(&instructions(), 1024).unwrap();
        let bytes = QwenTokenizer::byte_level();
        for text in instructions() {
            let ids = tokenizer.encode(&text).unwrap();
            let words = text.split(' ').count();
            assert_eq!(ids.len(), words, "{text}: {ids:?}");
            assert!(
                ids.iter().all(|id| (VOCAB_SIZE..1024).contains(id)),
                "{ids:?}"
            );
            assert_eq!(bytes.encode(&text).unwrap().len(), text.len());
        }
        // The same word in two places is the same token.
        let red = tokenizer.encode(" red").unwrap();
        assert_eq!(red.len(), 1);
        let put = tokenizer.encode("put the red block in the bowl").unwrap();
        assert_eq!(put[2], red[0]);
    }

    #[test]
    fn unseen_words_fall_back_to_bytes_and_special_tokens_keep_their_ids() {
        let (tokenizer, _) = train_tokenizer(&instructions(), 1024).unwrap();
        let ids = tokenizer
            .encode("<|vision_start|><|image_pad|> zq")
            .unwrap();
        assert_eq!(ids[..2], [VISION_START_ID, IMAGE_PAD_ID]);
        // " zq": no merge covers it, so its bytes.
        assert_eq!(
            ids[2..],
            QwenTokenizer::byte_level().encode(" zq").unwrap()[..]
        );
        assert_eq!(tokenizer.pad_id, byte_tokenizer::ENDOFTEXT_ID);
    }

    #[test]
    fn the_vocabulary_cap_holds_and_training_is_deterministic() {
        let cap = VOCAB_SIZE + 5;
        let (tokenizer, json) = train_tokenizer(&instructions(), cap).unwrap();
        let ids = tokenizer.encode(&instructions()[0]).unwrap();
        assert!(ids.iter().all(|&id| id < cap), "{ids:?}");
        assert!(ids.len() > instructions()[0].split(' ').count());
        let merges = serde_json::from_str::<Value>(&json).unwrap()["model"]["merges"]
            .as_array()
            .unwrap()
            .len();
        assert_eq!(merges, 5);
        assert_eq!(train_tokenizer(&instructions(), cap).unwrap().1, json);
        // The most frequent pairs (7 times each, all from " the") come first, ties in sort
        // order ("Ġ", the byte-level space, sorts after letters).
        let doc: Value = serde_json::from_str(&json).unwrap();
        let learned: Vec<&str> = (0..3)
            .map(|i| doc["model"]["merges"][i].as_str().unwrap())
            .collect();
        assert_eq!(learned, ["h e", "t he", "Ġ the"]);
    }
}
