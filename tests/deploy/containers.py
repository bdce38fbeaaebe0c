"""Docker for the container test: the daemon, stand-in base images built from Debian packages
(no image registry is reachable here), the CPU build of torch served on loopback for the
image build, and the compose file rewritten so that every container is on the host network.

Cached between runs on one machine: the images in Docker's own store (a stand-in is built
only where no image of that name exists, so a real `python:3.11-slim` is used where there is
one) and the downloaded wheels under CBRLHF_DOCKER_CACHE."""

from __future__ import annotations

import functools
import http.server
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import yaml

from tests.pg import free_port
from tests.raycluster import node_flags

ROOT = Path(__file__).resolve().parents[2]
STANDINS = Path(__file__).parent / "standins"
CACHE = Path(os.environ.get("CBRLHF_DOCKER_CACHE", Path.home() / ".cache" / "cbrlhf-docker"))
BOOKWORM = "cbrlhf-test/bookworm:minbase"
STAND_IN_LABEL = "org.cbrlhf.stand-in"
HEAD_IP = "127.0.0.2"  # the Ray head's address on loopback (ray-head)
# image name -> the Dockerfile of its stand-in
STAND_INS = {"python:3.11-slim": "python.Dockerfile", "postgres:15": "postgres.Dockerfile"}


class Unavailable(RuntimeError):
    """Docker cannot run here (not installed, or not root to start the daemon)."""


def sh(*args: str, timeout: float = 600, check: bool = True,
       **kwargs) -> subprocess.CompletedProcess:
    """Run a command; a failure raises with its output, so the test says what broke."""
    out = subprocess.run(args, capture_output=True, text=True, timeout=timeout, **kwargs)
    if check and out.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:4])} ... failed ({out.returncode}):\n"
                           f"{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return out


def _docker_answers() -> bool:
    return subprocess.run(["docker", "info"], capture_output=True).returncode == 0


@contextmanager
def docker_daemon(log_path: Path):
    """The running Docker daemon, or one started for the test and stopped after it."""
    if shutil.which("docker") is None:
        raise Unavailable("docker is not installed (apt-get install docker.io)")
    if _docker_answers():
        yield
        return
    dockerd = shutil.which("dockerd")
    if dockerd is None or os.geteuid() != 0:
        raise Unavailable("no Docker daemon is running, and starting one needs dockerd and root")
    with open(log_path, "w") as log:
        proc = subprocess.Popen([dockerd], stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not _docker_answers():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"dockerd did not start:\n{log_path.read_text()[-3000:]}")
            time.sleep(0.5)
        yield
    finally:
        proc.terminate()  # dockerd stops its containers and its containerd on SIGTERM
        try:
            proc.wait(90)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def image_labels(name: str) -> dict | None:
    """The labels of a local image, or None where there is no image of that name."""
    out = subprocess.run(["docker", "image", "inspect", "-f", "{{json .Config.Labels}}", name],
                         capture_output=True, text=True)
    if out.returncode != 0:
        return None
    return yaml.safe_load(out.stdout) or {}


def host_ca_bundle() -> Path:
    """This machine's CA bundle: pip inside a container reaches PyPI only with it."""
    for candidate in (os.environ.get("PIP_CERT"), os.environ.get("SSL_CERT_FILE"),
                      "/etc/ssl/certs/ca-certificates.crt"):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    raise RuntimeError("no CA bundle found (set PIP_CERT)")


