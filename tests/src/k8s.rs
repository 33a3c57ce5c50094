//! Kubernetes manifests as a cluster would run them, for tests that feed what the manifests
//! pass to the real binaries.
//!
//! [`Manifests::render`] renders a kustomization with the same kustomize CI uses
//! (`scripts/check-deploy.sh render`). [`Manifests::resolve_container`] then does what the
//! kubelet does before it starts a container: environment from `envFrom` and `env` (ConfigMap
//! and Secret keys, the downward API, `$(VAR)` references), ConfigMap and Secret volumes as
//! files, and the image's entrypoint (read from its Dockerfile under `deploy/docker`). A
//! test runs the result against a binary of `target/` and checks what the binary resolved.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use anyhow::{Context, bail};
use base64::Engine;
use serde::Deserialize;
use serde_yaml::Value;

use crate::repo_root;

/// Every resource of one rendered kustomization.
#[derive(Debug, Clone)]
pub struct Manifests {
    /// The resources, in kustomize's output order.
    pub resources: Vec<Value>,
}

/// What the cluster supplies that no manifest holds: the pod's downward-API fields and the
/// Secrets an overlay expects its users to create (their keys are listed in deploy/k8s's
/// README and overlay).
#[derive(Debug, Clone)]
pub struct ClusterFacts {
    /// `metadata.name` of the pod.
    pub pod_name: String,
    /// `metadata.namespace` of the pod.
    pub namespace: String,
    /// `status.podIP`.
    pub pod_ip: String,
    /// Secret name -> key -> value, for Secrets created outside the manifests.
    pub user_secrets: BTreeMap<String, BTreeMap<String, String>>,
}

/// A container ready to be started as a local process.
#[derive(Debug, Clone)]
pub struct ResolvedContainer {
    /// The image's entrypoint (or the container's `command`) followed by its `args`; paths
    /// under mounted volumes point into the directory given to `resolve_container`.
    pub argv: Vec<String>,
    /// The container's whole environment.
    pub env: BTreeMap<String, String>,
    /// Each volume mount's path in the container -> where it lives locally.
    pub mounts: BTreeMap<String, PathBuf>,
}

impl Manifests {
    /// Renders `deploy/k8s/<relative>` (an overlay directory) with kustomize.
    pub fn render(relative: &str) -> anyhow::Result<Manifests> {
        let dir = repo_root().join("deploy/k8s").join(relative);
        let output = Command::new(repo_root().join("scripts/check-deploy.sh"))
            .arg("render")
            .arg(&dir)
            .output()
            .context("running scripts/check-deploy.sh render")?;
        if !output.status.success() {
            bail!(
                "rendering {} failed: {}",
                dir.display(),
                String::from_utf8_lossy(&output.stderr)
            );
        }
        Manifests::parse(&String::from_utf8(output.stdout)?)
    }

    /// Parses a multi-document YAML stream.
    pub fn parse(text: &str) -> anyhow::Result<Manifests> {
        let mut resources = Vec::new();
        for document in serde_yaml::Deserializer::from_str(text) {
            let value = Value::deserialize(document).context("a rendered document")?;
            if !value.is_null() {
                resources.push(value);
            }
        }
        Ok(Manifests { resources })
    }

    /// The resource of this kind and name.
    pub fn get(&self, kind: &str, name: &str) -> Option<&Value> {
        self.resources.iter().find(|r| {
            str_at(r, &["kind"]) == Some(kind) && str_at(r, &["metadata", "name"]) == Some(name)
        })
    }

    /// Like [`Manifests::get`], as an error naming what is missing.
    pub fn require(&self, kind: &str, name: &str) -> anyhow::Result<&Value> {
        self.get(kind, name)
            .with_context(|| format!("no {kind} named {name} in the rendered manifests"))
    }

    /// Mutable access, for tests that break a manifest on purpose.
    pub fn get_mut(&mut self, kind: &str, name: &str) -> Option<&mut Value> {
        self.resources.iter_mut().find(|r| {
            str_at(r, &["kind"]) == Some(kind) && str_at(r, &["metadata", "name"]) == Some(name)
        })
    }

