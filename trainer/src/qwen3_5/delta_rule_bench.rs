//! Timing the chunked gated delta rule as one chunk ([`single_chunk_size`], what a GPU runs
//! up to 256 tokens) against the 64-token chunks of transformers and
//! flash-linear-attention, forward and backward, on random inputs of the layer's layout; and
//! how far apart the two results are (they compute the same function). Beside each, the time
//! of its triangular solve alone: the one step of the chunked form that is neither a matrix
//! product nor elementwise, and what a fused kernel replaces by a blocked substitution.

use std::time::Instant;

use tch::{Device, Kind, Tensor};

use super::delta_rule::{CHUNK_SIZE, DeltaRuleInputs, chunked_gated_delta_rule, single_chunk_size};
use crate::train::phases::synchronize;

/// One layer's delta-rule call: `[batch, seq, heads, key_dim]` queries and keys,
/// `[batch, seq, heads, value_dim]` values.
#[derive(Debug, Clone, Copy)]
pub struct DeltaRuleShape {
    pub batch: i64,
    pub seq: i64,
    pub heads: i64,
    pub key_dim: i64,
    pub value_dim: i64,
}

/// Forward + backward time of one chunk length.
#[derive(Debug, Clone)]
pub struct ChunkTiming {
    pub chunk_size: i64,
    /// Mean over the timed iterations, milliseconds.
    pub ms: f64,
    /// The UT system's triangular solve alone at this chunk length (forward and backward,
    /// in fp32 as the rule runs it), milliseconds.
    pub solve_ms: f64,
}

/// The two chunk lengths at one shape, and how far apart their results are.
#[derive(Debug, Clone)]
pub struct ChunkComparison {
    pub shape: DeltaRuleShape,
    pub reference: ChunkTiming,
    /// The sequence as one chunk; `None` past [`super::delta_rule::SINGLE_CHUNK_MAX`] tokens
    /// or when one chunk is the 64-token chunk itself.
    pub chosen: Option<ChunkTiming>,
    /// Largest |difference| of the outputs and of the gradients of q, k, v, g and beta.
    pub max_abs_diff: f64,
}

/// Times `warmup + iterations` forward and backward passes at the reference and the chosen
/// chunk length, synchronising the device around the timed ones.
pub fn compare_chunk_sizes(
    shape: DeltaRuleShape,
    kind: Kind,
    device: Device,
    warmup: u32,
    iterations: u32,
) -> ChunkComparison {
    let inputs = random_inputs(shape, kind, device);
    let (reference, reference_out) = time(&inputs, CHUNK_SIZE, device, warmup, iterations);
    let one_chunk = single_chunk_size(shape.seq).filter(|&size| size != CHUNK_SIZE);
    let (chosen, max_abs_diff) = if let Some(size) = one_chunk {
        let (timing, out) = time(&inputs, size, device, warmup, iterations);
        let diff = reference_out
            .iter()
            .zip(&out)
            .map(|(a, b)| (a - b).abs().max().double_value(&[]))
            .fold(0.0, f64::max);
        (Some(timing), diff)
    } else {
        (None, 0.0)
    };
    ChunkComparison {
        shape,
        reference,
        chosen,
        max_abs_diff,
    }
}

/// Leaf tensors in the layer's layout: q, k, v, g (log-decay ≤ 0), beta in (0, 1).
fn random_inputs(shape: DeltaRuleShape, kind: Kind, device: Device) -> [Tensor; 5] {
    let DeltaRuleShape {
        batch: b,
        seq: t,
        heads: h,
        key_dim: dk,
        value_dim: dv,
    } = shape;
    let options = (Kind::Float, device);
    let leaf = |x: Tensor| x.to_kind(kind).detach().set_requires_grad(true);
    [
        leaf(Tensor::randn([b, t, h, dk], options)),
        leaf(Tensor::randn([b, t, h, dk], options)),
        leaf(Tensor::randn([b, t, h, dv], options)),
        leaf(-(Tensor::rand([b, t, h], options) * 0.5 + 0.01)),
        leaf(Tensor::rand([b, t, h], options).sigmoid()),
    ]
}

