//! The dashboard in a real headless browser (Debian's chromium): an in-process coordinator
//! serves the page and its JSON API on loopback; the test writes metrics into its store as
//! workers would, and drives the page over the DevTools protocol.
//!
//! What it checks, from what the page says it drew (data attributes on each chart):
//! - a running job's curves are drawn, downsampled to the budget with min/max kept, as one
//!   branch across a restart (the dead run's points past the resume step are not drawn) with
//!   the restart marked;
//! - new steps written while the page is open appear through the page's own polling, which
//!   asks only for the steps after the last one it has;
//! - smoothing and the log scale redraw; a drag zooms and the window is fetched again at the
//!   full budget (no longer downsampled);
//! - a sweep's trials are overlaid in one chart per metric, its table has one row per trial and
//!   its parallel-coordinates plot one line per trial.
//!
//! Screenshots of the job and sweep views are written under `target/dashboard/` and checked to
//! be PNGs.

#[path = "support/cdp.rs"]
mod cdp;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use cdp::Browser;
use serde_json::Value;
use sgwam_coordinator::CoordinatorConfig;
use sgwam_coordinator::ids::JobId;
use sgwam_coordinator::job_state::JobState;
use sgwam_coordinator::server::{RunningCoordinator, start_with_store};
use sgwam_coordinator::store::{JobStore, JobUpdate, MetricSample, NewJob, RunRecord, SqlJobStore};
use sgwam_proto::v1::sweep_service_client::SweepServiceClient;
use sgwam_proto::v1::{
    JobSpec, SearchMethod, SearchParameter, SubmitSweepRequest, SweepSpec, TrainingConfig,
};

const TOKEN: &str = "dashboard-test-token";
const WAIT: Duration = Duration::from_secs(30);
/// Steps of the restarted job: run 0 logs 1..=2000 and dies, run 1 resumes from the
/// checkpoint at 1500 and logs 1501..=3000.
const RESUME_STEP: u64 = 1500;
const DEAD_RUN_LAST: u64 = 2000;
const LAST_STEP: u64 = 3000;