def ensure_base_images() -> list[str]:
    """Build the stand-ins for the images the Dockerfile and docker-compose.yml name, where
    there is no such image yet or it is one of ours; returns what was built from scratch."""
    built = []
    if image_labels(BOOKWORM) is None:
        if shutil.which("debootstrap") is None:
            raise Unavailable("debootstrap is not installed (apt-get install debootstrap)")
        with tempfile.TemporaryDirectory() as root:
            sh("debootstrap", "--variant=minbase", "bookworm", root, "http://deb.debian.org/debian")
            tar = subprocess.Popen(["tar", "-C", root, "-c", "."], stdout=subprocess.PIPE)
            sh("docker", "import", "-", BOOKWORM, stdin=tar.stdout)
            tar.wait()
        built.append(BOOKWORM)
    for name, dockerfile in STAND_INS.items():
        labels = image_labels(name)
        if labels is not None and STAND_IN_LABEL not in labels:
            continue  # a real image of that name: use it
        with tempfile.TemporaryDirectory() as context:
            for f in STANDINS.iterdir():
                shutil.copy2(f, context)
            shutil.copy(host_ca_bundle(), Path(context) / "ca-bundle.crt")
            sh("docker", "build", "--network", "host", "--label", f"{STAND_IN_LABEL}=1",
               "-t", name, "-f", str(Path(context) / dockerfile), context)
        if labels is None:
            built.append(name)
    return built


def torch_version() -> str:
    """The version the Dockerfile pins: one number for the image and for this download."""
    found = re.search(r"^ARG TORCH_VERSION=(\S+)", (ROOT / "Dockerfile").read_text(), re.M)
    assert found, "the Dockerfile pins torch with ARG TORCH_VERSION"
    return found.group(1)


def torch_wheels() -> Path:
    """A package index (PEP 503) of the CPU build of torch and its dependencies: in a
    container, PyPI's build of the same version is the CUDA one, several GB."""
    wheels = CACHE / f"torch-{torch_version()}-wheels"
    if not list(wheels.glob("torch-*.whl")):
        sh(sys.executable, "-m", "pip", "download", "-q", f"torch=={torch_version()}",
           "--only-binary", ":all:", "--python-version", "3.11", "--platform",
           "manylinux_2_28_x86_64", "-d", str(wheels))
    torch = list(wheels.glob("torch-*.whl"))
    if not any("+cpu" in w.name for w in torch):
        shutil.rmtree(wheels)
        raise RuntimeError(f"pip found {[w.name for w in torch]}, not the CPU build: put "
                           "torch's +cpu wheel in a pip --find-links directory")
    for wheel in wheels.glob("*.whl"):
        project = wheels / "simple" / re.sub(r"[-_.]+", "-", wheel.name.split("-")[0]).lower()
        project.mkdir(parents=True, exist_ok=True)
        (project / "index.html").write_text(f'<a href="../../{wheel.name}">{wheel.name}</a>\n')
    return wheels


INDEX_PORT = 38917


@contextmanager
def serving_directory(directory: Path):
    """`directory` over HTTP on loopback, for the image build on the host network. The port
    is fixed where it is free: the index URL is a build argument, part of the key of Docker's
    layer cache, so a new port each run would rebuild every layer from torch's on."""
    handler = functools.partial(_QuietHandler, directory=str(directory))
    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", INDEX_PORT), handler)
    except OSError:  # taken: a build without the cached layers
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


