//! The Kubernetes manifests describe a system that works: the `smoke` overlay is rendered
//! with `kubectl kustomize`, and every pod it declares (replay StatefulSet replicas, the
//! learner with its init container, the actor Deployment's replicas) is started as local
//! processes with exactly its container's command, arguments and environment (ConfigMap
//! `envFrom`, `fieldRef` pod names, `$(VAR)` expansion as Kubernetes does it). The only
//! additions are the Secret's token value and `VLNGPT_ADDRESS_MAP`, which maps service
//! names and container ports to loopback ports. The cluster must train: actors insert,
//! the learner steps and publishes, and actors pick up new versions. The same runs again
//! with the TLS component added and its Secret materialised at its mount path: everything
//! then speaks TLS (a plain-text client is refused) and the cluster still trains.
//!
//! The TLS run is repeated with the container images (`scripts/image.sh`, which `make test`
//! runs): each container of each pod is a container of its image in one podman pod, with
//! the manifests' security context, volumes and Secret files.
//!
//! Skipped (with a message) where kubectl is not installed or the images were not built; a
//! failure under `CI=true`.

use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Write};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use serde_json::Value;

const TOKEN: &str = "manifest-test-token-7f3a";

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn render(overlay: &str) -> Option<Vec<Value>> {
    render_dir(&repo_root().join("k8s/overlays").join(overlay))
}

/// `kubectl kustomize DIR` as JSON documents; `None` (skip) without kubectl.
fn render_dir(dir: &Path) -> Option<Vec<Value>> {
    let out = match Command::new("kubectl").arg("kustomize").arg(dir).output() {
        Ok(o) => o,
        Err(e) => {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "kubectl is not available ({e}) and CI=true: the manifests must be tested (scripts/setup.sh installs it)"
            );
            eprintln!("skipping: kubectl is not available ({e})");
            return None;
        }
    };
    assert!(out.status.success(), "kubectl kustomize failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).expect("utf-8 manifests");
    let docs = serde_yaml_ng::Deserializer::from_str(&text)
        .map(|d| <Value as serde::Deserialize>::deserialize(d).expect("yaml document"))
        .filter(|v| !v.is_null())
        .collect();
    Some(docs)
}

/// Kubernetes' `$(VAR)` expansion: defined variables are replaced, `$$` escapes, anything
/// else is left as written.
fn expand(text: &str, env: &BTreeMap<String, String>) -> String {
    let mut out = String::new();
    let mut rest = text;
    while let Some(i) = rest.find('$') {
        out.push_str(&rest[..i]);
        let tail = &rest[i..];
        if let Some(t) = tail.strip_prefix("$$") {
            out.push('$');
            rest = t;
        } else if let Some(end) = tail.strip_prefix("$(").and_then(|t| t.find(')')) {
            let name = &tail[2..2 + end];
            match env.get(name) {
                Some(v) => out.push_str(v),
                None => out.push_str(&tail[..3 + end]),
            }
            rest = &tail[3 + end..];
        } else {
            out.push('$');
            rest = &tail[1..];
        }
    }
    out.push_str(rest);
    out
}

fn strings(v: &Value) -> Vec<String> {
    v.as_array().map(|a| a.iter().map(|s| s.as_str().expect("string").to_string()).collect()).unwrap_or_default()
}

/// One container as the manifests declare it.
#[derive(Debug, Clone)]
struct Container {
    name: String,
    /// The image name as rendered, e.g. `vlngpt:0.1.0`.
    image: String,
    command: Vec<String>,
    args: Vec<String>,
    env: Vec<Value>,
    env_from: Vec<Value>,
    working_dir: Option<String>,
    ports: Vec<(String, u16)>,
    /// Volume mounts: volume name, mount path.
    mounts: Vec<(String, String)>,
}

