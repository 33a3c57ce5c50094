//! The gated delta rule, the recurrence inside Gated DeltaNet, in two exact forms.
//!
//! Per head, with state `S ∈ R^{d_k × d_v}` starting at zero and for each token t:
//! `S ← exp(g_t)·S;  δ = β_t (v_t − Sᵀk_t);  S ← S + k_t δᵀ;  o_t = Sᵀ q_t`,
//! where q and k are L2-normalised and q is scaled by `d_k^-1/2`.
//!
//! [`chunked_gated_delta_rule`] is what the model runs: it processes chunks of 64 tokens with
//! matrix products (a WY/UT transform solved by a unit-triangular solve) and carries the state
//! only between chunks. A sequence of at most [`SINGLE_CHUNK_MAX`] tokens is one chunk
//! on a GPU ([`chunk_size_for`]): the same function, with no state at all. [`recurrent_gated_delta_rule`]
//! is the token-by-token definition above, kept as the test oracle for the chunked form.

use tch::{Kind, Tensor};

use super::norm::{RmsForm, rms_norm_fp32_as};

/// Chunk length of the chunked form (transformers and flash-linear-attention use 64).
pub const CHUNK_SIZE: i64 = 64;

/// The longest sequence, padded to a multiple of [`CHUNK_SIZE`], run as a single chunk.
pub const SINGLE_CHUNK_MAX: i64 = 256;

/// The whole sequence as one chunk: `seq_len` padded to a multiple of [`CHUNK_SIZE`], when
/// that is at most [`SINGLE_CHUNK_MAX`].
///
/// In one chunk the state stays zero, so every term that carries it vanishes, among them the
/// only ones that scale by `exp(c_i)` of the cumulative decay from the start (which underflows
/// over a long chunk). What is left, `q kᵀ` and the UT system masked by `exp(c_i − c_j) ≤ 1`,
/// is the 64-token chunk's computation in a few larger products instead of a loop over chunks.
pub fn single_chunk_size(seq_len: i64) -> Option<i64> {
    let padded = ((seq_len + CHUNK_SIZE - 1) / CHUNK_SIZE * CHUNK_SIZE).max(CHUNK_SIZE);
    (padded <= SINGLE_CHUNK_MAX).then_some(padded)
}

/// The chunk length the layer runs `seq_len` tokens with on `device`: one chunk on a GPU,
/// where a step of the small models is bound by kernel launches and one chunk launches the
/// fewest; [`CHUNK_SIZE`] on a CPU, where the step is bound by arithmetic and a longer
/// chunk's extra work (products quadratic and a solve cubic in its length) makes it slower
/// (`sgwam-trainer delta-rule-bench`, docs/measurements.md).
pub fn chunk_size_for(seq_len: i64, device: tch::Device) -> i64 {
    match single_chunk_size(seq_len) {
        Some(size) if device.is_cuda() => size,
        _ => CHUNK_SIZE,
    }
}

/// How the chunked form applies `(I + strictly_lower(A))⁻¹`, the UT transform of a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TriangularSolve {
    /// `linalg_solve_triangular` against each right-hand side (one solve per use).
    Substitution,
    /// The inverse itself by blocks ([`unit_lower_inverse`]), then matrix products: the
    /// flash-linear-attention form, all batched matrix products after 16 small row updates.
    BlockedInverse,
    /// For a single chunk, the whole chunk as one autograd function with its own backward
    /// ([`crate::aten_ext::delta_rule_single_chunk`]): five matrix products forward, eight
    /// backward, and on CUDA two kernels of its own for the masks, the decays, the inverse and
    /// the sums, where the composed form records some forty operators. Several chunks
    /// substitute.
    Fused,
}

/// Side of the diagonal blocks [`unit_lower_inverse`] inverts row by row.
const INVERSE_BLOCK: i64 = 16;

