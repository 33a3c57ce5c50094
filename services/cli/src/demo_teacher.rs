//! The demo's data and geometry teacher: `sgwam-dataset` (a sibling binary, so the CLI stays
//! free of libtorch) writes a small synthetic store of the tabletop simulator, a VGGT
//! teacher of the real architecture with RANDOM weights (no weights can be downloaded here),
//! and that teacher's feature cache of the store, which the job's geometry loss reads.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, bail};

/// Episodes of the demo store (about 75 frames each at 128 × 128).
const EPISODES: &str = "4";
/// The teacher preset: the tiny width and depth of the architecture at a 224 × 224 input,
/// so that computing the cache takes seconds on two CPU cores (VGGT-1B uses 518).
pub const TEACHER_PRESET: &str = "tiny-224";

/// Where the demo's data is.
#[derive(Debug, Clone)]
pub struct DemoData {
    pub store_url: String,
    pub teacher_cache_url: String,
}

/// Writes the store, the random teacher and its cache under `dir`, printing each step.
pub fn prepare(dir: &Path, sgwam_dataset: &Path) -> anyhow::Result<DemoData> {
    let started = Instant::now();
    let store = dir.join("store");
    let teacher = dir.join("teacher-random-vggt");
    let store_url = store
        .to_str()
        .context("a UTF-8 demo directory")?
        .to_string();
    let teacher_dir = teacher.to_str().context("a UTF-8 demo directory")?;
    let synth = run(
        sgwam_dataset,
        &[
            "synth",
            "--out",
            &store_url,
            "--episodes",
            EPISODES,
            "--image-size",
            "128",
        ],
    )?;
    println!("demo: {}", last_line(&synth));
    run(
        sgwam_dataset,
        &[
            "teacher-init",
            "--out",
            teacher_dir,
            "--preset",
            TEACHER_PRESET,
        ],
    )?;
    println!(
        "demo: geometry teacher = VGGT aggregator architecture, preset {TEACHER_PRESET}, \
         RANDOM weights (a stand-in: VGGT-1B's weights cannot be downloaded here)"
    );
    let cache = run(
        sgwam_dataset,
        &[
            "teacher-cache",
            "--store",
            &store_url,
            "--teacher",
            teacher_dir,
            "--device",
            "cpu",
            "--batch-size",
            "16",
        ],
    )?;
    let teacher_cache_url =
        teacher_cache_url(&cache).context("sgwam-dataset teacher-cache printed no cache URL")?;
    println!(
        "demo: teacher features of every main-view frame cached at {teacher_cache_url} \
         ({:.0} s for store, teacher and cache)",
        started.elapsed().as_secs_f64()
    );
    Ok(DemoData {
        store_url,
        teacher_cache_url,
    })
}

/// The cache URL of the `teacher cache: URL (...)` line that `sgwam-dataset teacher-cache` and
/// `sgwam-dataset synth --geometry-teacher` print.
pub fn teacher_cache_url(output: &str) -> Option<String> {
    output
        .lines()
        .find_map(|line| line.strip_prefix("teacher cache: "))
        .and_then(|rest| rest.split(" (").next())
        .filter(|url| !url.is_empty())
        .map(str::to_string)
}

/// Runs `sgwam-dataset args` and returns its standard output; fails with its output.
fn run(binary: &Path, args: &[&str]) -> anyhow::Result<String> {
    let output = Command::new(binary)
        .args(args)
        .output()
        .with_context(|| format!("starting {}", binary.display()))?;
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    if !output.status.success() {
        bail!(
            "sgwam-dataset {} failed ({}):\n{stdout}{}",
            args.first().copied().unwrap_or_default(),
            output.status,
            String::from_utf8_lossy(&output.stderr)
        );
    }
    Ok(stdout)
}

fn last_line(text: &str) -> &str {
    text.lines().last().unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cache_url_is_read_from_its_line() {
        let synth = "wrote runs/store: 8 episodes, 600 frames, 40 tasks, 1 shards\n\
                     teacher cache: runs/store/teacher-cache/ab12 (simulator geometry teacher, \
                     [64, 64] per frame); set it as the job's teacher_cache_url\n";
        assert_eq!(
            teacher_cache_url(synth).as_deref(),
            Some("runs/store/teacher-cache/ab12")
        );
        assert_eq!(teacher_cache_url("wrote runs/store: 8 episodes\n"), None);
    }
}