impl Container {
    fn parse(v: &Value) -> Self {
        Self {
            name: v["name"].as_str().expect("container name").to_string(),
            image: v["image"].as_str().expect("container image").to_string(),
            command: strings(&v["command"]),
            args: strings(&v["args"]),
            env: v["env"].as_array().cloned().unwrap_or_default(),
            env_from: v["envFrom"].as_array().cloned().unwrap_or_default(),
            working_dir: v["workingDir"].as_str().map(str::to_string),
            ports: v["ports"]
                .as_array()
                .map(|ps| {
                    ps.iter()
                        .map(|p| {
                            (
                                p["name"].as_str().unwrap_or("").to_string(),
                                p["containerPort"].as_u64().expect("port") as u16,
                            )
                        })
                        .collect()
                })
                .unwrap_or_default(),
            mounts: v["volumeMounts"]
                .as_array()
                .into_iter()
                .flatten()
                .map(|m| {
                    (
                        m["name"].as_str().expect("volume name").to_string(),
                        m["mountPath"].as_str().expect("mountPath").to_string(),
                    )
                })
                .collect(),
        }
    }

    /// The environment Kubernetes would give it in pod `pod`.
    fn environment(
        &self,
        pod: &str,
        config_maps: &HashMap<String, BTreeMap<String, String>>,
    ) -> BTreeMap<String, String> {
        let mut env = BTreeMap::new();
        for source in &self.env_from {
            let name = source["configMapRef"]["name"].as_str().expect("only configMapRef envFrom is used");
            env.extend(
                config_maps.get(name).unwrap_or_else(|| panic!("ConfigMap {name} not in the manifests")).clone(),
            );
        }
        for var in &self.env {
            let name = var["name"].as_str().expect("env name").to_string();
            let value = if let Some(v) = var["value"].as_str() {
                expand(v, &env)
            } else if let Some(field) = var["valueFrom"]["fieldRef"]["fieldPath"].as_str() {
                assert_eq!(field, "metadata.name", "only the pod name is taken from the downward API");
                pod.to_string()
            } else if var["valueFrom"]["secretKeyRef"].is_object() {
                let r = &var["valueFrom"]["secretKeyRef"];
                assert_eq!((r["name"].as_str(), r["key"].as_str()), (Some("vlngpt-auth"), Some("token")));
                TOKEN.to_string()
            } else if let Some(r) = var["valueFrom"]["configMapKeyRef"].as_object() {
                let cm = r["name"].as_str().expect("name");
                config_maps[cm][r["key"].as_str().expect("key")].clone()
            } else {
                panic!("unsupported env source for {name}: {var}");
            };
            env.insert(name, value);
        }
        env
    }
}

/// A pod to run.
#[derive(Debug, Clone)]
struct Pod {
    name: String,
    component: String,
    init: Vec<Container>,
    containers: Vec<Container>,
    /// Every volume by name: the Secret it holds, or `None` for an emptyDir or a claim.
    volumes: HashMap<String, Option<String>>,
}

impl Pod {
    /// Secret volumes of its containers: secret name and mount path.
    fn secret_mounts(&self) -> Vec<(String, String)> {
        self.containers
            .iter()
            .chain(&self.init)
            .flat_map(|c| c.mounts.iter())
            .filter_map(|(volume, path)| Some((self.volumes[volume].clone()?, path.clone())))
            .collect()
    }
}

