//! The pixel baseline's instruction input: the instruction's lower-cased words and adjacent
//! word pairs, each hashed (FNV-1a) into one of `buckets` learned embeddings and averaged.
//!
//! No vocabulary file to ship or to miss at serving time, any instruction maps to the same
//! ids on every machine, and word pairs keep what a bag of words loses ("the left red block"
//! against "the red block on the left" differ in their pairs, and so do which object goes
//! where in a two-step task).

use tch::{Device, Kind, Tensor, nn};

/// `[B, L]` bucket ids and `[B, L]` 0/1 mask (rows left-aligned, padded with id 0).
pub fn instruction_ids(instructions: &[&str], buckets: i64) -> (Tensor, Tensor) {
    let rows: Vec<Vec<i64>> = instructions
        .iter()
        .map(|text| features(text, buckets))
        .collect();
    let width = rows.iter().map(Vec::len).max().unwrap_or(0).max(1);
    let mut ids = Vec::with_capacity(rows.len() * width);
    let mut mask = Vec::with_capacity(rows.len() * width);
    for row in &rows {
        for i in 0..width {
            ids.push(row.get(i).copied().unwrap_or(0));
            mask.push(if i < row.len() { 1f32 } else { 0.0 });
        }
    }
    let shape = [rows.len() as i64, width as i64];
    (
        Tensor::from_slice(&ids).view(shape),
        Tensor::from_slice(&mask).view(shape),
    )
}

/// Bucket ids of the words and word pairs of `text`.
fn features(text: &str, buckets: i64) -> Vec<i64> {
    let words: Vec<String> = text
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
        .collect();
    let mut ids: Vec<i64> = words.iter().map(|w| bucket(w, buckets)).collect();
    ids.extend(
        words
            .windows(2)
            .map(|pair| bucket(&format!("{} {}", pair[0], pair[1]), buckets)),
    );
    ids
}

fn bucket(token: &str, buckets: i64) -> i64 {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for byte in token.bytes() {
        hash ^= u64::from(byte);
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
    }
    (hash % buckets as u64) as i64
}

/// The learned embedding: the masked mean of the features' vectors, `[B, dim]`.
#[derive(Debug)]
pub struct InstructionEmbedding {
    table: nn::Embedding,
}

impl InstructionEmbedding {
    pub fn new(path: nn::Path, buckets: i64, dim: i64) -> Self {
        Self {
            table: nn::embedding(path / "table", buckets, dim, Default::default()),
        }
    }

    /// `ids`, `mask`: `[B, L]` from [`instruction_ids`] → `[B, dim]`.
    pub fn forward(&self, ids: &Tensor, mask: &Tensor) -> Tensor {
        use tch::nn::Module;
        let vectors = self.table.forward(ids); // [B, L, dim]
        let mask = mask.to_kind(vectors.kind()).unsqueeze(-1);
        let count = mask.sum_dim_intlist([1i64].as_slice(), false, vectors.kind());
        (vectors * &mask).sum_dim_intlist([1i64].as_slice(), false, mask.kind())
            / count.clamp_min(1.0)
    }
}

/// Puts the ids and mask on `device` (the embedding's).
pub fn to_device(ids: Tensor, mask: Tensor, device: Device) -> (Tensor, Tensor) {
    (
        ids.to_device(device),
        mask.to_device(device).to_kind(Kind::Float),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn word_pairs_tell_apart_what_a_bag_of_words_confuses() {
        let a = features(
            "put the red block in the basket and the blue one on the plate",
            4096,
        );
        let b = features(
            "put the blue block in the basket and the red one on the plate",
            4096,
        );
        let bag = |f: &[i64], words: usize| {
            let mut v = f[..words].to_vec();
            v.sort();
            v
        };
        // The same words, so the same unigram bag ...
        assert_eq!(bag(&a, 14), bag(&b, 14));
        // ... but other pairs.
        let mut pa = a[14..].to_vec();
        let mut pb = b[14..].to_vec();
        pa.sort();
        pb.sort();
        assert_ne!(pa, pb);
        // Case and punctuation do not matter; ids are stable.
        assert_eq!(
            features("Pick the Block.", 97),
            features("pick the block", 97)
        );
        assert_eq!(bucket("block", 4096), bucket("block", 4096));
    }

    #[test]
    fn the_embedding_averages_only_real_features() {
        let vs = nn::VarStore::new(Device::Cpu);
        let embedding = InstructionEmbedding::new(vs.root(), 16, 4);
        let (ids, mask) = instruction_ids(&["a b", "a b c d"], 16);
        assert_eq!(ids.size(), [2, 7]);
        let out = embedding.forward(&ids, &mask);
        assert_eq!(out.size(), [2, 4]);
        // Row 0 is the mean of its 3 features; padding does not enter it.
        let (row_ids, _) = instruction_ids(&["a b"], 16);
        let expected = embedding
            .table
            .ws
            .index_select(0, &row_ids.view([-1]))
            .mean_dim([0i64].as_slice(), false, Kind::Float);
        assert!(out.get(0).allclose(&expected, 1e-6, 1e-6, false));
    }
}
