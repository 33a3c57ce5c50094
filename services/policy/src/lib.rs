//! Policy serving and closed-loop evaluation of SG-WAM checkpoints.
//!
//! - [`batcher`]: one thread owns the deployed policy and answers concurrent requests in
//!   batched forward passes;
//! - [`service`]: `sgwam.v1.PolicyService` (Infer, GetPolicyInfo) over it;
//! - [`eval`]: LIBERO-shaped suites on the synthetic simulator, success rates with Wilson
//!   intervals, image strips of rollouts;
//! - [`perturb`]: the seven LIBERO-Plus perturbation kinds on that simulator.
//!
//! Both paths call [`sgwam_trainer::serving::ServedPolicy::predict`], so what is evaluated is
//! what is served.

pub mod batcher;
pub mod eval;
pub mod perturb;
pub mod service;
