//! Timing the chunked gated delta rule as one chunk ([`single_chunk_size`], what a GPU runs
//! up to 256 tokens) against the 64-token chunks of transformers and flash-linear-attention,
//! each with either form of the UT transform ([`TriangularSolve`]), forward and backward, on
//! random inputs of the layer's layout; how far each result is from the 64-token chunks with
//! substitution (they compute the same function); and beside each, the time of its UT
//! transform alone: the one step of the chunked form that is not all matrix products and
//! elementwise work.

use std::time::Instant;

use tch::{Device, Kind, Tensor};

use super::delta_rule::{
    CHUNK_SIZE, DeltaRuleInputs, TriangularSolve, chunked_gated_delta_rule, single_chunk_size,
    unit_lower_inverse,
};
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

/// Forward + backward time of one (chunk length, solve) pair.
#[derive(Debug, Clone)]
pub struct RuleTiming {
    pub chunk_size: i64,
    pub solve: TriangularSolve,
    /// Mean over the timed iterations, milliseconds.
    pub ms: f64,
    /// The UT transform alone at this chunk length (forward and backward, fp32 as the rule
    /// runs it, applied to the value right-hand sides), milliseconds; none for the fused
    /// chunk, whose transform is inside its own kernel.
    pub transform_ms: Option<f64>,
    /// Largest |difference| of the output and of the gradients of q, k, v, g and beta from
    /// the 64-token chunks with substitution.
    pub max_abs_diff: f64,
    /// The same, each tensor's difference relative to its largest |value| in the reference:
    /// the largest of the six.
    pub max_rel_diff: f64,
}

