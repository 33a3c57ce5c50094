//! Training from a `sgwam-dataset` store: the simulator writes a synthetic store, the trainer
//! reads it through the loader, and a resumed run continues the data stream exactly.

use sgwam_dataset::synth::{SynthConfig, write_synthetic_store};
use sgwam_trainer::train::config::DataConfig;
use sgwam_trainer::train::{MemorySink, NoHooks, TrainConfig, Trainer};
use tch::Device;

fn config(url: &str, steps: u64) -> TrainConfig {
    let mut config = TrainConfig::demo();
    config.model.geometry.enabled = false; // tests/teacher_cache_training.rs covers L_geo
    config.train.total_steps = steps;
    config.train.batch_size = 2;
    config.optim.warmup_steps = 0;
    config.data = serde_json::from_value(serde_json::json!({
        "kind": "store", "url": url, "image_size": 64, "threads": 2
    }))
    .unwrap();
    assert!(matches!(config.data, DataConfig::Store { .. }));
    config
}

#[test]
fn trains_from_a_synthetic_store_and_resumes_its_cursor_exactly() {
    let root = std::env::temp_dir().join(format!("sgwam-store-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let store = root.join("store");
    let url = store.to_str().unwrap().to_string();
    let synth = SynthConfig {
        episodes: 4,
        image_size: 64,
        ..Default::default()
    };
    write_synthetic_store(&url, &synth, |_| {}).unwrap();

    let mut straight = Trainer::new(config(&url, 4), Device::Cpu).unwrap();
    let mut sink = MemorySink::default();
    straight.run(&mut sink, None, &mut NoHooks).unwrap();
    assert_eq!(sink.records.len(), 4);
    assert!(
        sink.records
            .iter()
            .all(|m| m.loss_total.is_finite() && m.loss_pred.is_some())
    );

    let checkpoints = root.join("checkpoints");
    let mut first = Trainer::new(config(&url, 4), Device::Cpu).unwrap();
    first.train_step().unwrap();
    first.train_step().unwrap();
    first
        .save_checkpoint(&sgwam_trainer::checkpoint::CheckpointRoot::local(
            &checkpoints,
        ))
        .unwrap();
    let mut resumed = Trainer::new(config(&url, 4), Device::Cpu).unwrap();
    resumed
        .resume(
            &sgwam_trainer::checkpoint::latest_valid(&checkpoints)
                .unwrap()
                .unwrap(),
        )
        .unwrap();
    resumed
        .run(&mut MemorySink::default(), None, &mut NoHooks)
        .unwrap();
    for (name, tensor) in straight.policy.variables() {
        assert!(
            tensor.equal(&resumed.policy.variables()[&name]),
            "{name} differs after resume"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_store_with_the_geometry_loss_on_needs_a_teacher_cache() {
    let mut bad = config("/nonexistent", 1);
    bad.model.geometry.enabled = true;
    let err = bad.validate().unwrap_err().to_string();
    assert!(err.contains("data.teacher_cache"), "{err}");
    assert!(err.contains("sgwam-dataset teacher-cache"), "{err}");
}