/// The timing at `chunk_size`, and the last pass's output and input gradients (fp32).
fn time(
    inputs: &[Tensor; 5],
    chunk_size: i64,
    device: Device,
    warmup: u32,
    iterations: u32,
) -> (ChunkTiming, Vec<Tensor>) {
    let pass = || {
        for x in inputs {
            let mut grad = x.grad();
            if grad.defined() {
                let _ = grad.zero_();
            }
        }
        let [query, key, value, g, beta] = inputs;
        let out = chunked_gated_delta_rule(
            &DeltaRuleInputs {
                query,
                key,
                value,
                g,
                beta,
            },
            chunk_size,
        );
        out.to_kind(Kind::Float)
            .square()
            .sum(Kind::Float)
            .backward();
        out
    };
    for _ in 0..warmup {
        let _ = pass();
    }
    synchronize(device);
    let started = Instant::now();
    let mut out = None;
    for _ in 0..iterations.max(1) {
        out = Some(pass());
    }
    synchronize(device);
    let ms = started.elapsed().as_secs_f64() * 1e3 / iterations.max(1) as f64;
    let mut results = vec![out.expect("at least one pass").to_kind(Kind::Float)];
    results.extend(inputs.iter().map(|x| x.grad().to_kind(Kind::Float)));
    let [query, _, value, ..] = inputs;
    let shape = (query.size(), value.size()[3]);
    let solve_ms = time_solve(shape, chunk_size, device, warmup, iterations);
    (
        ChunkTiming {
            chunk_size,
            ms,
            solve_ms,
        },
        results,
    )
}

/// Forward + backward of the unit lower-triangular solve the chunked form runs once per
/// pass (twice past one chunk), at its shape: `[B, H, N, C, C]` against `[B, H, N, C, d_v]`
/// right-hand sides for `N` chunks of `C` tokens. `query` is `[B, T, H, d_k]`.
fn time_solve(
    (query, value_dim): (Vec<i64>, i64),
    chunk_size: i64,
    device: Device,
    warmup: u32,
    iterations: u32,
) -> f64 {
    let [batch, seq, heads, _] = query[..] else {
        unreachable!("query is 4-D")
    };
    let chunks = (seq + chunk_size - 1) / chunk_size;
    let options = (Kind::Float, device);
    let system = (Tensor::randn([batch, heads, chunks, chunk_size, chunk_size], options) * 0.1)
        .tril(-1)
        .set_requires_grad(true);
    let rhs = Tensor::randn([batch, heads, chunks, chunk_size, value_dim], options)
        .set_requires_grad(true);
    let pass = || {
        system
            .linalg_solve_triangular(&rhs, false, true, true)
            .square()
            .sum(Kind::Float)
            .backward();
    };
    for _ in 0..warmup {
        pass();
    }
    synchronize(device);
    let started = Instant::now();
    for _ in 0..iterations.max(1) {
        pass();
    }
    synchronize(device);
    started.elapsed().as_secs_f64() * 1e3 / iterations.max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_chunk_and_64_token_chunks_agree_and_are_both_timed() {
        let shape = DeltaRuleShape {
            batch: 2,
            seq: 150,
            heads: 2,
            key_dim: 8,
            value_dim: 8,
        };
        let comparison = compare_chunk_sizes(shape, Kind::Float, Device::Cpu, 1, 2);
        assert_eq!(comparison.reference.chunk_size, 64);
        let chosen = comparison.chosen.expect("150 tokens are one chunk of 192");
        assert_eq!(chosen.chunk_size, 192);
        assert!(comparison.reference.ms > 0.0 && chosen.ms > 0.0);
        for timing in [&comparison.reference, &chosen] {
            assert!(
                timing.solve_ms > 0.0 && timing.solve_ms.is_finite(),
                "{timing:?}"
            );
        }
        assert!(
            comparison.max_abs_diff < 1e-3,
            "{}",
            comparison.max_abs_diff
        );

        let long = DeltaRuleShape { seq: 300, ..shape };
        let comparison = compare_chunk_sizes(long, Kind::Float, Device::Cpu, 0, 1);
        assert!(
            comparison.chosen.is_none(),
            "past 256 tokens the model keeps 64"
        );
    }
}