fn pods(docs: &[Value]) -> Vec<Pod> {
    let mut out = Vec::new();
    for d in docs {
        let kind = d["kind"].as_str().unwrap_or("");
        if kind != "StatefulSet" && kind != "Deployment" {
            continue;
        }
        let name = d["metadata"]["name"].as_str().expect("name");
        let replicas = d["spec"]["replicas"].as_u64().unwrap_or(1);
        let spec = &d["spec"]["template"]["spec"];
        let component = d["spec"]["template"]["metadata"]["labels"]["app.kubernetes.io/component"]
            .as_str()
            .expect("component label")
            .to_string();
        let parse = |v: &Value| v.as_array().map(|a| a.iter().map(Container::parse).collect()).unwrap_or_default();
        let mut volumes: HashMap<String, Option<String>> = spec["volumes"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|v| {
                let name = v["name"].as_str().expect("volume name").to_string();
                let source = if let Some(secret) = v["secret"]["secretName"].as_str() {
                    Some(secret.to_string())
                } else {
                    assert!(v["emptyDir"].is_object(), "{name}: only Secret and emptyDir volumes are used");
                    None
                };
                (name, source)
            })
            .collect();
        for claim in d["spec"]["volumeClaimTemplates"].as_array().into_iter().flatten() {
            volumes.insert(claim["metadata"]["name"].as_str().expect("claim name").to_string(), None);
        }
        let init: Vec<Container> = parse(&spec["initContainers"]);
        let containers: Vec<Container> = parse(&spec["containers"]);
        for c in containers.iter().chain(&init) {
            for (volume, _) in &c.mounts {
                assert!(volumes.contains_key(volume), "{name}: volume {volume} is not declared");
            }
        }
        for i in 0..replicas {
            let pod = if kind == "StatefulSet" { format!("{name}-{i}") } else { format!("{name}-7d9f-{i}") };
            out.push(Pod {
                name: pod,
                component: component.clone(),
                init: init.clone(),
                containers: containers.clone(),
                volumes: volumes.clone(),
            });
        }
    }
    out
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("addr").port()
}

/// Loopback ports for every pod's container ports, and the dial names of the Services.
struct Network {
    /// (pod, container port) → loopback port.
    ports: HashMap<(String, u16), u16>,
    /// `name:port` the manifests dial → `127.0.0.1:port`.
    services: Vec<(String, String)>,
    /// Where servers listen: loopback for processes; every address of the pod's network
    /// namespace for containers, so that ports published to the host reach them.
    listen_host: &'static str,
}

impl Network {
    fn new(docs: &[Value], pods: &[Pod], listen_host: &'static str) -> Self {
        let mut ports = HashMap::new();
        for p in pods {
            for c in &p.containers {
                for &(_, port) in &c.ports {
                    ports.insert((p.name.clone(), port), free_port());
                }
            }
        }
        let mut services = Vec::new();
        for d in docs.iter().filter(|d| d["kind"] == "Service") {
            let svc = d["metadata"]["name"].as_str().expect("service name");
            let component = d["spec"]["selector"]["app.kubernetes.io/component"].as_str().expect("selector");
            let headless = d["spec"]["clusterIP"].as_str() == Some("None");
            let members: Vec<&Pod> = pods.iter().filter(|p| p.component == component).collect();
            assert!(!members.is_empty(), "service {svc} selects no pod");
            for sp in d["spec"]["ports"].as_array().expect("ports") {
                let port = sp["port"].as_u64().expect("port") as u16;
                let target = sp["targetPort"].as_str().expect("named targetPort");
                for (i, pod) in members.iter().enumerate() {
                    let container_port = pod
                        .containers
                        .iter()
                        .flat_map(|c| c.ports.iter())
                        .find(|(n, _)| n == target)
                        .unwrap_or_else(|| panic!("{svc}: no container port named {target}"))
                        .1;
                    let local = ports[&(pod.name.clone(), container_port)];
                    if headless {
                        services.push((format!("{}.{svc}:{port}", pod.name), format!("127.0.0.1:{local}")));
                    } else if i == 0 {
                        services.push((format!("{svc}:{port}"), format!("127.0.0.1:{local}")));
                    }
                }
            }
        }
        Self { ports, services, listen_host }
    }

    /// The address map of `pod`: its own listen addresses, then every service name.
    fn map_for(&self, pod: &Pod) -> String {
        let mut entries: Vec<String> = Vec::new();
        for c in &pod.containers {
            for &(_, port) in &c.ports {
                entries.push(format!("0.0.0.0:{port}={}:{}", self.listen_host, self.ports[&(pod.name.clone(), port)]));
            }
        }
        entries.extend(self.services.iter().map(|(a, b)| format!("{a}={b}")));
        entries.join(",")
    }

    fn metrics(&self, pod: &Pod) -> String {
        let port = pod.containers[0].ports.iter().find(|(n, _)| n == "metrics").expect("metrics port").1;
        format!("127.0.0.1:{}", self.ports[&(pod.name.clone(), port)])
    }
}