/// `(I + strictly_lower(A))⁻¹` for `A` `[..., C, C]` (its diagonal and upper part are
/// ignored, as the unit-triangular solve ignores them).
///
/// The diagonal blocks of 16 are inverted by substitution, `X_i = e_i − Σ_{j<i} L_ij X_j`,
/// all blocks at once; then pairs of neighbouring inverses merge level by level,
/// `[[X, 0], [Y, Z]]⁻¹ = [[X⁻¹, 0], [−Z⁻¹ Y X⁻¹, Z⁻¹]]`, until one block covers the
/// matrix (padded with the identity to a power-of-two number of blocks).
pub fn unit_lower_inverse(system: &Tensor) -> Tensor {
    let shape = system.size();
    let size = shape[shape.len() - 1];
    let lead = &shape[..shape.len() - 2];
    let block = INVERSE_BLOCK.min(size);
    let mut padded = block;
    while padded < size {
        padded *= 2;
    }
    let lower = system.tril(-1);
    let lower = if padded > size {
        lower.constant_pad_nd([0, padded - size, 0, padded - size])
    } else {
        lower
    };
    // `[..., C, C]` as a grid of `[s, s]` blocks: `[..., m, s, m, s]`, block (r, c) at [r, :, c, :].
    let grid = |s: i64| {
        let m = padded / s;
        let mut dims = lead.to_vec();
        dims.extend([m, s, m, s]);
        lower.reshape(dims)
    };
    // The blocks on the `offset`-th block diagonal, `[..., m - |offset|, s, s]`.
    let block_diagonal = |s: i64, offset: i64| grid(s).diagonal(offset, -4, -2).movedim_int(-1, -3);

    let strict = block_diagonal(block, 0);
    let eye = Tensor::eye(block, (strict.kind(), strict.device()));
    let mut rows: Vec<Tensor> = vec![eye.get(0).expand_as(&strict.select(-2, 0))];
    for i in 1..block {
        let earlier = Tensor::stack(&rows, -2);
        let coefficients = strict.select(-2, i).narrow(-1, 0, i).unsqueeze(-2);
        rows.push(eye.get(i) - coefficients.matmul(&earlier).squeeze_dim(-2));
    }
    let mut inverse = Tensor::stack(&rows, -2);
    let mut s = block;
    while s < padded {
        let count = padded / s;
        let first = inverse.slice(-3, 0, count, 2);
        let second = inverse.slice(-3, 1, count, 2);
        let coupling = block_diagonal(s, -1).slice(-3, 0, count - 1, 2);
        let corner = -second.matmul(&coupling).matmul(&first);
        let top = Tensor::cat(&[&first, &first.zeros_like()], -1);
        let bottom = Tensor::cat(&[&corner, &second], -1);
        inverse = Tensor::cat(&[top, bottom], -2);
        s *= 2;
    }
    inverse
        .squeeze_dim(-3)
        .narrow(-2, 0, size)
        .narrow(-1, 0, size)
}

/// The form of the UT transform the layer runs on `device`: on a GPU the fused chunk (where
/// the sequence is one chunk, [`chunk_size_for`]), elsewhere substitution. On an H200 at the
/// full-size shape the blocked inverse, a hundred small kernels, took 8.3 ms against 3.2 ms
/// forward and backward (docs/measurements.md).
pub fn solve_for(device: tch::Device) -> TriangularSolve {
    if device.is_cuda() {
        TriangularSolve::Fused
    } else {
        TriangularSolve::Substitution
    }
}

/// Inputs in the layout the layer produces them: `q`, `k` `[B, T, H, d_k]`, `v` `[B, T, H, d_v]`,
/// `g` (log-decay, ≤ 0) and `beta` `[B, T, H]`.
pub struct DeltaRuleInputs<'a> {
    pub query: &'a Tensor,
    pub key: &'a Tensor,
    pub value: &'a Tensor,
    pub g: &'a Tensor,
    pub beta: &'a Tensor,
}

/// Moves heads before time, casts to fp32, L2-normalises q/k and scales q.
fn prepare(inputs: &DeltaRuleInputs) -> (Tensor, Tensor, Tensor, Tensor, Tensor) {
    let to_heads_first = |x: &Tensor| x.transpose(1, 2).to_kind(Kind::Float).contiguous();
    let key_dim = *inputs.query.size().last().unwrap_or(&1) as f64;
    let query = l2_normalize(&to_heads_first(inputs.query), key_dim.powf(-0.5));
    let key = l2_normalize(&to_heads_first(inputs.key), 1.0);
    let value = to_heads_first(inputs.value);
    let beta = to_heads_first(inputs.beta);
    let g = to_heads_first(inputs.g);
    (query, key, value, g, beta)
}