# ------------------------------------------------------------------ the stack on the host network
def host_network_rewrite(spec: dict) -> dict:
    """docker-compose.yml's resolved services (`docker-compose config`) with every service on
    the host network: each listens on loopback at a port of its own, postgres and api map to
    127.0.0.1, and each Ray node gets an address and ports of its own (ray-head: HEAD_IP).
    Only hosts and ports change; the commands are the file's own.

    Published ports go: Docker refuses them on the host network, and a compose override
    cannot remove them, so the test runs the resolved file rather than an override."""
    ports = {"postgres": free_port(), "api": free_port(), "ray": free_port(),
             "dashboard": free_port(), "ray_client": free_port()}
    swaps = [("--dashboard-host=0.0.0.0", f"--dashboard-host={HEAD_IP}"), ("0.0.0.0", "127.0.0.1"),
             ("@postgres:5432/", f"@postgres:{ports['postgres']}/"),
             ("api:8000", f"api:{ports['api']}"), ("localhost:8000", f"localhost:{ports['api']}"),
             ("--port 8000", f"--port {ports['api']}"),
             ("ray-head:8265", f"ray-head:{ports['dashboard']}"),
             ("ray-head:6379", f"ray-head:{ports['ray']}"),
             ("localhost:6379", f"{HEAD_IP}:{ports['ray']}"), ("--port=6379", f"--port={ports['ray']}")]

    def swap(text: str) -> str:
        for old, new in swaps:
            text = text.replace(old, new)
        return text

    worker_port_bases = iter(range(20000, 30000, 500))
    # Every Ray node an address of its own on loopback, as on machines of their own (the
    # head's is ray-head's).
    node_ips = iter(f"127.0.0.{i}" for i in range(3, 250))

    def ray_start(text: str, head: bool) -> str:
        flags = node_flags(next(worker_port_bases), ip=HEAD_IP if head else next(node_ips))
        if head:
            flags += [f"--dashboard-port={ports['dashboard']}",
                      f"--ray-client-server-port={ports['ray_client']}"]
        return text.replace("ray start ", f"ray start {' '.join(flags)} ", 1)

    out = {k: v for k, v in spec.items() if k != "services"}
    out["services"] = {}
    for name, service in spec["services"].items():
        service = dict(service)
        service.pop("ports", None)
        service.pop("networks", None)
        service["network_mode"] = "host"
        service["extra_hosts"] = ["postgres:127.0.0.1", "api:127.0.0.1", f"ray-head:{HEAD_IP}"]
        if "build" in service:
            service["build"] = {**service["build"], "network": "host"}
        command = service.get("command")
        if command:
            command = [swap(part) for part in command]
            head = "--head" in " ".join(command)
            if command[0] == "ray":  # an argv: ray start ...
                command = ray_start(" ".join(command), head).split()
            elif command[:2] == ["sh", "-c"] and "ray start " in command[2]:
                command[2] = ray_start(command[2], head)
            service["command"] = command
        if "healthcheck" in service:
            service["healthcheck"] = {**service["healthcheck"],
                                      "test": [swap(p) for p in service["healthcheck"]["test"]]}
        service["environment"] = {k: swap(str(v)) for k, v in
                                  (service.get("environment") or {}).items()}
        if name == "postgres":
            service["environment"]["PGPORT"] = str(ports["postgres"])  # server and pg_isready
            service["command"] = ["postgres", "-c", "listen_addresses=127.0.0.1"]
        out["services"][name] = service
    return out