/// How the pods' containers are started.
enum Engine {
    /// As local processes of the binaries this test was built with, in a directory per pod.
    Process,
    /// As containers of the images, all in one podman pod (one network namespace).
    Podman(Podman),
}

/// The images under test and the podman pod they run in.
struct Podman {
    /// Manifest image name (`vlngpt`, `vlngpt-replay`) → local image.
    images: HashMap<String, String>,
    /// site-packages of the venv whose libtorch is mounted read-only into a reduced image
    /// (built without its libtorch layer, `scripts/image.sh --reduced`).
    torch_site: Option<PathBuf>,
    pod: String,
}

impl Podman {
    /// The images named by `VLNGPT_TEST_IMAGE` and `VLNGPT_TEST_REPLAY_IMAGE` (set by
    /// `scripts/image.sh smoke`); `None` (skip, or a failure under `CI=true`) without them.
    fn from_env() -> Option<Self> {
        let (Ok(vlngpt), Ok(replay)) = (std::env::var("VLNGPT_TEST_IMAGE"), std::env::var("VLNGPT_TEST_REPLAY_IMAGE"))
        else {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "CI=true but VLNGPT_TEST_IMAGE / VLNGPT_TEST_REPLAY_IMAGE are not set: the images must be \
                 tested (make test builds them with scripts/image.sh)"
            );
            eprintln!("skipping: VLNGPT_TEST_IMAGE is not set (scripts/image.sh builds the images and sets it)");
            return None;
        };
        let images = HashMap::from([("vlngpt".to_string(), vlngpt), ("vlngpt-replay".to_string(), replay)]);
        let torch_site = std::env::var_os("VLNGPT_TEST_TORCH_SITE").map(PathBuf::from);
        Some(Self { images, torch_site, pod: format!("vlngpt-manifest-test-{}", std::process::id()) })
    }

    /// Creates the pod with every allocated port published on the host's loopback.
    fn create_pod(&self, net: &Network) -> PodmanPod {
        let mut cmd = Command::new("podman");
        cmd.args(["pod", "create", "--name", &self.pod]);
        for port in net.ports.values() {
            cmd.arg("--publish").arg(format!("127.0.0.1:{port}:{port}"));
        }
        let out = cmd.output().expect("podman runs");
        assert!(out.status.success(), "podman pod create failed: {}", String::from_utf8_lossy(&out.stderr));
        PodmanPod(self.pod.clone())
    }
}

/// Removes the podman pod (and whatever still runs in it) when dropped.
struct PodmanPod(String);

impl Drop for PodmanPod {
    fn drop(&mut self) {
        let _ = Command::new("podman").args(["pod", "rm", "--force", "--time", "5", &self.0]).output();
    }
}

/// The uid and gid the images run as (`USER` in the Dockerfile, `runAsUser` in the manifests).
const IMAGE_UID: u32 = 10001;

/// The binary the image's `argv[0]` names, as this build made it.
fn local_binary(name: &str) -> PathBuf {
    let vlngpt = PathBuf::from(env!("CARGO_BIN_EXE_vlngpt"));
    let path = match name {
        "vlngpt" => vlngpt,
        "vlngpt-replay" => vlngpt.with_file_name("vlngpt-replay"),
        other => panic!("the images hold vlngpt and vlngpt-replay, not {other}"),
    };
    assert!(path.exists(), "{} is missing: cargo build -p vlngpt-replay", path.display());
    path
}

/// The host directory that holds volume `volume` of `pod` (a claim or an emptyDir), made
/// writable by the image's user.
fn volume_dir(root: &Path, pod: &Pod, volume: &str) -> PathBuf {
    let dir = root.join(&pod.name).join("volumes").join(volume);
    if !dir.exists() {
        std::fs::create_dir_all(&dir).expect("volume dir");
        std::os::unix::fs::chown(&dir, Some(IMAGE_UID), Some(IMAGE_UID)).expect("chown volume to the image's user");
    }
    dir
}