/// `factor · x / sqrt(sum(x²) + 1e-6)` over the last dimension (flash-linear-attention's
/// l2norm, then the query's scale).
///
/// With `D` the dimension, `sum(x²) + ε = D·(mean(x²) + ε/D)`, so this is the RMS norm at
/// `ε/D` times `factor/√D`: on a GPU one fused norm kernel and a scale instead of five
/// elementwise ones.
fn l2_normalize(xs: &Tensor, factor: f64) -> Tensor {
    l2_normalize_as(RmsForm::for_device(xs.device()), xs, factor)
}

fn l2_normalize_as(form: RmsForm, xs: &Tensor, factor: f64) -> Tensor {
    let dim = *xs.size().last().expect("l2_normalize of a scalar") as f64;
    rms_norm_fp32_as(form, xs, None, 1e-6 / dim) * (factor / dim.sqrt())
}

/// The chunked form. Returns `[B, T, H, d_v]` in the kind of `query`.
pub fn chunked_gated_delta_rule(
    inputs: &DeltaRuleInputs,
    chunk_size: i64,
    solve: TriangularSolve,
) -> Tensor {
    let output_kind = inputs.query.kind();
    let (query, key, value, g, beta) = prepare(inputs);
    let [batch, heads, seq_len, k_dim] = query.size()[..] else {
        unreachable!("query is 4-D")
    };
    let v_dim = value.size()[3];
    let pad = (chunk_size - seq_len % chunk_size) % chunk_size;
    let padded_len = seq_len + pad;
    let n_chunks = padded_len / chunk_size;
    let pad_time = |x: &Tensor| x.constant_pad_nd([0, 0, 0, pad]);
    let (query, key, value) = (pad_time(&query), pad_time(&key), pad_time(&value));
    let (beta, g) = (beta.constant_pad_nd([0, pad]), g.constant_pad_nd([0, pad]));

    // `[B, H, T_padded, d_v]` -> `[B, T, H, d_v]` in the inputs' kind.
    let finish = |outputs: Tensor| {
        outputs
            .narrow(2, 0, seq_len)
            .transpose(1, 2)
            .contiguous()
            .to_kind(output_kind)
    };
    let cum_decay = g
        .reshape([batch, heads, n_chunks, chunk_size])
        .cumsum(-1, Kind::Float);

    if n_chunks == 1 && solve == TriangularSolve::Fused {
        let rows = |x: &Tensor| x.reshape([batch * heads, chunk_size, -1]);
        // Like any tch operator, a failure here is a panic (a bad shape or device).
        let fused = crate::aten_ext::delta_rule_single_chunk(
            &rows(&query),
            &rows(&key),
            &rows(&value),
            &cum_decay.reshape([batch * heads, chunk_size]),
            &beta.reshape([batch * heads, chunk_size]),
        )
        .unwrap_or_else(|error| panic!("{error}"));
        return finish(fused.reshape([batch, heads, chunk_size, v_dim]));
    }
    let v_beta = &value * beta.unsqueeze(-1);
    let k_beta = &key * beta.unsqueeze(-1);
    let chunked = |x: &Tensor| x.reshape([batch, heads, n_chunks, chunk_size, -1]);
    let (query, key, k_beta, v_beta) = (
        chunked(&query),
        chunked(&key),
        chunked(&k_beta),
        chunked(&v_beta),
    );
    // exp(c_i - c_j) for j <= i, zero above the diagonal.
    let strictly_upper =
        Tensor::ones([chunk_size, chunk_size], (Kind::Bool, query.device())).triu(1);
    let pairwise_decay = (cum_decay.unsqueeze(-1) - cum_decay.unsqueeze(-2))
        .masked_fill(&strictly_upper, f64::NEG_INFINITY)
        .exp();
    let key_t = key.transpose(-1, -2);
    let ut_system = k_beta.matmul(&key_t) * &pairwise_decay;
    let intra_chunk = query.matmul(&key_t) * &pairwise_decay;
    // (I + strictly_lower(A))⁻¹ applied to the right-hand sides; both forms ignore A's diagonal.
    let inverse =
        (solve == TriangularSolve::BlockedInverse).then(|| unit_lower_inverse(&ut_system));
    let apply_ut = |rhs: &Tensor| match &inverse {
        Some(inverse) => inverse.matmul(rhs),
        None => ut_system.linalg_solve_triangular(rhs, false, true, true),
    };
    let new_values = apply_ut(&v_beta);
    if n_chunks == 1 {
        // The state is zero throughout: the output is the intra-chunk term alone.
        return finish(intra_chunk.matmul(&new_values).squeeze_dim(2));
    }
    let decayed_k_beta = &k_beta * cum_decay.exp().unsqueeze(-1);
    let k_cum_decay = apply_ut(&decayed_k_beta);

    let query = &query * cum_decay.exp().unsqueeze(-1);
    let last = cum_decay.narrow(-1, chunk_size - 1, 1);
    let key = &key * (&last - &cum_decay).exp().unsqueeze(-1);
    let chunk_decay = last.exp().unsqueeze(-1); // [B, H, N, 1, 1]

    let mut state = Tensor::zeros([batch, heads, k_dim, v_dim], (Kind::Float, query.device()));
    let mut outputs = Vec::with_capacity(n_chunks as usize);
    for i in 0..n_chunks {
        let v_new = new_values.select(2, i) - k_cum_decay.select(2, i).matmul(&state);
        let inter = query.select(2, i).matmul(&state);
        outputs.push(inter + intra_chunk.select(2, i).matmul(&v_new));
        state =
            &state * chunk_decay.select(2, i) + key.select(2, i).transpose(-1, -2).matmul(&v_new);
    }
    finish(Tensor::cat(&outputs, 2))
}