    /// Every resource of a kind.
    pub fn of_kind<'a>(&'a self, kind: &'a str) -> impl Iterator<Item = &'a Value> + 'a {
        self.resources
            .iter()
            .filter(move |r| str_at(r, &["kind"]) == Some(kind))
    }

    /// The value of `key` in the ConfigMap `name`.
    pub fn config_map_value(&self, name: &str, key: &str) -> anyhow::Result<String> {
        let map = self.require("ConfigMap", name)?;
        str_at(map, &["data", key])
            .map(str::to_string)
            .with_context(|| format!("ConfigMap {name} has no key {key}"))
    }

    /// Every key of the Secret `name` decoded (`data` is base64, `stringData` plain), or the
    /// user-created Secret of that name from `facts`.
    pub fn secret(
        &self,
        name: &str,
        facts: &ClusterFacts,
    ) -> anyhow::Result<Option<BTreeMap<String, String>>> {
        let Some(secret) = self.get("Secret", name) else {
            return Ok(facts.user_secrets.get(name).cloned());
        };
        let mut values = BTreeMap::new();
        if let Some(Value::Mapping(data)) = at(secret, &["data"]) {
            for (key, value) in data {
                let key = key.as_str().context("a Secret key")?.to_string();
                let encoded: String = value
                    .as_str()
                    .context("a Secret value")?
                    .split_whitespace()
                    .collect();
                let bytes = base64::engine::general_purpose::STANDARD
                    .decode(encoded)
                    .with_context(|| format!("Secret {name} key {key} is not base64"))?;
                values.insert(key, String::from_utf8(bytes)?);
            }
        }
        if let Some(Value::Mapping(data)) = at(secret, &["stringData"]) {
            for (key, value) in data {
                values.insert(
                    key.as_str().context("a Secret key")?.to_string(),
                    value.as_str().context("a Secret value")?.to_string(),
                );
            }
        }
        Ok(Some(values))
    }

    /// The pod template of a workload (Deployment, StatefulSet, Job).
    pub fn pod_spec(&self, kind: &str, name: &str) -> anyhow::Result<&Value> {
        at(self.require(kind, name)?, &["spec", "template", "spec"])
            .with_context(|| format!("{kind} {name} has no pod template"))
    }

    /// Resolves container `container` of the pod template of `kind`/`name` as the kubelet
    /// would; its ConfigMap and Secret volumes are written under `root`.
    pub fn resolve_container(
        &self,
        kind: &str,
        name: &str,
        container: &str,
        facts: &ClusterFacts,
        root: &Path,
    ) -> anyhow::Result<ResolvedContainer> {
        let pod = self.pod_spec(kind, name)?;
        let spec = find_container(pod, container)
            .with_context(|| format!("{kind} {name} has no container {container}"))?;
        let env = self.environment(spec, facts)?;
        let claim_templates: Vec<&str> =
            seq(self.require(kind, name)?, &["spec", "volumeClaimTemplates"])
                .filter_map(|claim| str_at(claim, &["metadata", "name"]))
                .collect();
        let mounts = self.materialize_volumes(pod, &claim_templates, spec, facts, root)?;
        let image = str_at(spec, &["image"]).context("the container has no image")?;
        let mut argv = match seq_of_strings(spec, &["command"])? {
            Some(command) => command,
            None => image_entrypoint(image)?,
        };
        argv.extend(seq_of_strings(spec, &["args"])?.unwrap_or_default());
        let argv = argv
            .iter()
            .map(|arg| relocate(&expand(arg, &env), &mounts))
            .collect();
        let env = env
            .into_iter()
            .map(|(key, value)| (key, relocate(&value, &mounts)))
            .collect();
        Ok(ResolvedContainer { argv, env, mounts })
    }

    /// The environment of container `container` of the pod template of `kind`/`name`, for
    /// containers of images not built here (Postgres).
    pub fn container_env(
        &self,
        kind: &str,
        name: &str,
        container: &str,
        facts: &ClusterFacts,
    ) -> anyhow::Result<BTreeMap<String, String>> {
        let pod = self.pod_spec(kind, name)?;
        let spec = find_container(pod, container)
            .with_context(|| format!("{kind} {name} has no container {container}"))?;
        self.environment(spec, facts)
    }

    /// `envFrom` in order, then `env` in order (later entries win, as in Kubernetes).
    fn environment(
        &self,
        container: &Value,
        facts: &ClusterFacts,
    ) -> anyhow::Result<BTreeMap<String, String>> {
        let mut env = BTreeMap::new();
        for source in seq(container, &["envFrom"]) {
            let optional = bool_at(source, &["configMapRef", "optional"])
                || bool_at(source, &["secretRef", "optional"]);
            if let Some(name) = str_at(source, &["configMapRef", "name"]) {
                match self.get("ConfigMap", name) {
                    Some(map) => {
                        if let Some(Value::Mapping(data)) = at(map, &["data"]) {
                            for (key, value) in data {
                                env.insert(
                                    key.as_str().context("a ConfigMap key")?.to_string(),
                                    value.as_str().context("a ConfigMap value")?.to_string(),
                                );
                            }
                        }
                    }
                    None if optional => {}
                    None => bail!("envFrom names the missing ConfigMap {name}"),
                }
            } else if let Some(name) = str_at(source, &["secretRef", "name"]) {
                match self.secret(name, facts)? {
                    Some(values) => env.extend(values),
                    None if optional => {}
                    None => bail!("envFrom names the missing Secret {name}"),
                }
            }
        }
        for variable in seq(container, &["env"]) {
            let key = str_at(variable, &["name"]).context("an env entry without a name")?;
            let value = match str_at(variable, &["value"]) {
                Some(value) => Some(expand(value, &env)),
                None => self.value_from(container, variable, facts)?,
            };
            if let Some(value) = value {
                env.insert(key.to_string(), value);
            }
        }
        Ok(env)
    }

    fn value_from(
        &self,
        container: &Value,
        variable: &Value,
        facts: &ClusterFacts,
    ) -> anyhow::Result<Option<String>> {
        let key = str_at(variable, &["name"]).unwrap_or("?");
        if let Some(reference) = at(variable, &["valueFrom", "secretKeyRef"]) {
            let (name, item) = reference_of(reference)?;
            let value = self
                .secret(name, facts)?
                .and_then(|values| values.get(item).cloned());
            return match value {
                Some(value) => Ok(Some(value)),
                None if bool_at(reference, &["optional"]) => Ok(None),
                None => bail!(
                    "env {key}: Secret {name} key {item} is neither in the manifests nor a user-created Secret"
                ),
            };
        }
        if let Some(reference) = at(variable, &["valueFrom", "configMapKeyRef"]) {
            let (name, item) = reference_of(reference)?;
            return match self.config_map_value(name, item) {
                Ok(value) => Ok(Some(value)),
                Err(_) if bool_at(reference, &["optional"]) => Ok(None),
                Err(error) => Err(error.context(format!("env {key}"))),
            };
        }
        if let Some(path) = str_at(variable, &["valueFrom", "fieldRef", "fieldPath"]) {
            return Ok(Some(match path {
                "metadata.name" => facts.pod_name.clone(),
                "metadata.namespace" => facts.namespace.clone(),
                "status.podIP" => facts.pod_ip.clone(),
                other => bail!("env {key}: fieldRef {other} is not simulated"),
            }));
        }
        if let Some(reference) = at(variable, &["valueFrom", "resourceFieldRef"]) {
            return Ok(Some(
                resource_field(container, reference).with_context(|| format!("env {key}"))?,
            ));
        }
        bail!("env {key} has neither a value nor a known valueFrom")
    }

    /// Writes each ConfigMap and Secret volume the container mounts under `root`, and makes an
    /// empty directory for every other volume (a StatefulSet's claim templates included).
    fn materialize_volumes(
        &self,
        pod: &Value,
        claim_templates: &[&str],
        container: &Value,
        facts: &ClusterFacts,
        root: &Path,
    ) -> anyhow::Result<BTreeMap<String, PathBuf>> {
        let mut mounts = BTreeMap::new();
        for mount in seq(container, &["volumeMounts"]) {
            let name = str_at(mount, &["name"]).context("a volumeMount without a name")?;
            let path = str_at(mount, &["mountPath"]).context("a volumeMount without a path")?;
            let volume = seq(pod, &["volumes"]).find(|v| str_at(v, &["name"]) == Some(name));
            let local = root.join(path.trim_start_matches('/'));
            std::fs::create_dir_all(&local)?;
            let Some(volume) = volume else {
                if !claim_templates.contains(&name) {
                    bail!("volumeMount {name} names no volume of the pod");
                }
                mounts.insert(path.to_string(), local);
                continue;
            };
            let files = if let Some(map) = str_at(volume, &["configMap", "name"]) {
                let map = self.require("ConfigMap", map)?;
                string_map(at(map, &["data"]))?
            } else if let Some(secret) = str_at(volume, &["secret", "secretName"]) {
                self.secret(secret, facts)?
                    .with_context(|| format!("volume {name}: no Secret {secret}"))?
            } else {
                BTreeMap::new()
            };
            for (file, content) in files {
                std::fs::write(local.join(file), content)?;
            }
            mounts.insert(path.to_string(), local);
        }
        Ok(mounts)
    }
}