/// Where the test materialises Secret `secret` for the containers of `pod`.
fn secret_dir(root: &Path, pod: &Pod, secret: &str) -> PathBuf {
    root.join(&pod.name).join("secrets").join(secret)
}

/// The command that runs container `c` of `pod`: a process in `root/<pod>` or a container.
fn command_for(
    engine: &Engine,
    c: &Container,
    pod: &Pod,
    root: &Path,
    address_map: &str,
    cms: &HashMap<String, BTreeMap<String, String>>,
) -> Command {
    assert_eq!(c.working_dir.as_deref(), Some("/var/lib/vlngpt"), "{}: paths are relative to the working dir", c.name);
    let mut env = c.environment(&pod.name, cms);
    env.insert(vlngpt_proto::transport::ADDRESS_MAP_ENV.to_string(), address_map.to_string());
    let argv: Vec<String> = c.command.iter().chain(&c.args).map(|a| expand(a, &env)).collect();
    for a in &argv {
        assert!(!a.contains("$("), "{}: unexpanded variable in {a}", c.name);
    }
    let image = c.image.split(':').next().expect("image name");
    assert_eq!(
        argv[0],
        if image == "vlngpt-replay" { "vlngpt-replay" } else { "vlngpt" },
        "{}: the binary of image {image}",
        c.name
    );
    match engine {
        Engine::Process => {
            let cwd = root.join(&pod.name);
            let mut cmd = Command::new(local_binary(&argv[0]));
            cmd.args(&argv[1..])
                .current_dir(&cwd)
                .env_clear()
                .env("PATH", std::env::var("PATH").unwrap_or_default())
                .env("HOME", &cwd)
                .envs(&env);
            cmd
        }
        Engine::Podman(p) => {
            let local = p.images.get(image).unwrap_or_else(|| panic!("{}: no test image for {image}", c.name));
            let mut cmd = Command::new("podman");
            cmd.args(["run", "--rm", "--pod", &p.pod, "--name", &format!("{}-{}-{}", p.pod, pod.name, c.name)])
                // what the manifests' securityContext asks for
                .args(["--read-only", "--user", &format!("{IMAGE_UID}:{IMAGE_UID}"), "--cap-drop", "ALL"])
                .args(["--security-opt", "no-new-privileges", "--workdir", "/var/lib/vlngpt"])
                .args(["--entrypoint", &argv[0]]);
            for (volume, path) in &c.mounts {
                let spec = match &pod.volumes[volume] {
                    Some(secret) => format!("{}:{path}:ro", secret_dir(root, pod, secret).display()),
                    None => format!("{}:{path}", volume_dir(root, pod, volume).display()),
                };
                cmd.arg("--volume").arg(spec);
            }
            if let Some(site) = &p.torch_site {
                for (from, to) in [("torch/lib", "torch/lib"), ("nvidia", "nvidia")] {
                    cmd.arg("--volume").arg(format!("{}:/opt/torch/site-packages/{to}:ro", site.join(from).display()));
                }
            }
            for (k, v) in &env {
                cmd.arg("--env").arg(format!("{k}={v}"));
            }
            cmd.arg(local).args(&argv[1..]);
            cmd
        }
    }
}

fn http_get(addr: &str, path: &str) -> Option<String> {
    let mut s = std::net::TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").ok()?;
    let mut body = String::new();
    s.read_to_string(&mut body).ok()?;
    Some(body)
}

/// Sum of a metric over its label sets.
fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .filter(|l| l.starts_with(name) && matches!(l.as_bytes().get(name.len()), Some(b' ' | b'{')))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// Running containers: name, log file, process.
struct Running(Vec<(String, PathBuf, Child)>);