/// The token-by-token definition. Returns `[B, T, H, d_v]` in the kind of `query`.
pub fn recurrent_gated_delta_rule(inputs: &DeltaRuleInputs) -> Tensor {
    let output_kind = inputs.query.kind();
    let (query, key, value, g, beta) = prepare(inputs);
    let [batch, heads, seq_len, k_dim] = query.size()[..] else {
        unreachable!("query is 4-D")
    };
    let v_dim = value.size()[3];
    let mut state = Tensor::zeros([batch, heads, k_dim, v_dim], (Kind::Float, query.device()));
    let mut outputs = Vec::with_capacity(seq_len as usize);
    for t in 0..seq_len {
        let q_t = query.select(2, t);
        let k_t = key.select(2, t);
        let v_t = value.select(2, t);
        state = &state * g.select(2, t).exp().unsqueeze(-1).unsqueeze(-1);
        let remembered = (&state * k_t.unsqueeze(-1)).sum_dim_intlist(-2, false, Kind::Float);
        let delta = (v_t - remembered) * beta.select(2, t).unsqueeze(-1);
        state = &state + k_t.unsqueeze(-1) * delta.unsqueeze(-2);
        outputs.push((&state * q_t.unsqueeze(-1)).sum_dim_intlist(-2, false, Kind::Float));
    }
    Tensor::stack(&outputs, 2)
        .transpose(1, 2)
        .contiguous()
        .to_kind(output_kind)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::max_abs_diff;
    use tch::Device;

    fn random_inputs(seq_len: i64, seed: i64) -> [Tensor; 5] {
        tch::manual_seed(seed);
        let opts = (Kind::Float, Device::Cpu);
        let (b, h, dk, dv) = (2, 3, 8, 6);
        let query = Tensor::randn([b, seq_len, h, dk], opts);
        let key = Tensor::randn([b, seq_len, h, dk], opts);
        let value = Tensor::randn([b, seq_len, h, dv], opts);
        // Decays spread from ~0.5 to ~1 per step, like trained models.
        let g = -(Tensor::rand([b, seq_len, h], opts) * 0.7);
        let beta = Tensor::rand([b, seq_len, h], opts);
        [query, key, value, g, beta]
    }

    fn as_inputs(tensors: &[Tensor; 5]) -> DeltaRuleInputs<'_> {
        let [query, key, value, g, beta] = tensors;
        DeltaRuleInputs {
            query,
            key,
            value,
            g,
            beta,
        }
    }

    #[test]
    fn l2_normalize_is_the_flash_linear_attention_formula_with_its_gradient() {
        tch::manual_seed(3);
        // Rows of very different norms, one nearly zero, where ε matters.
        let scales = Tensor::from_slice(&[1e-4f32, 0.1, 1.0, 30.0]).reshape([4, 1]);
        let x =
            (Tensor::randn([4, 16], (Kind::Float, Device::Cpu)) * scales).set_requires_grad(true);
        let reference =
            &x * ((&x * &x).sum_dim_intlist(-1, true, Kind::Float) + 1e-6).rsqrt() * 0.25;
        let upstream = Tensor::randn_like(&reference);
        let grad = |y: &Tensor| {
            Tensor::run_backward(&[(y * &upstream).sum(Kind::Float)], &[&x], false, false).remove(0)
        };
        let expected = grad(&reference);
        for form in [RmsForm::Fused, RmsForm::Explicit] {
            let normed = l2_normalize_as(form, &x, 0.25);
            let diff = max_abs_diff(&normed, &reference);
            assert!(diff < 1e-6, "{form:?} forward: max |diff| {diff}");
            let got = grad(&normed);
            let relative = max_abs_diff(&got, &expected) / expected.abs().max().double_value(&[]);
            assert!(
                relative < 1e-5,
                "{form:?} gradient: relative error {relative}"
            );
        }
    }

    #[test]
    fn chunked_matches_recurrent_for_lengths_around_the_chunk() {
        let mut worst = 0.0f64;
        for (seq_len, chunk) in [
            (1, 4),
            (5, 4),
            (8, 4),
            (13, 4),
            (64, 64),
            (70, 64),
            (130, 64),
            // One chunk of a whole sequence, as a GPU runs up to 256 tokens.
            (13, 16),
            (200, 256),
            (256, 256),
        ] {
            let tensors = random_inputs(seq_len, seq_len);
            let inputs = as_inputs(&tensors);
            let recurrent = recurrent_gated_delta_rule(&inputs);
            for solve in [
                TriangularSolve::Substitution,
                TriangularSolve::BlockedInverse,
            ] {
                let chunked = chunked_gated_delta_rule(&inputs, chunk, solve);
                assert_eq!(chunked.size(), vec![2, seq_len, 3, 6]);
                let diff = max_abs_diff(&chunked, &recurrent);
                assert!(
                    diff < 1e-5,
                    "T={seq_len} chunk={chunk} {solve:?}: max |diff| = {diff}"
                );
                worst = worst.max(diff);
            }
        }
        eprintln!(
            "chunked vs recurrent gated delta rule: max |diff| {worst:.3e} over 10 lengths, both solves"
        );
    }

    #[test]
    fn the_blocked_inverse_inverts_unit_lower_triangular_systems() {
        tch::manual_seed(5);
        for size in [1, 4, 16, 24, 64, 150, 192] {
            // Entries like the UT system's: |k_i·k_j| ≤ 1 scaled by β and decays ≤ 1.
            let system = Tensor::rand([2, 3, size, size], (Kind::Float, Device::Cpu)) * 0.6 - 0.3;
            let inverse = unit_lower_inverse(&system);
            assert_eq!(inverse.size(), vec![2, 3, size, size]);
            let eye = Tensor::eye(size, (Kind::Float, Device::Cpu));
            let solved = system.linalg_solve_triangular(&eye.expand_as(&system), false, true, true);
            let diff = max_abs_diff(&inverse, &solved);
            let scale = solved.abs().max().double_value(&[]);
            assert!(
                diff <= 1e-5 * scale.max(1.0),
                "C={size}: max |diff| {diff} (scale {scale})"
            );
            // Lower unit-triangular, whatever the input's diagonal and upper part held.
            assert!(max_abs_diff(&inverse.triu(1), &inverse.triu(1).zeros_like()) == 0.0);
            assert!(max_abs_diff(&inverse.diagonal(0, -2, -1), &eye.diagonal(0, -2, -1)) == 0.0);
        }
    }

    #[test]
    fn outputs_are_causal() {
        let [query, key, value, g, beta] = random_inputs(20, 7);
        let inputs = DeltaRuleInputs {
            query: &query,
            key: &key,
            value: &value,
            g: &g,
            beta: &beta,
        };
        let full = chunked_gated_delta_rule(&inputs, 8, TriangularSolve::Substitution);
        let value2 = value.copy();
        let _ = value2.narrow(1, 15, 5).fill_(3.0);
        let inputs2 = DeltaRuleInputs {
            value: &value2,
            ..inputs
        };
        let changed = chunked_gated_delta_rule(&inputs2, 8, TriangularSolve::Substitution);
        assert!(max_abs_diff(&full.narrow(1, 0, 15), &changed.narrow(1, 0, 15)) < 1e-6);
        assert!(max_abs_diff(&full.narrow(1, 15, 5), &changed.narrow(1, 15, 5)) > 1e-3);
    }

    #[test]
    fn gradients_flow_through_the_chunked_form() {
        let [query, key, value, g, beta] = random_inputs(10, 3);
        let query = query.set_requires_grad(true);
        let inputs = DeltaRuleInputs {
            query: &query,
            key: &key,
            value: &value,
            g: &g,
            beta: &beta,
        };
        chunked_gated_delta_rule(&inputs, 4, TriangularSolve::Substitution)
            .sum(Kind::Float)
            .backward();
        assert!(query.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }

    /// The fused form's edges: one token, a chunk exactly full, and padding inside the chunk.
    #[test]
    fn the_fused_chunk_matches_the_recurrence_at_its_edges() {
        for seq_len in [1, 63, 64, 100] {
            let tensors = random_inputs(seq_len, 11);
            let inputs = as_inputs(&tensors);
            let chunk = single_chunk_size(seq_len).unwrap();
            let fused = chunked_gated_delta_rule(&inputs, chunk, TriangularSolve::Fused);
            let recurrent = recurrent_gated_delta_rule(&inputs);
            assert_eq!(fused.size(), recurrent.size());
            let diff = max_abs_diff(&fused, &recurrent);
            assert!(diff < 1e-5, "T={seq_len}: max |diff| {diff}");
        }
    }

    #[test]
    fn short_sequences_are_one_chunk_on_a_gpu() {
        let gpu = tch::Device::Cuda(0);
        assert_eq!(chunk_size_for(1, gpu), 64);
        assert_eq!(chunk_size_for(64, gpu), 64);
        assert_eq!(chunk_size_for(65, gpu), 128);
        assert_eq!(chunk_size_for(256, gpu), 256);
        assert_eq!(chunk_size_for(257, gpu), CHUNK_SIZE);
        assert_eq!(chunk_size_for(200, tch::Device::Cpu), CHUNK_SIZE);
        assert_eq!(single_chunk_size(200), Some(256));
        assert_eq!(single_chunk_size(300), None);
    }

    /// One chunk and chunks of 64, by every solve, are the same function, gradients included
    /// (the fused form on the CPU: its autograd function and backward with the ATen forms of
    /// its two kernels).
    #[test]
    fn one_chunk_matches_chunks_of_64_with_gradients() {
        let run = |chunk: i64, solve: TriangularSolve| {
            let [query, key, value, g, beta] = random_inputs(150, 3);
            let leaves = [query, key, value, g, beta].map(|t| t.set_requires_grad(true));
            let inputs = DeltaRuleInputs {
                query: &leaves[0],
                key: &leaves[1],
                value: &leaves[2],
                g: &leaves[3],
                beta: &leaves[4],
            };
            let out = chunked_gated_delta_rule(&inputs, chunk, solve);
            (out.shallow_clone() * out.detach().sin())
                .sum(Kind::Float)
                .backward();
            let grads: Vec<Tensor> = leaves.iter().map(Tensor::grad).collect();
            (out.detach(), grads)
        };
        let (many, many_grads) = run(CHUNK_SIZE, TriangularSolve::Substitution);
        for (chunk, solve) in [
            (
                single_chunk_size(150).unwrap(),
                TriangularSolve::Substitution,
            ),
            (
                single_chunk_size(150).unwrap(),
                TriangularSolve::BlockedInverse,
            ),
            (CHUNK_SIZE, TriangularSolve::BlockedInverse),
            (single_chunk_size(150).unwrap(), TriangularSolve::Fused),
            (CHUNK_SIZE, TriangularSolve::Fused),
        ] {
            let (one, one_grads) = run(chunk, solve);
            assert!(max_abs_diff(&one, &many) < 1e-5, "{chunk} {solve:?}");
            for (name, (a, b)) in ["q", "k", "v", "g", "beta"]
                .iter()
                .zip(one_grads.iter().zip(&many_grads))
            {
                let diff = max_abs_diff(a, b);
                let scale = b.abs().max().double_value(&[]);
                assert!(
                    diff <= 1e-4 * scale.max(1.0),
                    "{chunk} {solve:?} d{name}: max |diff| {diff} (scale {scale})"
                );
            }
        }
    }
}