/// The binary of `target/<profile>/` that an argv's first element names
/// (`/usr/local/bin/sgwam-worker` -> `target/debug/sgwam-worker`).
pub fn local_binary(argv0: &str) -> anyhow::Result<PathBuf> {
    let name = Path::new(argv0)
        .file_name()
        .context("an empty entrypoint")?;
    // tests/…/target/debug/deps/<test>-xxxx -> target/debug/<name>
    let exe = std::env::current_exe()?;
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .context("the test executable is not in target/<profile>/deps")?;
    let path = dir.join(name);
    if !path.exists() {
        bail!(
            "{} is missing: run `cargo build --workspace --bins` first",
            path.display()
        );
    }
    Ok(path)
}

impl ResolvedContainer {
    /// Runs the container's command locally with `extra` arguments appended and nothing of
    /// this process's environment but the container's.
    pub fn run(&self, extra: &[&str]) -> anyhow::Result<Output> {
        let (program, args) = self.argv.split_first().context("an empty command")?;
        Command::new(local_binary(program)?)
            .args(args)
            .args(extra)
            .env_clear()
            .envs(&self.env)
            .output()
            .with_context(|| format!("running {program}"))
    }
}

/// The `ENTRYPOINT` of the image's Dockerfile: `…/sgwam-worker:TAG` is built by
/// `deploy/docker/worker.Dockerfile`.
pub fn image_entrypoint(image: &str) -> anyhow::Result<Vec<String>> {
    let repository = image.rsplit('/').next().unwrap_or(image);
    let name = repository.split([':', '@']).next().unwrap_or(repository);
    let component = name.strip_prefix("sgwam-").with_context(|| {
        format!("image {image}: only sgwam-* images are built from deploy/docker")
    })?;
    let path = repo_root()
        .join("deploy/docker")
        .join(format!("{component}.Dockerfile"));
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("image {image}: reading {}", path.display()))?;
    let line = text
        .lines()
        .rfind(|line| line.trim_start().starts_with("ENTRYPOINT"))
        .with_context(|| format!("{} has no ENTRYPOINT", path.display()))?;
    let json = line.trim_start().trim_start_matches("ENTRYPOINT").trim();
    serde_json::from_str(json)
        .with_context(|| format!("{}: ENTRYPOINT is not the exec (JSON) form", path.display()))
}

