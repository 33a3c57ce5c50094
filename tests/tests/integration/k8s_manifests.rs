//! The Kubernetes manifests against the real binaries. Each overlay of deploy/k8s is rendered
//! with kustomize, and what it passes to the coordinator and the workers (the ConfigMap's
//! config file, args, environment from ConfigMaps, Secrets and the downward API, the image's
//! entrypoint) is given to `sgwam-coordinator --check-config` and `sgwam-worker
//! --check-config`. What they resolve must then fit the rest of the manifests: the ports the
//! Service and the probes use, the coordinator's DNS name, the database the bundled Postgres
//! serves, the volume checkpoints go to, the GPU request, the pool size the demo job needs.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{Context, bail, ensure};
use serde_json::Value as Json;
use serde_yaml::Value;
use sgwam_tests::k8s::{
    ClusterFacts, Manifests, ResolvedContainer, at, cpu_cores, find_container, find_init_container,
    scalar_at, seq, str_at,
};

const POD_IP: &str = "10.244.1.17";

/// The cluster around the pods; for the gpu overlay, the Secrets as deploy/k8s/README.md
/// tells users to create them.
fn facts(namespace: &str) -> ClusterFacts {
    let secret = |pairs: &[(&str, &str)]| {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect::<BTreeMap<_, _>>()
    };
    ClusterFacts {
        pod_name: "sgwam-worker-0".into(),
        namespace: namespace.into(),
        pod_ip: POD_IP.into(),
        user_secrets: BTreeMap::from([
            (
                "sgwam-auth".to_string(),
                secret(&[("token", "4f1c0a9e2b7d46e8a3c5f0b1d2e3f405")]),
            ),
            (
                "sgwam-database".to_string(),
                secret(&[
                    ("password", "pg-pass-1234"),
                    (
                        "url",
                        "postgres://sgwam:pg-pass-1234@sgwam-postgres:5432/sgwam",
                    ),
                ]),
            ),
        ]),
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sgwam-k8s-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn namespace(manifests: &Manifests) -> anyhow::Result<String> {
    let namespace = manifests
        .of_kind("Namespace")
        .next()
        .context("the overlay creates no Namespace")?;
    Ok(str_at(namespace, &["metadata", "name"])
        .unwrap()
        .to_string())
}

/// Runs `--check-config` on the container and returns what the binary resolved.
fn check_config(container: &ResolvedContainer) -> anyhow::Result<Json> {
    let output = container.run(&["--check-config"])?;
    ensure!(
        output.status.success(),
        "{:?} rejected the manifests' config: {}",
        container.argv,
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).context("the --check-config report is not JSON")
}

fn coordinator(
    manifests: &Manifests,
    facts: &ClusterFacts,
    dir: &std::path::Path,
) -> anyhow::Result<ResolvedContainer> {
    manifests.resolve_container(
        "Deployment",
        "sgwam-coordinator",
        "coordinator",
        facts,
        &dir.join("coordinator"),
    )
}

fn worker(
    manifests: &Manifests,
    facts: &ClusterFacts,
    dir: &std::path::Path,
) -> anyhow::Result<ResolvedContainer> {
    manifests.resolve_container(
        "StatefulSet",
        "sgwam-worker",
        "worker",
        facts,
        &dir.join("worker"),
    )
}

/// The container port of `name`.
fn container_port(container: &Value, name: &str) -> anyhow::Result<u16> {
    let port = seq(container, &["ports"])
        .find(|p| str_at(p, &["name"]) == Some(name))
        .with_context(|| format!("no container port named {name}"))?;
    Ok(at(port, &["containerPort"])
        .and_then(Value::as_u64)
        .unwrap() as u16)
}

fn listen_port(report: &Json, field: &str) -> anyhow::Result<SocketAddr> {
    report[field]
        .as_str()
        .with_context(|| format!("{field} is off"))?
        .parse()
        .with_context(|| format!("{field} is not an address"))
}

/// The coordinator listens on all interfaces on the ports its container, its Service and its
/// probes use.
fn check_coordinator_ports(manifests: &Manifests, report: &Json) -> anyhow::Result<()> {
    let pod = manifests.pod_spec("Deployment", "sgwam-coordinator")?;
    let container = find_container(pod, "coordinator").unwrap();
    let grpc = listen_port(report, "grpc_addr")?;
    let http = listen_port(report, "http_addr")?;
    ensure!(
        grpc.ip().is_unspecified() && http.ip().is_unspecified(),
        "the coordinator must listen on all interfaces in a pod, not {grpc} / {http}"
    );
    ensure!(
        grpc.port() == container_port(container, "grpc")?,
        "gRPC port"
    );
    ensure!(
        http.port() == container_port(container, "http")?,
        "HTTP port"
    );
    for probe in ["startupProbe", "readinessProbe", "livenessProbe"] {
        let port = at(container, &[probe, "grpc", "port"])
            .and_then(Value::as_u64)
            .with_context(|| format!("{probe} is no gRPC probe"))?;
        ensure!(port == u64::from(grpc.port()), "{probe} probes port {port}");
    }
    // The readiness probe asks for a service the coordinator registers with gRPC health.
    let service = str_at(container, &["readinessProbe", "grpc", "service"]);
    ensure!(
        service == Some(sgwam_proto::v1::worker_service_server::SERVICE_NAME),
        "readinessProbe asks for {service:?}"
    );
    let service = manifests.require("Service", "sgwam-coordinator")?;
    for name in ["grpc", "http"] {
        let port = seq(service, &["spec", "ports"])
            .find(|p| str_at(p, &["name"]) == Some(name))
            .with_context(|| format!("the Service has no port {name}"))?;
        let target = match at(port, &["targetPort"]) {
            Some(Value::String(named)) => container_port(container, named)?,
            Some(Value::Number(number)) => number.as_u64().unwrap() as u16,
            _ => bail!("Service port {name} has no targetPort"),
        };
        let listening = if name == "grpc" { grpc } else { http };
        ensure!(
            target == listening.port(),
            "Service port {name} targets {target}"
        );
    }
    Ok(())
}

/// The worker dials the coordinator's Service by name on the Service's gRPC port, with the
/// coordinator's token, and advertises its pod IP.
fn check_worker_reaches_coordinator(
    manifests: &Manifests,
    report: &Json,
    worker: &ResolvedContainer,
    coordinator: &ResolvedContainer,
) -> anyhow::Result<()> {
    let url: tonic::transport::Uri = report["coordinator"].as_str().unwrap().parse()?;
    let host = url.host().unwrap();
    let service_name = host.split('.').next().unwrap();
    let service = manifests
        .get("Service", service_name)
        .with_context(|| format!("the worker dials {host}, which is no Service"))?;
    let grpc = seq(service, &["spec", "ports"])
        .find(|p| str_at(p, &["name"]) == Some("grpc"))
        .context("the coordinator Service has no grpc port")?;
    let port = at(grpc, &["port"]).and_then(Value::as_u64).unwrap() as u16;
    ensure!(
        url.port_u16().unwrap_or(80) == port,
        "the worker dials port {:?}, the Service serves gRPC on {port}",
        url.port_u16()
    );
    ensure!(
        url.scheme_str() == Some("http"),
        "in-cluster gRPC is plaintext"
    );
    ensure!(report["advertise_host"] == POD_IP, "advertise_host");
    ensure!(report["token"] == "<redacted>", "the worker has no token");
    ensure!(
        worker.env.get("SGWAM_AUTH_TOKEN") == coordinator.env.get("SGWAM_AUTH_TOKEN"),
        "worker and coordinator tokens differ"
    );
    Ok(())
}

/// The device the worker resolved matches its resources, and its thread count its CPUs.
fn check_worker_resources(
    manifests: &Manifests,
    report: &Json,
    expected_device: &str,
) -> anyhow::Result<()> {
    let pod = manifests.pod_spec("StatefulSet", "sgwam-worker")?;
    let container = find_container(pod, "worker").unwrap();
    ensure!(
        report["device"] == expected_device,
        "device {}",
        report["device"]
    );
    let gpus = scalar_at(container, &["resources", "limits", "nvidia.com/gpu"]);
    if expected_device.starts_with("cuda") {
        ensure!(
            gpus.as_deref() == Some("1"),
            "a CUDA worker needs nvidia.com/gpu: 1, has {gpus:?}"
        );
        ensure!(
            scalar_at(container, &["resources", "requests", "nvidia.com/gpu"]) == gpus,
            "GPU requests must equal limits"
        );
    } else {
        ensure!(gpus.is_none(), "a CPU worker requests GPUs");
    }
    let cpus = scalar_at(container, &["resources", "limits", "cpu"]).context("no CPU limit")?;
    ensure!(
        report["threads"].as_f64() == Some(cpu_cores(&cpus)?.ceil()),
        "threads {} for a CPU limit of {cpus}",
        report["threads"]
    );
    Ok(())
}

/// The URL the coordinator uses is the one the bundled Postgres serves (user, password,
/// database, Service and port), and the init container waits for that same URL.
fn check_database(
    manifests: &Manifests,
    report: &Json,
    coordinator: &ResolvedContainer,
    facts: &ClusterFacts,
) -> anyhow::Result<()> {
    let url = coordinator
        .env
        .get("SGWAM_DATABASE_URL")
        .context("no SGWAM_DATABASE_URL")?;
    let (user, password, host, port, database) = parse_postgres_url(url)?;
    let redacted = url.replacen(&format!(":{password}@"), ":<redacted>@", 1);
    ensure!(
        report["database_url"] == redacted,
        "the coordinator resolved {} from {url}",
        report["database_url"]
    );
    let pod = manifests.pod_spec("Deployment", "sgwam-coordinator")?;
    let wait = find_init_container(pod, "wait-for-database").context("no init container")?;
    let wait_url = seq(wait, &["env"])
        .find(|e| str_at(e, &["name"]) == Some("SGWAM_DATABASE_URL"))
        .and_then(|e| at(e, &["valueFrom", "secretKeyRef"]))
        .context("the init container has no database URL")?;
    let coordinator_url = seq(find_container(pod, "coordinator").unwrap(), &["env"])
        .find(|e| str_at(e, &["name"]) == Some("SGWAM_DATABASE_URL"))
        .and_then(|e| at(e, &["valueFrom", "secretKeyRef"]));
    ensure!(
        Some(wait_url) == coordinator_url,
        "init container and coordinator read different URLs"
    );
    if manifests.get("StatefulSet", "sgwam-postgres").is_none() {
        return Ok(());
    }
    let postgres = manifests.container_env("StatefulSet", "sgwam-postgres", "postgres", facts)?;
    ensure!(postgres.get("POSTGRES_USER") == Some(&user), "user");
    ensure!(
        postgres.get("POSTGRES_PASSWORD") == Some(&password),
        "the URL's password is not the one Postgres is initialized with"
    );
    ensure!(postgres.get("POSTGRES_DB") == Some(&database), "database");
    let service = manifests
        .get("Service", &host)
        .with_context(|| format!("the URL's host {host} is no Service"))?;
    ensure!(
        seq(service, &["spec", "ports"])
            .any(|p| at(p, &["port"]).and_then(Value::as_u64) == Some(u64::from(port))),
        "Service {host} has no port {port}"
    );
    Ok(())
}

/// `postgres://user:password@host:port/database` into its parts.
fn parse_postgres_url(url: &str) -> anyhow::Result<(String, String, String, u16, String)> {
    let rest = url
        .strip_prefix("postgres://")
        .context("not a postgres:// URL")?;
    let (user_info, rest) = rest.rsplit_once('@').context("no user in the URL")?;
    let (user, password) = user_info.split_once(':').context("no password")?;
    let (authority, database) = rest.split_once('/').context("no database")?;
    let (host, port) = authority.split_once(':').unwrap_or((authority, "5432"));
    Ok((
        user.into(),
        password.into(),
        host.into(),
        port.parse()?,
        database.split('?').next().unwrap().into(),
    ))
}

/// The coordinator's output root (where checkpoints go) is a shared volume of every worker,
/// and the teacher cache is mounted too.
fn check_volumes(manifests: &Manifests, report: &Json) -> anyhow::Result<()> {
    let pod = manifests.pod_spec("StatefulSet", "sgwam-worker")?;
    let container = find_container(pod, "worker").unwrap();
    let claim_at = |path: &str| -> anyhow::Result<&Value> {
        let mount = seq(container, &["volumeMounts"])
            .find(|m| str_at(m, &["mountPath"]) == Some(path))
            .with_context(|| format!("the worker mounts nothing at {path}"))?;
        let name = str_at(mount, &["name"]).unwrap();
        let volume = seq(pod, &["volumes"])
            .find(|v| str_at(v, &["name"]) == Some(name))
            .unwrap();
        let claim = str_at(volume, &["persistentVolumeClaim", "claimName"])
            .with_context(|| format!("{path} is not a PersistentVolumeClaim"))?;
        manifests.require("PersistentVolumeClaim", claim)
    };
    let output_root = report["output_root"].as_str().unwrap();
    claim_at(output_root)?;
    let cache = claim_at("/data/teacher-cache")?;
    ensure!(
        str_at(cache, &["metadata", "name"]) == Some("sgwam-teacher-cache"),
        "teacher cache claim"
    );
    Ok(())
}

/// Every ConfigMap, Secret, claim and service account a pod names exists (Secrets may be the
/// user's or optional), and every Service selects pods.
fn check_references(manifests: &Manifests, facts: &ClusterFacts) -> anyhow::Result<()> {
    let workloads = ["Deployment", "StatefulSet"];
    for kind in workloads {
        for workload in manifests.of_kind(kind) {
            let name = str_at(workload, &["metadata", "name"]).unwrap();
            let pod = at(workload, &["spec", "template", "spec"]).unwrap();
            let account = str_at(pod, &["serviceAccountName"]).unwrap_or("default");
            ensure!(
                account == "default" || manifests.get("ServiceAccount", account).is_some(),
                "{kind} {name}: no ServiceAccount {account}"
            );
            for volume in seq(pod, &["volumes"]) {
                if let Some(claim) = str_at(volume, &["persistentVolumeClaim", "claimName"]) {
                    manifests.require("PersistentVolumeClaim", claim)?;
                }
                if let Some(map) = str_at(volume, &["configMap", "name"]) {
                    manifests.require("ConfigMap", map)?;
                }
            }
            let containers = seq(pod, &["containers"]).chain(seq(pod, &["initContainers"]));
            for container in containers {
                for source in seq(container, &["envFrom"]) {
                    if let Some(map) = str_at(source, &["configMapRef", "name"]) {
                        manifests.require("ConfigMap", map)?;
                    }
                    if let Some(secret) = str_at(source, &["secretRef", "name"]) {
                        let optional = at(source, &["secretRef", "optional"])
                            .and_then(Value::as_bool)
                            .unwrap_or(false);
                        ensure!(
                            optional || manifests.secret(secret, facts)?.is_some(),
                            "{kind} {name}: no Secret {secret}"
                        );
                    }
                }
            }
            let labels = at(workload, &["spec", "template", "metadata", "labels"]).unwrap();
            let selector = at(workload, &["spec", "selector", "matchLabels"]).unwrap();
            ensure!(selects(selector, labels), "{kind} {name}: selector");
            if let Some(governing) = str_at(workload, &["spec", "serviceName"]) {
                let service = manifests.require("Service", governing)?;
                ensure!(
                    str_at(service, &["spec", "clusterIP"]) == Some("None"),
                    "{kind} {name}: its Service {governing} must be headless"
                );
            }
        }
    }
    for service in manifests.of_kind("Service") {
        let name = str_at(service, &["metadata", "name"]).unwrap();
        let selector = at(service, &["spec", "selector"]).context("a Service without selector")?;
        let selected = workloads.iter().any(|kind| {
            manifests.of_kind(kind).any(|w| {
                selects(
                    selector,
                    at(w, &["spec", "template", "metadata", "labels"]).unwrap(),
                )
            })
        });
        ensure!(selected, "Service {name} selects no pods");
    }
    Ok(())
}

fn selects(selector: &Value, labels: &Value) -> bool {
    selector
        .as_mapping()
        .is_some_and(|m| m.iter().all(|(k, v)| labels.get(k) == Some(v)))
}

/// The worker pool is large enough for the demo job the README submits.
fn check_pool_fits_demo_job(manifests: &Manifests) -> anyhow::Result<()> {
    let path = sgwam_tests::repo_root().join("services/cli/examples/demo-job.yaml");
    let job: Value = serde_yaml::from_str(&std::fs::read_to_string(path)?)?;
    let world_size = at(&job, &["world_size"]).and_then(Value::as_u64).unwrap();
    let replicas = at(
        manifests.require("StatefulSet", "sgwam-worker")?,
        &["spec", "replicas"],
    )
    .and_then(Value::as_u64)
    .context("the worker StatefulSet sets no replicas")?;
    ensure!(
        replicas >= world_size,
        "{replicas} workers cannot run the demo job's world_size {world_size}"
    );
    Ok(())
}

fn check_overlay(overlay: &str, expected_device: &str) -> anyhow::Result<()> {
    let manifests = Manifests::render(overlay)?;
    let facts = facts(&namespace(&manifests)?);
    let dir = scratch(&overlay.replace('/', "-"));
    let coordinator = coordinator(&manifests, &facts, &dir)?;
    let coordinator_report = check_config(&coordinator)?;
    let worker = worker(&manifests, &facts, &dir)?;
    let worker_report = check_config(&worker)?;
    check_coordinator_ports(&manifests, &coordinator_report)?;
    check_worker_reaches_coordinator(&manifests, &worker_report, &worker, &coordinator)?;
    check_worker_resources(&manifests, &worker_report, expected_device)?;
    check_database(&manifests, &coordinator_report, &coordinator, &facts)?;
    check_volumes(&manifests, &coordinator_report)?;
    check_references(&manifests, &facts)?;
    check_pool_fits_demo_job(&manifests)?;
    ensure!(
        coordinator_report["auth_token"] == "<redacted>",
        "the coordinator runs without a token"
    );
    std::fs::remove_dir_all(dir)?;
    Ok(())
}

#[test]
fn cpu_dev_overlay_config_is_what_the_binaries_accept() {
    check_overlay("overlays/cpu-dev", "cpu").unwrap();
}

#[test]
fn gpu_overlay_config_is_what_the_binaries_accept() {
    check_overlay("overlays/gpu", "cuda:0").unwrap();
}

/// The name of the coordinator's config ConfigMap (kustomize appends a content hash).
fn coordinator_config_map(manifests: &Manifests) -> String {
    let pod = manifests
        .pod_spec("Deployment", "sgwam-coordinator")
        .unwrap();
    let volume = seq(pod, &["volumes"])
        .find(|v| at(v, &["configMap"]).is_some())
        .unwrap();
    str_at(volume, &["configMap", "name"]).unwrap().to_string()
}

#[test]
fn a_broken_coordinator_config_is_refused_by_name() {
    let manifests = Manifests::render("overlays/cpu-dev").unwrap();
    let facts = facts("sgwam-dev");
    let dir = scratch("broken-coordinator");
    // A misspelt key in the ConfigMap's file.
    let mut broken = manifests.clone();
    let name = coordinator_config_map(&broken);
    let map = broken.get_mut("ConfigMap", &name).unwrap();
    let file = map["data"]["coordinator.yaml"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(file.contains("heartbeat_timeout_ms:"));
    map["data"]["coordinator.yaml"] =
        Value::from(file.replace("heartbeat_timeout_ms:", "heartbeat_timeout:"));
    let output = coordinator(&broken, &facts, &dir)
        .unwrap()
        .run(&["--check-config"])
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("unknown field `heartbeat_timeout`"),
        "{stderr}"
    );
    // A database URL of a backend the coordinator has not, in the generated Secret
    // (stringData wins over data, as in the API server).
    let mut broken = manifests.clone();
    let pod = broken.pod_spec("Deployment", "sgwam-coordinator").unwrap();
    let secret = seq(find_container(pod, "coordinator").unwrap(), &["env"])
        .find(|e| str_at(e, &["name"]) == Some("SGWAM_DATABASE_URL"))
        .and_then(|e| str_at(e, &["valueFrom", "secretKeyRef", "name"]))
        .unwrap()
        .to_string();
    broken.get_mut("Secret", &secret).unwrap()["stringData"] =
        serde_yaml::from_str("{url: 'mysql://sgwam:pw-1@sgwam-postgres:3306/sgwam'}").unwrap();
    let output = coordinator(&broken, &facts, &dir)
        .unwrap()
        .run(&["--check-config"])
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("database_url") && !stderr.contains("pw-1"),
        "{stderr}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_worker_advertising_a_dns_name_is_refused() {
    let mut manifests = Manifests::render("overlays/cpu-dev").unwrap();
    let facts = facts("sgwam-dev");
    let dir = scratch("broken-worker");
    let workers = manifests.get_mut("StatefulSet", "sgwam-worker").unwrap();
    let env = workers["spec"]["template"]["spec"]["containers"][0]["env"]
        .as_sequence_mut()
        .unwrap();
    let advertise = env
        .iter_mut()
        .find(|e| e["name"] == "SGWAM_ADVERTISE_HOST")
        .unwrap();
    *advertise =
        serde_yaml::from_str("{name: SGWAM_ADVERTISE_HOST, value: sgwam-worker-0.sgwam-workers}")
            .unwrap();
    let output = worker(&manifests, &facts, &dir)
        .unwrap()
        .run(&["--check-config"])
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("SGWAM_ADVERTISE_HOST") && stderr.contains("not an IP address"),
        "{stderr}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}
