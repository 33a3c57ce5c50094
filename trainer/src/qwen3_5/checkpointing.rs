//! Activation checkpointing for tch, which has no custom autograd functions to hide a
//! recomputation inside one backward pass.
//!
//! A checkpointed run of blocks goes forward under `no_grad`, keeping only each block's
//! input, and hands the rest of the model its output as a fresh leaf that requires grad.
//! The loss's backward pass then stops at that leaf, leaving the output's gradient in it;
//! [`Recompute::backward`] then walks the checkpointed runs newest first: each block is run
//! again from its saved input (a leaf too), and `(output · grad).sum()` is back-propagated,
//! which gives exactly the vector-Jacobian product: it accumulates the block's parameter
//! gradients and leaves the gradient of its input in the input leaf, for the block before.
//! The first block's gradient finally flows into the graph that produced the run's input
//! (embeddings, the vision tower, the dynamics tokens).
//!
//! The blocks must compute the same values twice: they have no dropout or other randomness.

use tch::{Kind, Tensor};

pub use sgwam_config::train::ActivationCheckpointing;

type Deferred<'a> = Box<dyn FnOnce() + 'a>;

/// The checkpointed runs of one forward pass, waiting for their backward halves.
#[derive(Default)]
pub struct Recompute<'a> {
    runs: Vec<Deferred<'a>>,
}

impl<'a> Recompute<'a> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Back-propagates `loss` through the whole model: the part outside the checkpointed
    /// runs first, then the runs, newest first.
    pub fn backward(self, loss: &Tensor) {
        loss.backward();
        for run in self.runs.into_iter().rev() {
            run();
        }
    }

    /// Runs `count` blocks, `block(i, x)`, over `input` keeping only each block's input, and
    /// returns the last block's output as a leaf that requires grad. Their backward half
    /// runs in [`Self::backward`].
    pub fn blocks(
        &mut self,
        input: &Tensor,
        count: usize,
        block: impl Fn(usize, &Tensor) -> Tensor + 'a,
    ) -> Tensor {
        let mut saved = Vec::with_capacity(count);
        let output = tch::no_grad(|| {
            let mut hidden = input.detach();
            for i in 0..count {
                let next = block(i, &hidden);
                saved.push(hidden);
                hidden = next;
            }
            hidden
        });
        let output = output.set_requires_grad(true);
        let leaf = output.shallow_clone();
        let input = input.shallow_clone();
        self.runs.push(Box::new(move || {
            let mut grad = leaf.grad();
            for i in (0..count).rev() {
                if !grad.defined() {
                    return;
                }
                let x = saved
                    .pop()
                    .expect("one saved input per block")
                    .set_requires_grad(true);
                let y = block(i, &x);
                vjp(&y, &grad);
                grad = x.grad();
            }
            if grad.defined() && input.requires_grad() {
                vjp(&input, &grad);
            }
        }));
        output
    }
}

/// Back-propagates `grad` into the graph that produced `output`.
fn vjp(output: &Tensor, grad: &Tensor) {
    (output * grad).sum(Kind::Float).backward();
}

#[cfg(test)]
mod tests {
    use tch::{Device, nn, nn::Module};

    use super::*;

    /// Three linear+tanh blocks after a linear stem: gradients of every parameter with and
    /// without checkpointing the blocks.
    #[test]
    fn recomputed_blocks_give_the_gradients_of_the_plain_backward() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let stem = nn::linear(vs.root() / "stem", 5, 6, Default::default());
        let blocks: Vec<nn::Linear> = (0..3)
            .map(|i| nn::linear(vs.root() / "block" / i, 6, 6, Default::default()))
            .collect();
        let head = nn::linear(vs.root() / "head", 6, 2, Default::default());
        let x = Tensor::randn([4, 5], (Kind::Float, Device::Cpu));
        let block = |i: usize, h: &Tensor| h + blocks[i].forward(h).tanh();
        let gradients = |vs: &nn::VarStore| {
            let mut named: Vec<(String, Tensor)> = vs
                .variables()
                .into_iter()
                .map(|(n, t)| (n, t.grad().copy()))
                .collect();
            named.sort_by(|a, b| a.0.cmp(&b.0));
            named
        };

        let mut h = stem.forward(&x);
        for i in 0..3 {
            h = block(i, &h);
        }
        head.forward(&h).square().sum(Kind::Float).backward();
        let plain = gradients(&vs);
        vs.variables()
            .values()
            .for_each(|t| t.shallow_clone().zero_grad());

        let mut recompute = Recompute::new();
        let h = recompute.blocks(&stem.forward(&x), 3, block);
        assert!(h.is_leaf() && h.requires_grad());
        let loss = head.forward(&h).square().sum(Kind::Float);
        recompute.backward(&loss);
        let checkpointed = gradients(&vs);

        assert_eq!(plain.len(), 10); // stem, three blocks and head: weight and bias each
        for ((name, a), (_, b)) in plain.iter().zip(&checkpointed) {
            let diff = (a - b).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "`{name}`: gradients differ by {diff}");
            assert!(
                a.abs().sum(Kind::Float).double_value(&[]) > 0.0,
                "`{name}` got none"
            );
        }
    }
}