fn screenshot_dir() -> PathBuf {
    // target/<profile>/deps/<test> -> target/dashboard
    let exe = std::env::current_exe().unwrap();
    let target = exe.ancestors().nth(3).unwrap().to_path_buf();
    let dir = target.join("dashboard");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A deterministic wiggle in [-1, 1] per (step, salt).
fn noise(step: u64, salt: u64) -> f64 {
    let mut hash =
        step.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ salt.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    hash ^= hash >> 31;
    hash = hash.wrapping_mul(0x94D0_49BB_1331_11EB);
    hash ^= hash >> 29;
    (hash % 20_001) as f64 / 10_000.0 - 1.0
}

/// One step of SG-WAM-like metrics: falling losses, warm-up + cosine learning rates, a noisy
/// gradient norm and throughput. `scale` shifts a trial's curves; `diverged` makes the dead
/// run of the restarted job blow up before it died.
fn step_metrics(step: u64, scale: f64, diverged: bool) -> Vec<MetricSample> {
    let t = step as f64;
    let mut act = 0.25 * scale + 3.2 * (-t / 700.0).exp() + 0.06 * noise(step, 1);
    if step == 2222 {
        act += 4.0; // one spike: it must survive downsampling
    }
    if diverged {
        act += (t - RESUME_STEP as f64) / 60.0;
    }
    let geo = 0.004 + 0.9 * (-t / 250.0).exp() + 0.01 * noise(step, 2).abs();
    let pred = 0.12 * scale + 3.5 * (-t / 500.0).exp() + 0.05 * noise(step, 3);
    let warm = (t / 300.0).min(1.0);
    let cosine = 0.5 * (1.0 + (std::f64::consts::PI * t / 4000.0).cos());
    let values = [
        ("loss/act", act),
        ("loss/geo", geo),
        ("loss/pred", pred),
        ("loss/total", act + 0.1 * geo + 0.1 * pred),
        ("lr/vlm", 3e-4 * warm * cosine),
        ("lr/modules", 5e-4 * warm * cosine),
        ("lr/action_expert", 1e-3 * warm * cosine),
        (
            "grad_norm",
            1.5 + 0.8 * noise(step, 4).abs() + 3.0 * (-t / 400.0).exp(),
        ),
        ("throughput/samples_per_s", 12.0 + 0.8 * noise(step, 5)),
    ];
    values
        .iter()
        .map(|(name, value)| MetricSample {
            name: name.to_string(),
            step,
            value: *value,
            wall_time_ms: 1_700_000_000_000 + step as i64 * 250,
        })
        .collect()
}

async fn append(
    store: &SqlJobStore,
    job: JobId,
    run: u32,
    steps: std::ops::RangeInclusive<u64>,
    scale: f64,
    diverged: bool,
) {
    let samples: Vec<MetricSample> = steps
        .flat_map(|step| step_metrics(step, scale, diverged))
        .collect();
    for batch in samples.chunks(9000) {
        store.append_metrics(job, run, batch, 1).await.unwrap();
    }
}

/// Moves a job through the state machine as the scheduler and its workers would.
async fn advance(store: &SqlJobStore, job: JobId, path: &[(JobState, JobState)], run_id: u32) {
    for (from, to) in path {
        let update = JobUpdate {
            state: Some(*to),
            run_id: Some(run_id),
            ..JobUpdate::default()
        };
        store
            .update_job(job, *from, &update)
            .await
            .unwrap()
            .expect("the job moves");
    }
}

struct Fixture {
    running: RunningCoordinator,
    store: SqlJobStore,
    job: JobId,
    sweep_id: String,
}

async fn fixture() -> Fixture {
    let store = SqlJobStore::connect("sqlite::memory:").await.unwrap();
    let config = CoordinatorConfig {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: Some("127.0.0.1:0".parse().unwrap()),
        auth_token: Some(TOKEN.into()),
        schedule_interval_ms: 200,
        ..CoordinatorConfig::default()
    };
    let running = start_with_store(&config, Arc::new(store.clone()))
        .await
        .unwrap();

    // A job that restarted: run 0 diverged and died at 2000, run 1 resumed from 1500.
    let job = store
        .insert_job(NewJob {
            spec: JobSpec {
                name: "sg-wam tiny".into(),
                world_size: Some(2),
                training: Some(TrainingConfig {
                    total_steps: Some(4000),
                    ..Default::default()
                }),
                ..Default::default()
            },
            submitted_ms: 1_700_000_000_000,
            sweep_id: None,
        })
        .await
        .unwrap()
        .id;
    for (run_id, resume_step) in [(0, 0), (1, RESUME_STEP)] {
        store
            .insert_run(&RunRecord {
                job_id: job,
                run_id,
                resume_step,
                resume_checkpoint_uri: String::new(),
                scheduled_ms: 1,
            })
            .await
            .unwrap();
    }
    append(&store, job, 0, 1..=RESUME_STEP, 1.0, false).await;
    append(&store, job, 0, RESUME_STEP + 1..=DEAD_RUN_LAST, 1.0, true).await;
    append(&store, job, 1, RESUME_STEP + 1..=LAST_STEP, 1.0, false).await;
    advance(
        &store,
        job,
        &[
            (JobState::Queued, JobState::Scheduled),
            (JobState::Scheduled, JobState::Running),
        ],
        1,
    )
    .await;

    // A sweep over the token count; no workers here, so the test plays them.
    let mut sweeps = SweepServiceClient::connect(format!("http://{}", running.grpc_addr))
        .await
        .unwrap();
    let mut request = tonic::Request::new(SubmitSweepRequest {
        spec: Some(SweepSpec {
            name: "token-count".into(),
            base: Some(JobSpec {
                name: "base".into(),
                training: Some(TrainingConfig {
                    total_steps: Some(400),
                    ..Default::default()
                }),
                ..Default::default()
            }),
            method: SearchMethod::Grid as i32,
            parameters: vec![SearchParameter {
                path: "n_dynamics_tokens".into(),
                values: ["1", "4", "8", "16"].map(String::from).to_vec(),
                ..Default::default()
            }],
            objective_metric: "loss/act".into(),
            ..Default::default()
        }),
    });
    request
        .metadata_mut()
        .insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
    let sweep = sweeps
        .submit_sweep(request)
        .await
        .unwrap()
        .into_inner()
        .sweep
        .unwrap();
    for trial in &sweep.trials {
        let trial_job = JobId::parse(&trial.job_id).unwrap();
        let scale = [1.6, 1.15, 1.0, 1.3][trial.trial_index as usize];
        let last = if trial.trial_index == 3 { 250 } else { 400 };
        append(&store, trial_job, 0, 1..=last, scale, false).await;
        let mut path = vec![
            (JobState::Queued, JobState::Scheduled),
            (JobState::Scheduled, JobState::Running),
        ];
        if trial.trial_index != 3 {
            path.push((JobState::Running, JobState::Succeeded));
        }
        advance(&store, trial_job, &path, 0).await;
    }
    Fixture {
        running,
        store,
        job,
        sweep_id: sweep.sweep_id,
    }
}

/// The data attributes of the chart of `metric`, as a JSON object (null if not drawn yet).
fn chart(metric: &str) -> String {
    format!(
        "(() => {{ const svg = document.querySelector('svg.chart[data-metric=\"{metric}\"]'); \
         return svg && svg.dataset.points ? Object.assign({{}}, svg.dataset) : null; }})()"
    )
}

fn number(value: &Value, key: &str) -> u64 {
    value[key]
        .as_str()
        .unwrap_or_else(|| panic!("no {key} in {value}"))
        .parse()
        .unwrap()
}

fn save_png(name: &str, png: &[u8]) -> PathBuf {
    assert!(
        png.len() > 10_000,
        "{name}: a {}-byte screenshot",
        png.len()
    );
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name} is a PNG");
    let path = screenshot_dir().join(name);
    std::fs::write(&path, png).unwrap();
    println!("screenshot: {}", path.display());
    path
}