class Stack:
    """docker-compose on the rewritten file, under a project name of the test's own."""

    def __init__(self, workdir: Path, env_file: Path, profile: str = "cpu",
                 project: str = "cbrlhf-test"):
        self.env_file, self.profile, self.project = env_file, profile, project
        resolved = self._compose(["-f", str(ROOT / "docker-compose.yml"), "config"]).stdout
        spec = host_network_rewrite(yaml.safe_load(resolved))
        self.file = workdir / "docker-compose.host-network.yml"
        self.file.write_text(yaml.safe_dump(spec, sort_keys=False))

    def _compose(self, args: list[str], timeout: float = 900,
                 check: bool = True) -> subprocess.CompletedProcess:
        return sh("docker-compose", "--env-file", str(self.env_file), "--project-directory",
                  str(ROOT), "-p", self.project, "--profile", self.profile, *args,
                  timeout=timeout, check=check, cwd=ROOT)

    def __call__(self, *args: str, timeout: float = 900,
                 check: bool = True) -> subprocess.CompletedProcess:
        return self._compose(["-f", str(self.file), *args], timeout=timeout, check=check)

    def _containers(self, service: str | None = None) -> list[str]:
        """Container ids by compose's labels: docker itself answers in milliseconds where
        docker-compose takes a second or two, which counts when polling a loaded machine."""
        labels = [f"com.docker.compose.project={self.project}", "com.docker.compose.oneoff=False"]
        if service:
            labels.append(f"com.docker.compose.service={service}")
        filters = [arg for label in labels for arg in ("--filter", f"label={label}")]
        return sh("docker", "ps", "-aq", *filters, timeout=60).stdout.split()

    def container(self, service: str) -> str:
        ids = self._containers(service)
        if not ids:
            raise RuntimeError(f"no container for {service} yet")
        return ids[0]

    def state(self, service: str) -> dict:
        out = sh("docker", "inspect", "-f", "{{json .State}} {{.RestartCount}}",
                 self.container(service)).stdout
        state, restarts = out.rsplit(" ", 1)
        return {**yaml.safe_load(state), "RestartCount": int(restarts)}

    def psql(self, query: str) -> str:
        return sh("docker", "exec", self.container("postgres"), "psql", "-U", "cbrlhf",
                  "-d", "cbrlhf", "-tA", "-c", query, timeout=60).stdout.strip()

    def signs_of_progress(self) -> tuple:
        """What changes while the stack gets on with the run: each container's state, health
        and restarts, the rows the run has stored, and how much the trainer has said.
        (Not the services' logs: the oracle's polling alone would keep those growing.)"""
        ids = self._containers()
        states = sh("docker", "inspect", "-f", "{{.Name}} {{.State.Status}} {{.RestartCount}}"
                    " {{if .State.Health}}{{.State.Health.Status}}{{end}}", *ids,
                    timeout=60).stdout.splitlines() if ids else []
        try:
            rows = self.psql("select (select count(*) from query), (select count(*) from label),"
                             " (select count(distinct iteration) from metric)")
        except RuntimeError:  # postgres not up, or the schema not made yet
            rows = None
        try:
            out = sh("docker", "logs", self.container("trainer"), timeout=60)
            said = len(out.stdout) + len(out.stderr)
        except RuntimeError:
            said = None
        return tuple(sorted(states)), rows, said

    def logs(self, *services: str, tail: int = 200) -> str:
        out = self("logs", "--no-color", "--tail", str(tail), *services, timeout=120,
                   check=False)
        return out.stdout + out.stderr

    def what_went_wrong(self, lines: int = 8) -> str:
        """The last lines of each service's log that say what failed, and the trainer's last
        words: a failed wait reports the cause, not only that it ran out of time."""
        report = []
        for service in ("trainer", "ray-head", "ray-worker", "api", "oracle", "postgres"):
            log = [line for line in self.logs(service, tail=2000).splitlines()
                   if not RAY_STOP_LINE.search(line)]
            relevant = [line for line in log if RELEVANT_LOG_LINE.search(line)]
            if service == "trainer":
                relevant += log[-lines:]
            relevant = _without_repeats(relevant)[-lines:]
            if relevant:
                report.append(f"--- {service}\n" + "\n".join(relevant))
        return "\n".join(report) or "(the services logged nothing that looks like a failure)"


RELEVANT_LOG_LINE = re.compile(r"error|exception|traceback|fail|timed out|refused|overloaded"
                               r"|fatal|killed|unhealthy|giving up|trying again|resum", re.I)
RAY_STOP_LINE = re.compile(r"VINFO scripts\.py.*Killed")  # `ray stop` naming what it stopped


def _without_repeats(lines: list[str]) -> list[str]:
    """Each line once, where it last came (a restart loop says the same thing each time)."""
    last = {line: i for i, line in enumerate(lines)}
    return [line for i, line in enumerate(lines) if last[line] == i]


@contextmanager
def cpu_hog(seconds: float, processes: int = 2):
    """`processes` busy loops beside the stack, as other work on a small machine would be.
    Each ends by itself after `seconds` whatever becomes of the test, or with the block."""
    spin = f"import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"
    hogs = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(processes)]
    try:
        yield hogs
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