/// Kubernetes' `$(VAR)` expansion: known variables are replaced, unknown references stay as
/// they are, `$$` is a literal `$`.
pub fn expand(text: &str, env: &BTreeMap<String, String>) -> String {
    let mut out = String::new();
    let mut rest = text;
    while let Some(index) = rest.find('$') {
        out.push_str(&rest[..index]);
        let tail = &rest[index..];
        if let Some(after) = tail.strip_prefix("$$") {
            out.push('$');
            rest = after;
        } else if let Some(reference) = tail.strip_prefix("$(")
            && let Some(end) = reference.find(')')
            && let Some(value) = env.get(&reference[..end])
        {
            out.push_str(value);
            rest = &reference[end + 1..];
        } else {
            out.push('$');
            rest = &tail[1..];
        }
    }
    out.push_str(rest);
    out
}

/// Points paths under a container mount path at the local copy of that mount.
fn relocate(text: &str, mounts: &BTreeMap<String, PathBuf>) -> String {
    let mut out = text.to_string();
    // The longest mount path first, so /data/runs is not taken for /data.
    let mut paths: Vec<_> = mounts.iter().collect();
    paths.sort_by_key(|(path, _)| std::cmp::Reverse(path.len()));
    for (path, local) in paths {
        let prefixed = format!("{path}/");
        if let Some(index) = out.find(&prefixed) {
            out = format!(
                "{}{}/{}",
                &out[..index],
                local.display(),
                &out[index + prefixed.len()..]
            );
        } else if out == *path || out.ends_with(&format!("={path}")) {
            out = out.replacen(path.as_str(), &local.display().to_string(), 1);
        }
    }
    out
}

/// The downward API's `resourceFieldRef`: the container's CPU request or limit in units of
/// the divisor, rounded up, as the kubelet reports it.
fn resource_field(container: &Value, reference: &Value) -> anyhow::Result<String> {
    let resource = str_at(reference, &["resource"]).context("resourceFieldRef.resource")?;
    let (section, name) = resource
        .split_once('.')
        .with_context(|| format!("resourceFieldRef {resource}"))?;
    if name != "cpu" {
        bail!("resourceFieldRef {resource}: only CPU is simulated");
    }
    let quantity = scalar_at(container, &["resources", section, name])
        .with_context(|| format!("resourceFieldRef {resource}: the container sets no {resource} (the node's allocatable CPUs would be used)"))?;
    let divisor = scalar_at(reference, &["divisor"]).unwrap_or_else(|| "1".into());
    let value = (cpu_cores(&quantity)? / cpu_cores(&divisor)?).ceil();
    Ok(format!("{value}"))
}