#[test]
fn the_dashboard_draws_follows_zooms_and_compares_trials_in_chromium() {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let fixture = runtime.block_on(fixture());
    let base = format!("http://{}", fixture.running.http_addr.unwrap());
    let log = screenshot_dir().join("chromium.log");
    let mut browser = Browser::start(1400, 1250, &log);

    // The job view: every metric drawn, downsampled, one branch, the restart marked.
    browser.navigate(&format!(
        "{base}/#/job/{}?token={TOKEN}&poll=300",
        fixture.job
    ));
    let act = browser.wait_for("the loss/act chart", &chart("loss/act"), WAIT);
    assert_eq!(number(&act, "lastStep"), LAST_STEP, "{act}");
    assert_eq!(
        number(&act, "pointsInRange"),
        LAST_STEP,
        "one point per step: the dead run's {} points past the resume step are hidden",
        DEAD_RUN_LAST - RESUME_STEP
    );
    assert_eq!(act["downsampled"], "true");
    let drawn = number(&act, "points");
    assert!(
        (900..=1000).contains(&drawn),
        "{drawn} points for a budget of 1000"
    );
    assert_eq!(act["markers"], "1", "the restart is marked");
    let keys = browser.evaluate(
        "[...document.querySelectorAll('svg.chart')].map(s => s.dataset.metric + ':' + s.dataset.series).join(' ')",
    );
    assert_eq!(
        keys,
        "loss/total:1 loss/act:1 loss/geo:1 loss/pred:1 lr:3 grad_norm:1 throughput/samples_per_s:1"
    );
    assert_eq!(
        browser.evaluate("document.querySelector('#main .title .badge').textContent"),
        "running"
    );
    // The one-step spike at 2222 is drawn (min/max downsampling keeps it): the highest point
    // of the raw line is at that step.
    let spike = browser.evaluate(
        "(() => { const svg = document.querySelector('svg.chart[data-metric=\"loss/act\"]'); \
         const c = svg.__chart; let top = null; \
         for (const m of svg.querySelector('path.raw').getAttribute('d').matchAll(/[ML]([\\d.]+),([\\d.]+)/g)) { \
           const p = {x: Number(m[1]), y: Number(m[2])}; if (!top || p.y < top.y) top = p; } \
         return c.xLo + (top.x - c.plot.left) / (c.plot.right - c.plot.left) * (c.xHi - c.xLo); })()",
    );
    let spike = spike.as_f64().unwrap();
    assert!(
        (spike - 2222.0).abs() < 3.0,
        "the highest drawn point is at step {spike}"
    );

    // New steps arrive through the page's own polling, asked for incrementally.
    let fetches_before = number(
        &browser.evaluate("Object.assign({}, document.body.dataset)"),
        "fetches",
    );
    runtime.block_on(append(
        &fixture.store,
        fixture.job,
        1,
        LAST_STEP + 1..=LAST_STEP + 150,
        1.0,
        false,
    ));
    let act = browser.wait_for(
        "the new steps",
        &format!(
            "(() => {{ const c = {}; return c && c.lastStep === '{}' ? c : null; }})()",
            chart("loss/act"),
            LAST_STEP + 150
        ),
        WAIT,
    );
    assert_eq!(number(&act, "pointsInRange"), LAST_STEP + 150);
    let body = browser.evaluate("Object.assign({}, document.body.dataset)");
    assert!(number(&body, "fetches") > fetches_before, "{body}");
    assert!(
        body["lastMetricsQuery"]
            .as_str()
            .unwrap()
            .contains(&format!("since_step={}", LAST_STEP + 150))
            || body["lastMetricsQuery"]
                .as_str()
                .unwrap()
                .contains(&format!("since_step={LAST_STEP}")),
        "polls ask only for new steps: {body}"
    );

    // Smoothing redraws with a smoothed line over the faint raw one.
    browser.evaluate("(() => { const s = document.getElementById('smoothing'); s.value = '0.9'; s.dispatchEvent(new Event('input')); })()");
    let act = browser.wait_for(
        "smoothing 0.90",
        &format!(
            "(() => {{ const c = {}; return c && c.smoothing === '0.90' ? c : null; }})()",
            chart("loss/act")
        ),
        WAIT,
    );
    assert_eq!(act["scale"], "linear");
    let smooth_points = browser.evaluate("Number(document.querySelector('svg.chart[data-metric=\"loss/act\"] path.smooth').dataset.points)");
    assert!(smooth_points.as_u64().unwrap() > 900, "{smooth_points}");
    save_png("job.png", &browser.screenshot());

    // Log scale.
    browser.evaluate("document.getElementById('log-scale').click()");
    browser.wait_for(
        "the log scale",
        &format!(
            "(() => {{ const c = {}; return c && c.scale === 'log'; }})()",
            chart("loss/act")
        ),
        WAIT,
    );

    // Zoom: drag across steps ~1000..1300 of the loss/act chart.
    let geometry = browser.evaluate(
        "(() => { const svg = document.querySelector('svg.chart[data-metric=\"loss/act\"]'); \
         svg.scrollIntoView(); const box = svg.getBoundingClientRect(); const c = svg.__chart; \
         const k = box.width / (c.plot.right + 12); \
         const x = (step) => box.left + k * (c.plot.left + (step - c.xLo) / (c.xHi - c.xLo) * (c.plot.right - c.plot.left)); \
         return {x1: x(1000), x2: x(1300), y: box.top + box.height / 2}; })()",
    );
    let (x1, x2, y) = (
        geometry["x1"].as_f64().unwrap(),
        geometry["x2"].as_f64().unwrap(),
        geometry["y"].as_f64().unwrap(),
    );
    browser.mouse("mousePressed", x1, y);
    browser.mouse("mouseMoved", (x1 + x2) / 2.0, y);
    browser.mouse("mouseMoved", x2, y);
    browser.mouse("mouseReleased", x2, y);
    let zoomed = browser.wait_for(
        "the zoomed window",
        &format!("(() => {{ const c = {}; return c && c.window && c.downsampled === 'false' ? c : null; }})()", chart("loss/act")),
        WAIT,
    );
    let window = zoomed["window"].as_str().unwrap().to_string();
    let (lo, hi) = window.split_once('-').unwrap();
    let (lo, hi): (u64, u64) = (lo.parse().unwrap(), hi.parse().unwrap());
    // Mouse events land on whole pixels, about five steps each here.
    assert!(
        lo.abs_diff(1000) <= 10 && hi.abs_diff(1300) <= 10,
        "window {window}"
    );
    assert_eq!(
        number(&zoomed, "points"),
        hi - lo + 1,
        "every step of the window at full resolution"
    );
    assert_eq!(number(&zoomed, "firstStep"), lo);
    assert_eq!(number(&zoomed, "lastStep"), hi);
    let query = browser.evaluate("document.body.dataset.lastMetricsQuery");
    let query = query.as_str().unwrap();
    assert!(
        query.contains(&format!("since_step={}", lo - 1))
            && query.contains(&format!("until_step={hi}"))
            && query.contains("max_points=1000"),
        "the window is fetched again at the full budget: {query}"
    );
    // Every chart follows the window.
    let windows = browser.evaluate("[...new Set([...document.querySelectorAll('svg.chart')].map(s => s.dataset.window))].join(',')");
    assert_eq!(windows, window.as_str());
    save_png("job-zoom-log.png", &browser.screenshot());
    // Double-click zooms out to the whole curve again.
    browser.evaluate("document.querySelector('svg.chart[data-metric=\"loss/act\"]').dispatchEvent(new MouseEvent('dblclick', {bubbles: true}))");
    browser.wait_for("the zoom reset", &format!("(() => {{ const c = {}; return c && c.window === '' && c.downsampled === 'true'; }})()", chart("loss/act")), WAIT);

    // The sweep view: trials overlaid, the table and the parallel coordinates.
    browser.evaluate("document.getElementById('log-scale').click()");
    browser.navigate(&format!("{base}/#/sweep/{}?poll=300", fixture.sweep_id));
    let total = browser.wait_for(
        "the overlaid trials",
        &format!(
            "(() => {{ const c = {}; return c && c.series === '4' ? c : null; }})()",
            chart("loss/act")
        ),
        WAIT,
    );
    assert_eq!(
        number(&total, "points"),
        400 * 3 + 250,
        "every trial's every step"
    );
    let rows = browser.evaluate("[...document.querySelectorAll('#sweep-table tbody tr')].map(r => r.dataset.trial + ':' + r.dataset.state + ':' + r.querySelector('td[data-path]').textContent).join(' ')");
    assert_eq!(
        rows,
        "0:succeeded:1 1:succeeded:4 2:succeeded:8 3:running:16"
    );
    let best_row = browser.evaluate("document.querySelector('#sweep-table tr.best').dataset.trial");
    assert_eq!(best_row, "2", "the lowest best loss/act is marked");
    let lines = browser.evaluate("document.getElementById('parallel').dataset.lines");
    assert_eq!(lines, "4");
    save_png("sweep.png", &browser.screenshot());
    drop(browser);
    runtime.block_on(async move { fixture.running.shutdown().await.unwrap() });
}