/// Times `warmup + iterations` forward and backward passes of 64-token chunks and, where the
/// model runs it ([`single_chunk_size`]), of the sequence as one chunk, each with both
/// solves, and the one chunk fused; the first row is the 64-token chunks with substitution,
/// the reference.
pub fn compare_chunk_sizes(
    shape: DeltaRuleShape,
    kind: Kind,
    device: Device,
    warmup: u32,
    iterations: u32,
) -> Vec<RuleTiming> {
    let inputs = random_inputs(shape, kind, device);
    let mut chunks = vec![CHUNK_SIZE];
    chunks.extend(single_chunk_size(shape.seq).filter(|&size| size != CHUNK_SIZE));
    let mut reference: Option<Vec<Tensor>> = None;
    let mut rows = Vec::new();
    for chunk_size in chunks {
        let mut solves = vec![
            TriangularSolve::Substitution,
            TriangularSolve::BlockedInverse,
        ];
        if chunk_size >= shape.seq {
            solves.push(TriangularSolve::Fused);
        }
        for solve in solves {
            let (ms, out) = time(&inputs, chunk_size, solve, device, warmup, iterations);
            let diffs: Vec<(f64, f64)> = match &reference {
                Some(reference) => reference
                    .iter()
                    .zip(&out)
                    .map(|(r, x)| {
                        let diff = (x - r).abs().max().double_value(&[]);
                        (diff, diff / r.abs().max().double_value(&[]).max(1e-30))
                    })
                    .collect(),
                None => vec![(0.0, 0.0)],
            };
            reference.get_or_insert(out);
            let transform_ms = (solve != TriangularSolve::Fused)
                .then(|| time_transform(shape, chunk_size, solve, device, warmup, iterations));
            rows.push(RuleTiming {
                chunk_size,
                solve,
                ms,
                transform_ms,
                max_abs_diff: diffs.iter().map(|d| d.0).fold(0.0, f64::max),
                max_rel_diff: diffs.iter().map(|d| d.1).fold(0.0, f64::max),
            });
        }
    }
    rows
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

/// Mean milliseconds of `pass` over `iterations` after `warmup`, synchronising around them.
pub(crate) fn mean_ms(device: Device, warmup: u32, iterations: u32, mut pass: impl FnMut()) -> f64 {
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

/// The time of the rule at `chunk_size` with `solve`, and the last pass's output and input
/// gradients (fp32).
fn time(
    inputs: &[Tensor; 5],
    chunk_size: i64,
    solve: TriangularSolve,
    device: Device,
    warmup: u32,
    iterations: u32,
) -> (f64, Vec<Tensor>) {
    let mut out = None;
    let ms = mean_ms(device, warmup, iterations, || {
        for x in inputs {
            let mut grad = x.grad();
            if grad.defined() {
                let _ = grad.zero_();
            }
        }
        let [query, key, value, g, beta] = inputs;
        let result = chunked_gated_delta_rule(
            &DeltaRuleInputs {
                query,
                key,
                value,
                g,
                beta,
            },
            chunk_size,
            solve,
        );
        result
            .to_kind(Kind::Float)
            .square()
            .sum(Kind::Float)
            .backward();
        out = Some(result);
    });
    let mut results = vec![out.expect("at least one pass").to_kind(Kind::Float)];
    results.extend(inputs.iter().map(|x| x.grad().to_kind(Kind::Float)));
    (ms, results)
}

/// Forward + backward of the UT transform the chunked form runs once per pass (on two
/// right-hand sides past one chunk), at its shape: `[B, H, N, C, C]` against
/// `[B, H, N, C, d_v]` right-hand sides for `N` chunks of `C` tokens.
fn time_transform(
    shape: DeltaRuleShape,
    chunk_size: i64,
    solve: TriangularSolve,
    device: Device,
    warmup: u32,
    iterations: u32,
) -> f64 {
    let chunks = (shape.seq + chunk_size - 1) / chunk_size;
    let options = (Kind::Float, device);
    let (b, h) = (shape.batch, shape.heads);
    let system = (Tensor::randn([b, h, chunks, chunk_size, chunk_size], options) * 0.1)
        .tril(-1)
        .set_requires_grad(true);
    let rhs =
        Tensor::randn([b, h, chunks, chunk_size, shape.value_dim], options).set_requires_grad(true);
    mean_ms(device, warmup, iterations, || {
        let solved = match solve {
            TriangularSolve::Substitution => {
                system.linalg_solve_triangular(&rhs, false, true, true)
            }
            TriangularSolve::BlockedInverse => unit_lower_inverse(&system).matmul(&rhs),
            TriangularSolve::Fused => unreachable!("the fused chunk has no transform of its own"),
        };
        solved.square().sum(Kind::Float).backward();
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_chunk_and_64_token_chunks_agree_with_either_solve_and_are_all_timed() {
        let shape = DeltaRuleShape {
            batch: 2,
            seq: 150,
            heads: 2,
            key_dim: 8,
            value_dim: 8,
        };
        let rows = compare_chunk_sizes(shape, Kind::Float, Device::Cpu, 1, 2);
        let pairs: Vec<(i64, TriangularSolve)> =
            rows.iter().map(|r| (r.chunk_size, r.solve)).collect();
        use TriangularSolve::{BlockedInverse, Fused, Substitution};
        assert_eq!(
            pairs,
            [
                (64, Substitution),
                (64, BlockedInverse),
                (192, Substitution),
                (192, BlockedInverse),
                (192, Fused)
            ]
        );
        assert_eq!(rows[0].max_abs_diff, 0.0, "the reference row");
        for row in &rows {
            let transform = row.transform_ms.unwrap_or(1.0);
            assert!(row.ms > 0.0 && transform > 0.0 && transform.is_finite());
            assert_eq!(row.transform_ms.is_none(), row.solve == Fused, "{row:?}");
            assert!(
                row.max_abs_diff < 1e-3 && row.max_rel_diff < 1e-4,
                "{row:?}"
            );
        }
        assert!(rows[1..].iter().any(|row| row.max_abs_diff > 0.0));

        let long = DeltaRuleShape { seq: 300, ..shape };
        let rows = compare_chunk_sizes(long, Kind::Float, Device::Cpu, 0, 1);
        assert!(
            rows.iter().all(|row| row.chunk_size == CHUNK_SIZE),
            "past 256 tokens the model keeps 64"
        );
    }
}
