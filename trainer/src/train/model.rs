//! The policy the trainer trains, SG-WAM or a baseline ([`crate::baselines`]), with its batch
//! builder and batch type: one loop, checkpoint format and data pipeline serve both.

use std::collections::HashMap;

use tch::{Device, Tensor};

use crate::baselines::{BaselineBatch, BaselineBatchBuilder, BaselinePolicy};
use crate::error::ModelError;
use crate::sgwam::batch::{BatchBuilder, TrainingSample};
use crate::sgwam::{SgWamPolicy, TrainingBatch};

/// The policy of a run (`model.kind`).
// One value a run: boxing the larger variant would save nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Policy {
    SgWam(SgWamPolicy),
    Baseline(BaselinePolicy),
}

impl Policy {
    /// The online parameters by name (everything the optimizer updates).
    pub fn variables(&self) -> HashMap<String, Tensor> {
        match self {
            Policy::SgWam(policy) => policy.vs.variables(),
            Policy::Baseline(policy) => policy.variables(),
        }
    }

    /// The EMA pathway's tensors by name, when the policy has one.
    pub fn ema_tensors(&self) -> Option<HashMap<String, Tensor>> {
        match self {
            Policy::SgWam(policy) => policy.ema.as_ref().map(|ema| ema.named_tensors()),
            Policy::Baseline(_) => None,
        }
    }

    /// The SG-WAM policy; `None` for a baseline.
    pub fn sgwam(&self) -> Option<&SgWamPolicy> {
        match self {
            Policy::SgWam(policy) => Some(policy),
            Policy::Baseline(_) => None,
        }
    }

    /// The SG-WAM policy, for code that only SG-WAM runs reach (its tests, the probe).
    pub fn expect_sgwam(&self) -> &SgWamPolicy {
        self.sgwam().expect("an SG-WAM policy (model.kind: sgwam)")
    }
}

/// Builds the batches of one policy kind.
#[allow(clippy::large_enum_variant)] // one value a run
pub enum ModelBatchBuilder {
    SgWam(BatchBuilder),
    Baseline(BaselineBatchBuilder),
}

/// One batch, of the kind its policy reads.
#[allow(clippy::large_enum_variant)] // a few batches in flight, each megabytes of tensors
#[derive(Debug)]
pub enum ModelBatch {
    SgWam(TrainingBatch),
    Baseline(BaselineBatch),
}

impl ModelBatchBuilder {
    pub fn build(
        &self,
        samples: &[TrainingSample],
        device: Device,
    ) -> Result<ModelBatch, ModelError> {
        Ok(match self {
            ModelBatchBuilder::SgWam(builder) => ModelBatch::SgWam(builder.build(samples, device)?),
            ModelBatchBuilder::Baseline(builder) => {
                ModelBatch::Baseline(builder.build(samples)?.to_device(device))
            }
        })
    }
}

impl ModelBatch {
    /// Every tensor on `device`.
    pub fn to_device(self, device: Device) -> Self {
        match self {
            ModelBatch::SgWam(batch) => ModelBatch::SgWam(batch.to_device(device)),
            ModelBatch::Baseline(batch) => ModelBatch::Baseline(batch.to_device(device)),
        }
    }

    /// Every tensor in page-locked host memory.
    pub fn pinned(self, device: Device) -> Self {
        match self {
            ModelBatch::SgWam(batch) => ModelBatch::SgWam(batch.pinned(device)),
            ModelBatch::Baseline(batch) => ModelBatch::Baseline(batch.pinned(device)),
        }
    }

    /// Samples in the batch (never zero: the builders refuse an empty one).
    #[allow(clippy::len_without_is_empty)]
    pub fn len(&self) -> i64 {
        match self {
            ModelBatch::SgWam(batch) => batch.actions.size()[0],
            ModelBatch::Baseline(batch) => batch.actions.size()[0],
        }
    }
}
