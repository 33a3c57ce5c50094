//! Which checkpoints a run keeps: the latest N, plus the best K by a metric. The trainer
//! applies the policy after each checkpoint (its `checkpoint::apply_retention`); it never
//! removes the newest checkpoint.

use serde::{Deserialize, Serialize};

/// Whether a smaller or larger metric value is better.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MetricGoal {
    Minimize,
    Maximize,
}

/// Keep the `count` checkpoints with the best value of `metric`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeepBest {
    /// A metric name as the dashboard shows it, e.g. `loss/total`.
    pub metric: String,
    pub goal: MetricGoal,
    pub count: u32,
}

/// Which checkpoints survive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetentionPolicy {
    /// The newest checkpoints kept; 0 keeps every checkpoint (and ignores `keep_best`).
    pub keep_last: u32,
    /// Checkpoints kept for their metric, besides the newest ones.
    pub keep_best: Option<KeepBest>,
}

impl Default for RetentionPolicy {
    /// Determined keeps the latest and the best checkpoint of a trial; we keep the latest
    /// two so that a checkpoint damaged after its commit still has a valid predecessor.
    fn default() -> Self {
        Self {
            keep_last: 2,
            keep_best: None,
        }
    }
}

impl RetentionPolicy {
    /// Checks the policy; the error is (field, what is wrong).
    pub fn validate(&self) -> Result<(), (&'static str, &'static str)> {
        if let Some(best) = &self.keep_best {
            if best.metric.trim().is_empty() {
                return Err(("keep_best.metric", "must name a metric, e.g. loss/total"));
            }
            if best.count == 0 {
                return Err(("keep_best.count", "must be at least 1"));
            }
        }
        Ok(())
    }

    /// The steps to keep among `steps` (ascending), given each step's metric value.
    pub fn steps_to_keep(&self, steps: &[(u64, Option<f64>)]) -> Vec<u64> {
        if self.keep_last == 0 {
            return steps.iter().map(|(step, _)| *step).collect();
        }
        let mut keep: Vec<u64> = steps
            .iter()
            .rev()
            .take(self.keep_last as usize)
            .map(|(step, _)| *step)
            .collect();
        if let Some(best) = &self.keep_best {
            let mut scored: Vec<(u64, f64)> = steps
                .iter()
                .filter_map(|(step, value)| value.filter(|v| v.is_finite()).map(|v| (*step, v)))
                .collect();
            // Best first; among equal values the newer checkpoint wins.
            scored.sort_by(|a, b| {
                let order = match best.goal {
                    MetricGoal::Minimize => a.1.total_cmp(&b.1),
                    MetricGoal::Maximize => b.1.total_cmp(&a.1),
                };
                order.then(b.0.cmp(&a.0))
            });
            keep.extend(
                scored
                    .iter()
                    .take(best.count as usize)
                    .map(|(step, _)| *step),
            );
        }
        keep.sort_unstable();
        keep.dedup();
        keep
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(keep_last: u32, best: Option<(MetricGoal, u32)>) -> RetentionPolicy {
        RetentionPolicy {
            keep_last,
            keep_best: best.map(|(goal, count)| KeepBest {
                metric: "loss/total".into(),
                goal,
                count,
            }),
        }
    }

    #[test]
    fn keeps_latest_and_best_by_goal() {
        let steps = [
            (10, Some(3.0)),
            (20, Some(1.0)),
            (30, Some(2.0)),
            (40, Some(0.5)),
            (50, Some(4.0)),
            (60, Some(5.0)),
        ];
        assert_eq!(policy(2, None).steps_to_keep(&steps), vec![50, 60]);
        assert_eq!(
            policy(1, Some((MetricGoal::Minimize, 2))).steps_to_keep(&steps),
            vec![20, 40, 60]
        );
        assert_eq!(
            policy(1, Some((MetricGoal::Maximize, 1))).steps_to_keep(&steps),
            vec![60]
        );
        assert_eq!(policy(0, None).steps_to_keep(&steps).len(), 6);
    }

    #[test]
    fn missing_and_non_finite_metrics_never_count_as_best() {
        let steps = [
            (1, None),
            (2, Some(f64::NAN)),
            (3, Some(9.0)),
            (4, Some(8.0)),
        ];
        assert_eq!(
            policy(1, Some((MetricGoal::Minimize, 1))).steps_to_keep(&steps),
            vec![4]
        );
        assert_eq!(
            policy(1, Some((MetricGoal::Maximize, 1))).steps_to_keep(&steps),
            vec![3, 4]
        );
    }

    #[test]
    fn invalid_policies_name_the_field() {
        let mut bad = policy(1, Some((MetricGoal::Minimize, 0)));
        assert_eq!(bad.validate().unwrap_err().0, "keep_best.count");
        bad.keep_best.as_mut().unwrap().count = 1;
        bad.keep_best.as_mut().unwrap().metric = " ".into();
        assert_eq!(bad.validate().unwrap_err().0, "keep_best.metric");
    }
}
