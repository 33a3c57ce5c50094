//! Training SG-WAM: the typed configuration, the loop, metrics sinks, gradient
//! synchronisation, and a self-contained generated data source.

pub mod config;
pub mod device_step;
pub mod flops;
pub mod generated;
pub mod grad_sync;
pub mod metrics;
pub mod model;
pub mod phases;
pub mod prefetch;
pub mod probe;
pub mod store_source;
pub mod trainer;

pub use config::{Precision, StepExecution, TrainConfig};
pub use grad_sync::{GradientSync, SingleProcess};
pub use metrics::{JsonlSink, MemorySink, MetricsSink, StepMetrics};
pub use trainer::{
    LaunchedStep, NoHooks, RunHooks, RunOutcome, SampleSource, StepControl, Trainer, TrainerState,
};
#[cfg(test)]
mod tests;
