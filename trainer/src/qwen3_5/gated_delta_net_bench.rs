//! Where one Gated DeltaNet layer spends its forward and backward: the whole layer, then each
//! stage alone on inputs of its shape (projections, each form of the causal convolution, the
//! delta rule, gated norm and output projection), and the forward alone without gradients as
//! the EMA pass runs it. The stages are the layer's own methods, so the pieces time exactly
//! what the layer runs.

use tch::{Device, Kind, Tensor, nn};

use super::config::Qwen3_5Config;
use super::delta_rule_bench::mean_ms;
use super::gated_delta_net::{ConvForm, GatedDeltaNet};

/// One timed piece: its name and mean milliseconds per call.
#[derive(Debug, Clone)]
pub struct PieceTiming {
    pub name: &'static str,
    pub ms: f64,
}

/// Backward of the sum of squares of `outputs` (fp32), the pieces' common loss.
fn backward(outputs: &[&Tensor]) {
    outputs
        .iter()
        .map(|t| t.to_kind(Kind::Float).square().sum(Kind::Float))
        .reduce(|a, b| a + b)
        .expect("at least one output")
        .backward();
}

/// A fresh leaf like `t` that takes gradients.
fn leaf(t: &Tensor) -> Tensor {
    t.detach().copy().set_requires_grad(true)
}

/// Times the layer of `config` (random weights in `kind`) on `batch` x `seq` tokens.
pub fn time_layer(
    config: &Qwen3_5Config,
    batch: i64,
    seq: i64,
    kind: Kind,
    device: Device,
    warmup: u32,
    iterations: u32,
) -> Vec<PieceTiming> {
    tch::manual_seed(0);
    let mut vs = nn::VarStore::new(device);
    let layer = GatedDeltaNet::new(vs.root() / "linear_attn", config);
    vs.set_kind(kind);
    let hidden = config.text_config.hidden_size;
    let xs = (Tensor::randn([batch, seq, hidden], (Kind::Float, device)) * 0.5).to_kind(kind);
    let time = |pass: &mut dyn FnMut()| mean_ms(device, warmup, iterations, pass);

    // Inputs of each stage, as the layer makes them.
    let projected = tch::no_grad(|| layer.project(&xs));
    let mixed = tch::no_grad(|| layer.causal_conv(&projected.mixed, ConvForm::Conv1d));
    let core = tch::no_grad(|| layer.delta_rule(&mixed, &projected.beta, &projected.g));

    let mut rows = Vec::new();
    let mut push = |name: &'static str, ms: f64| rows.push(PieceTiming { name, ms });
    let input = leaf(&xs);
    push(
        "layer, forward + backward",
        time(&mut || backward(&[&layer.forward(&input, None)])),
    );
    push(
        "layer, forward without gradients (the EMA pass)",
        time(&mut || {
            let _ = tch::no_grad(|| layer.forward(&xs, None));
        }),
    );
    push(
        "projections (qkv, z, b, a), forward + backward",
        time(&mut || {
            let p = layer.project(&input);
            backward(&[&p.mixed, &p.gate, &p.beta, &p.g]);
        }),
    );
    for (name, form) in [
        ("causal conv + SiLU, conv1d", ConvForm::Conv1d),
        ("causal conv + SiLU, shifted sums", ConvForm::ShiftedSums),
    ] {
        let channels = leaf(&projected.mixed);
        push(
            name,
            time(&mut || backward(&[&layer.causal_conv(&channels, form)])),
        );
    }
    let (rule_in, beta, g) = (leaf(&mixed), leaf(&projected.beta), leaf(&projected.g));
    push(
        "delta rule (with the head split), forward + backward",
        time(&mut || backward(&[&layer.delta_rule(&rule_in, &beta, &g)])),
    );
    let (core, gate) = (leaf(&core), leaf(&projected.gate));
    push(
        "gated RMSNorm + output projection, forward + backward",
        time(&mut || backward(&[&layer.output(&core, &gate)])),
    );
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_piece_of_the_layer_is_timed() {
        let config = Qwen3_5Config::preset("tiny-2d").unwrap();
        let rows = time_layer(&config, 2, 20, Kind::Float, Device::Cpu, 0, 1);
        assert_eq!(rows.len(), 7);
        for row in &rows {
            assert!(row.ms > 0.0 && row.ms.is_finite(), "{row:?}");
        }
        assert!(rows.iter().any(|r| r.name.contains("shifted sums")));
    }
}
