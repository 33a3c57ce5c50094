//! The embedded tokenizer of the small presets: Qwen3.5's byte-level BPE pipeline (NFC, the
//! Qwen split regex, byte-level mapping) with the 256 byte tokens and no merges, plus
//! Qwen's special tokens. It needs no file, so the demo and CPU tests run with no checkpoint.

use serde_json::{Value, json};

/// transformers' `Qwen3_5Tokenizer` pre-tokenizer split pattern.
pub const PRETOKENIZE_REGEX: &str = r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?[\p{L}\p{M}]+|\p{N}| ?[^\s\p{L}\p{M}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+";

/// The special-token ids, which the tiny presets' configs match (defined beside them).
pub use sgwam_config::qwen3_5::byte_tokenizer::{
    ENDOFTEXT_ID, IM_END_ID, IM_START_ID, IMAGE_PAD_ID, VIDEO_PAD_ID, VISION_END_ID,
    VISION_START_ID, VOCAB_SIZE,
};

const SPECIAL_TOKENS: [(&str, i64); 7] = [
    ("<|endoftext|>", ENDOFTEXT_ID),
    ("<|im_start|>", IM_START_ID),
    ("<|im_end|>", IM_END_ID),
    ("<|vision_start|>", VISION_START_ID),
    ("<|vision_end|>", VISION_END_ID),
    ("<|image_pad|>", IMAGE_PAD_ID),
    ("<|video_pad|>", VIDEO_PAD_ID),
];

/// GPT-2's reversible map from bytes to printable characters, used by byte-level BPE.
pub fn bytes_to_unicode() -> Vec<char> {
    let printable =
        |b: u32| (33..=126).contains(&b) || (161..=172).contains(&b) || (174..=255).contains(&b);
    let mut next = 256;
    (0u32..256)
        .map(|b| {
            if printable(b) {
                char::from_u32(b).expect("latin-1")
            } else {
                let c = char::from_u32(next).expect("valid code point");
                next += 1;
                c
            }
        })
        .collect()
}

/// The `tokenizer.json` document of the byte tokenizer.
pub fn tokenizer_json() -> Value {
    tokenizer_json_with_merges(&[])
}

/// The byte tokenizer with BPE `merges` (in rank order): each merged token takes the next id
/// from [`VOCAB_SIZE`] on, so byte and special ids do not move.
pub fn tokenizer_json_with_merges(merges: &[(String, String)]) -> Value {
    let mut vocab: serde_json::Map<String, Value> = bytes_to_unicode()
        .into_iter()
        .enumerate()
        .map(|(id, c)| (c.to_string(), json!(id)))
        .collect();
    // The special tokens are in the model's vocabulary too: `tokenizers` gives an added
    // token the id the model has for it, else the next one past the model's vocabulary,
    // which merges would move.
    for (content, id) in SPECIAL_TOKENS {
        vocab.insert(content.to_string(), json!(id));
    }
    let mut next = VOCAB_SIZE;
    for (left, right) in merges {
        // Two merges can spell the same token; it keeps its first id.
        if let serde_json::map::Entry::Vacant(entry) = vocab.entry(format!("{left}{right}")) {
            entry.insert(json!(next));
            next += 1;
        }
    }
    let merges: Vec<String> = merges.iter().map(|(l, r)| format!("{l} {r}")).collect();
    let added: Vec<Value> = SPECIAL_TOKENS
        .iter()
        .map(|(content, id)| {
            json!({"id": id, "content": content, "single_word": false, "lstrip": false,
                   "rstrip": false, "normalized": false, "special": true})
        })
        .collect();
    let byte_level = json!({"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": false, "use_regex": false});
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "NFC"},
        "pre_tokenizer": {"type": "Sequence", "pretokenizers": [
            {"type": "Split", "pattern": {"Regex": PRETOKENIZE_REGEX}, "behavior": "Isolated", "invert": false},
            byte_level.clone(),
        ]},
        "post_processor": null,
        "decoder": byte_level,
        "model": {"type": "BPE", "dropout": null, "unk_token": null, "continuing_subword_prefix": "",
                  "end_of_word_suffix": "", "fuse_unk": false, "byte_fallback": false,
                  "ignore_merges": false, "vocab": vocab, "merges": merges},
    })
}