/// The same page through chromium's one-shot command line (`--dump-dom` after a virtual-time
/// budget, `--screenshot`), the way a CI script or a person without a DevTools client would
/// look at it: the page loads, runs its first poll and draws every curve.
#[test]
fn the_dashboard_renders_in_chromium_s_dump_dom_and_screenshot_modes() {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let fixture = runtime.block_on(fixture());
    let url = format!(
        "http://{}/#/job/{}?token={TOKEN}",
        fixture.running.http_addr.unwrap(),
        fixture.job
    );
    let profile = std::env::temp_dir().join(format!("sgwam-chromium-cli-{}", std::process::id()));
    let run = |extra: &[String]| -> String {
        let output = std::process::Command::new(cdp::CHROMIUM)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                "--virtual-time-budget=10000",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .args(extra)
            .arg(&url)
            .output()
            .expect("chromium runs");
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        String::from_utf8_lossy(&output.stdout).into_owned()
    };
    let dom = run(&["--dump-dom".to_string()]);
    for metric in [
        "loss/total",
        "loss/act",
        "loss/geo",
        "loss/pred",
        "lr",
        "grad_norm",
        "throughput/samples_per_s",
    ] {
        let tag = dom
            .split("<svg")
            .find(|tag| tag.contains(&format!("data-metric=\"{metric}\"")))
            .unwrap_or_else(|| panic!("no {metric} chart in the dumped DOM"));
        assert!(
            tag.contains(&format!("data-last-step=\"{LAST_STEP}\"")),
            "{metric}: {}",
            &tag[..tag.len().min(400)]
        );
        assert!(tag.contains("data-downsampled=\"true\""), "{metric}");
    }
    assert!(
        dom.contains("data-ready=\"true\""),
        "the first poll finished"
    );
    let path = screenshot_dir().join("job-command-line.png");
    run(&[
        format!("--screenshot={}", path.display()),
        "--window-size=1400,1250".to_string(),
    ]);
    let png = std::fs::read(&path).expect("chromium wrote the screenshot");
    assert!(
        png.len() > 10_000 && png.starts_with(b"\x89PNG\r\n\x1a\n"),
        "{} bytes",
        png.len()
    );
    let _ = std::fs::remove_dir_all(&profile);
    runtime.block_on(async move { fixture.running.shutdown().await.unwrap() });
}