/// A CPU quantity in cores: `2`, `1.5`, `500m`.
pub fn cpu_cores(quantity: &str) -> anyhow::Result<f64> {
    let parsed = match quantity.strip_suffix('m') {
        Some(milli) => milli.parse::<f64>().map(|m| m / 1000.0),
        None => quantity.parse::<f64>(),
    };
    parsed.with_context(|| format!("`{quantity}` is not a CPU quantity"))
}

/// The container named `name` of a pod spec.
pub fn find_container<'a>(pod: &'a Value, name: &str) -> Option<&'a Value> {
    seq(pod, &["containers"]).find(|c| str_at(c, &["name"]) == Some(name))
}

/// The init container named `name` of a pod spec.
pub fn find_init_container<'a>(pod: &'a Value, name: &str) -> Option<&'a Value> {
    seq(pod, &["initContainers"]).find(|c| str_at(c, &["name"]) == Some(name))
}

/// The value at a path of mapping keys.
pub fn at<'a>(value: &'a Value, path: &[&str]) -> Option<&'a Value> {
    path.iter().try_fold(value, |value, key| value.get(*key))
}

/// The string at a path.
pub fn str_at<'a>(value: &'a Value, path: &[&str]) -> Option<&'a str> {
    at(value, path).and_then(Value::as_str)
}

/// A scalar at a path as text (YAML may type `cpu: 2` as a number).
pub fn scalar_at(value: &Value, path: &[&str]) -> Option<String> {
    match at(value, path)? {
        Value::String(text) => Some(text.clone()),
        Value::Number(number) => Some(number.to_string()),
        _ => None,
    }
}

/// The sequence at a path (empty when absent).
pub fn seq<'a>(value: &'a Value, path: &[&str]) -> impl Iterator<Item = &'a Value> + 'a {
    at(value, path)
        .and_then(Value::as_sequence)
        .into_iter()
        .flatten()
}

fn bool_at(value: &Value, path: &[&str]) -> bool {
    at(value, path).and_then(Value::as_bool).unwrap_or(false)
}

fn seq_of_strings(value: &Value, path: &[&str]) -> anyhow::Result<Option<Vec<String>>> {
    let Some(items) = at(value, path) else {
        return Ok(None);
    };
    let items = items
        .as_sequence()
        .with_context(|| format!("{} is not a list", path.join(".")))?;
    items
        .iter()
        .map(|item| {
            item.as_str()
                .map(str::to_string)
                .with_context(|| format!("{} holds a non-string", path.join(".")))
        })
        .collect::<anyhow::Result<Vec<_>>>()
        .map(Some)
}

fn string_map(value: Option<&Value>) -> anyhow::Result<BTreeMap<String, String>> {
    let mut map = BTreeMap::new();
    if let Some(Value::Mapping(data)) = value {
        for (key, value) in data {
            map.insert(
                key.as_str().context("a key")?.to_string(),
                value.as_str().context("a value")?.to_string(),
            );
        }
    }
    Ok(map)
}

fn reference_of(reference: &Value) -> anyhow::Result<(&str, &str)> {
    Ok((
        str_at(reference, &["name"]).context("a key reference without a name")?,
        str_at(reference, &["key"]).context("a key reference without a key")?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expansion_follows_kubernetes() {
        let env = BTreeMap::from([("POD_IP".to_string(), "10.0.0.7".to_string())]);
        assert_eq!(expand("$(POD_IP):1", &env), "10.0.0.7:1");
        assert_eq!(expand("$(MISSING)", &env), "$(MISSING)");
        assert_eq!(expand("$$(POD_IP)", &env), "$(POD_IP)");
    }

    #[test]
    fn cpu_quantities() {
        assert_eq!(cpu_cores("2").unwrap(), 2.0);
        assert_eq!(cpu_cores("500m").unwrap(), 0.5);
        assert!(cpu_cores("two").is_err());
    }

    #[test]
    fn paths_under_mounts_are_relocated() {
        let mounts = BTreeMap::from([
            ("/etc/sgwam".to_string(), PathBuf::from("/tmp/x/etc/sgwam")),
            ("/data".to_string(), PathBuf::from("/tmp/x/data")),
        ]);
        assert_eq!(
            relocate("--config=/etc/sgwam/coordinator.yaml", &mounts),
            "--config=/tmp/x/etc/sgwam/coordinator.yaml"
        );
        assert_eq!(relocate("/data", &mounts), "/tmp/x/data");
        assert_eq!(relocate("/etc/sgwamx", &mounts), "/etc/sgwamx");
    }
}