impl Running {
    fn terminate(&mut self) -> Vec<(String, Option<std::process::ExitStatus>)> {
        for (_, _, c) in &self.0 {
            let _ = Command::new("kill").arg("-TERM").arg(c.id().to_string()).status();
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        let mut out = Vec::new();
        for (name, _, c) in &mut self.0 {
            let status = loop {
                match c.try_wait() {
                    Ok(Some(s)) => break Some(s),
                    _ if Instant::now() > deadline => {
                        let _ = c.kill();
                        let _ = c.wait();
                        break None;
                    }
                    _ => std::thread::sleep(Duration::from_millis(100)),
                }
            };
            out.push((name.clone(), status));
        }
        self.0.clear();
        out
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        for (_, _, c) in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn tail(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(30)..].join("\n")
}

/// The data of every ConfigMap, by name.
fn config_maps(docs: &[Value]) -> HashMap<String, BTreeMap<String, String>> {
    docs.iter()
        .filter(|d| d["kind"] == "ConfigMap")
        .map(|d| {
            let data = d["data"].as_object().expect("data");
            let map = data.iter().map(|(k, v)| (k.clone(), v.as_str().expect("string value").to_string())).collect();
            (d["metadata"]["name"].as_str().expect("name").to_string(), map)
        })
        .collect()
}

#[test]
fn the_smoke_overlay_trains_when_run_as_written() {
    let Some(docs) = render("smoke") else { return };
    run_and_check(&Engine::Process, &docs, &HashMap::new());
}

#[test]
fn the_smoke_overlay_with_the_tls_component_trains_over_tls() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let Some((docs, secrets)) = smoke_with_tls(tmp.path()) else { return };
    run_and_check(&Engine::Process, &docs, &secrets);
}

/// The images themselves, as a cluster would run them: every workload of the smoke overlay
/// with TLS is a container of its image in one podman pod, as the manifests' user with a
/// read-only root file system, dropped capabilities, claims and emptyDirs as writable
/// volumes, the TLS Secret as read-only files and the ConfigMap as environment.
#[test]
fn the_smoke_overlay_with_tls_trains_as_containers_of_the_images() {
    let Some(podman) = Podman::from_env() else { return };
    let tmp = tempfile::tempdir().expect("tempdir");
    let Some((docs, secrets)) = smoke_with_tls(tmp.path()) else { return };
    run_and_check(&Engine::Podman(podman), &docs, &secrets);
}

/// The smoke overlay with the TLS component, rendered, and its Secret `vlngpt-tls`
/// written under `dir`.
fn smoke_with_tls(dir: &Path) -> Option<(Vec<Value>, Secrets)> {
    let root = repo_root().canonicalize().expect("repo root");
    // kustomize takes only relative paths: climb from the temporary directory to /
    let up = "../".repeat(dir.canonicalize().expect("tmp").components().count() - 1);
    let root = PathBuf::from(format!("{up}{}", root.display().to_string().trim_start_matches('/')));
    std::fs::write(
        dir.join("kustomization.yaml"),
        format!(
            "apiVersion: kustomize.config.k8s.io/v1beta1\nkind: Kustomization\nresources:\n  - {}\ncomponents:\n  - {}\n",
            root.join("k8s/overlays/smoke").display(),
            root.join("k8s/components/tls").display()
        ),
    )
    .expect("kustomization");
    let docs = render_dir(dir)?;
    // the Secret vlngpt-tls: one certificate, named as k8s/README.md says, for every server
    let certs = vlngpt_tests::write_test_certs(&dir.join("secret"), &["vlngpt"]);
    let files = vec![("tls.crt", certs.cert), ("tls.key", certs.key), ("ca.crt", certs.ca)];
    Some((docs, HashMap::from([("vlngpt-tls".to_string(), files)])))
}

/// Secret contents by name: file name in the volume and where the test keeps it.
type Secrets = HashMap<String, Vec<(&'static str, PathBuf)>>;

/// Runs every pod of `docs` as written and checks that the cluster trains.
fn run_and_check(engine: &Engine, docs: &[Value], secrets: &Secrets) {
    let docs = docs.to_vec();
    let config_maps = config_maps(&docs);
    let pods = pods(&docs);
    let count = |c: &str| pods.iter().filter(|p| p.component == c).count();
    assert_eq!((count("replay"), count("learner"), count("actor")), (2, 1, 2), "{pods:?}");
    let net = Network::new(&docs, &pods, if matches!(engine, Engine::Podman(_)) { "0.0.0.0" } else { "127.0.0.1" });
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    let logs = root.join("logs");
    std::fs::create_dir_all(&logs).expect("logs");
    let _pod = match engine {
        Engine::Podman(p) => Some(p.create_pod(&net)),
        Engine::Process => None,
    };

    // secret volumes (at their mount paths for processes), then init containers run to
    // completion first, as in the pod
    for pod in &pods {
        let cwd = root.join(&pod.name);
        std::fs::create_dir_all(&cwd).expect("pod dir");
        for (secret, mount) in &pod.secret_mounts() {
            let dir = match engine {
                Engine::Process => cwd
                    .join(mount.strip_prefix("/var/lib/vlngpt/").expect("secrets mounted under the working directory")),
                Engine::Podman(_) => secret_dir(root, pod, secret),
            };
            let files = secrets.get(secret).unwrap_or_else(|| panic!("the test has no Secret {secret}"));
            std::fs::create_dir_all(&dir).expect("mount dir");
            for (name, source) in files {
                std::fs::copy(source, dir.join(name)).expect("secret file");
                // a Secret volume's default mode: readable by the pod's user
                std::fs::set_permissions(dir.join(name), std::fs::Permissions::from_mode(0o644))
                    .expect("secret file mode");
            }
        }
        for c in &pod.init {
            let log = logs.join(format!("{}-{}.log", pod.name, c.name));
            let out = command_for(engine, c, pod, root, &net.map_for(pod), &config_maps)
                .output()
                .expect("run init container");
            std::fs::write(&log, [&out.stdout[..], &out.stderr[..]].concat()).expect("log");
            assert!(out.status.success(), "init container {} of {} failed:\n{}", c.name, pod.name, tail(&log));
        }
    }
    let mut running = Running(Vec::new());
    for pod in &pods {
        for c in &pod.containers {
            let path = logs.join(format!("{}-{}.log", pod.name, c.name));
            let log = std::fs::File::create(&path).expect("log");
            let child = command_for(engine, c, pod, root, &net.map_for(pod), &config_maps)
                .stdout(log.try_clone().expect("log"))
                .stderr(log)
                .spawn()
                .expect("start container");
            running.0.push((pod.name.clone(), path, child));
        }
    }

    let learner = pods.iter().find(|p| p.component == "learner").expect("learner");
    let shards: Vec<&Pod> = pods.iter().filter(|p| p.component == "replay").collect();
    let actors: Vec<&Pod> = pods.iter().filter(|p| p.component == "actor").collect();
    let seeded: f64 = config_maps["vlngpt-config"]["VLNGPT_SEED_TRAJECTORIES"].parse().expect("seed count");
    let deadline = Instant::now() + Duration::from_secs(400);
    let mut last;
    let trained = loop {
        for (name, log, child) in &mut running.0 {
            if let Ok(Some(status)) = child.try_wait() {
                panic!("{name} exited ({status}):\n{}", tail(log));
            }
        }
        let l = http_get(&net.metrics(learner), "/metrics").unwrap_or_default();
        let steps = metric(&l, "vlngpt_learner_steps_total");
        let version = metric(&l, "vlngpt_learner_weight_version");
        let inserts: f64 = shards
            .iter()
            .map(|s| metric(&http_get(&net.metrics(s), "/metrics").unwrap_or_default(), "vlngpt_replay_inserts_total"))
            .sum();
        let actor_versions: Vec<f64> = actors
            .iter()
            .map(|a| metric(&http_get(&net.metrics(a), "/metrics").unwrap_or_default(), "vlngpt_actor_policy_version"))
            .collect();
        last = format!(
            "learner steps {steps}, version {version}; replay inserts {inserts}; actor versions {actor_versions:?}"
        );
        if steps >= 12.0 && version >= 3.0 && inserts > seeded && actor_versions.iter().all(|&v| v >= 2.0) {
            break true;
        }
        if Instant::now() > deadline {
            break false;
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    let health = http_get(&net.metrics(learner), "/healthz").unwrap_or_default();
    // with the Secret vlngpt-tls mounted, the shards speak TLS only
    let tls_checks = secrets.get("vlngpt-tls").map(|files| {
        let ca = &files.iter().find(|(n, _)| *n == "ca.crt").expect("ca.crt").1;
        let shard = net.ports[&(shards[0].name.clone(), 50051)];
        let info = |with_ca: bool| {
            let mut cmd = Command::new(env!("CARGO_BIN_EXE_vlngpt"));
            cmd.args(["replay", "info", "--timeout", "5", "--endpoint", &format!("127.0.0.1:{shard}")])
                .env("VLNGPT_AUTH_TOKEN", TOKEN);
            if with_ca {
                cmd.arg("--tls-ca").arg(ca).args(["--tls-domain", "vlngpt"]);
            }
            cmd.output().expect("vlngpt replay info")
        };
        (info(true), info(false))
    });
    let statuses = running.terminate();
    let all_logs: String = std::fs::read_dir(&logs)
        .expect("logs")
        .map(|e| {
            let p = e.expect("entry").path();
            format!("==> {}\n{}\n", p.display(), tail(&p))
        })
        .collect();
    assert!(trained, "the cluster did not train: {last}\n{all_logs}");
    eprintln!("the cluster trained: {last}");
    assert!(health.starts_with("HTTP/1.1 200"), "{health}");
    if let Some((with_ca, plain)) = tls_checks {
        assert!(with_ca.status.success(), "TLS client refused: {}", String::from_utf8_lossy(&with_ca.stderr));
        assert!(!plain.status.success(), "a plain-text client was served by a TLS shard");
    }
    for (name, status) in statuses {
        assert!(status.is_some_and(|s| s.success()), "{name} did not stop cleanly on SIGTERM: {status:?}\n{all_logs}");
    }
}

#[test]
fn every_overlay_renders_with_the_parts_a_cluster_needs() {
    for overlay in ["cpu-small", "gpu", "smoke"] {
        let Some(docs) = render(overlay) else { return };
        let kinds: Vec<&str> = docs.iter().filter_map(|d| d["kind"].as_str()).collect();
        for k in ["Namespace", "ConfigMap", "Service", "StatefulSet", "Deployment", "NetworkPolicy"] {
            assert!(kinds.contains(&k), "{overlay}: no {k}");
        }
        let cfg = config_maps(&docs);
        for pod in &pods(&docs) {
            for c in pod.containers.iter().chain(&pod.init) {
                let env = c.environment(&pod.name, &cfg);
                for a in c.args.iter().map(|a| expand(a, &env)) {
                    assert!(!a.contains("$("), "{overlay}/{}: '{a}' names a variable that is not defined", c.name);
                }
            }
        }
        // one replay endpoint per replica
        let replicas = docs
            .iter()
            .find(|d| d["kind"] == "StatefulSet" && d["metadata"]["name"] == "replay")
            .and_then(|d| d["spec"]["replicas"].as_u64())
            .expect("replay replicas");
        let endpoints = docs
            .iter()
            .find(|d| d["kind"] == "ConfigMap")
            .and_then(|d| d["data"]["VLNGPT_REPLAY_ENDPOINTS"].as_str())
            .expect("endpoints")
            .split(',')
            .count() as u64;
        assert_eq!(endpoints, replicas, "{overlay}: VLNGPT_REPLAY_ENDPOINTS must list every replay replica");
        if overlay == "gpu" {
            let learner = docs
                .iter()
                .find(|d| d["metadata"]["name"] == "learner" && d["kind"] == "StatefulSet")
                .expect("learner");
            let c = &learner["spec"]["template"]["spec"]["containers"][0];
            assert_eq!(c["resources"]["limits"]["nvidia.com/gpu"].as_u64(), Some(1));
            assert!(c["env"].as_array().expect("env").iter().any(|e| e["name"] == "VLNGPT_TLS_CERT"));
        }
    }
}
