"""A Ray cluster of the test's own on loopback: `ray start --block` processes, stopped by
signalling them, never by `ray stop` (which would stop every Ray cluster on the machine)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.pg import free_port

BIN = Path(sys.executable).parent


def node_flags(worker_port_base: int | None = None, ip: str = "127.0.0.1") -> list[str]:
    """`ray start` flags for one more node on this machine's loopback. Every node gets ports
    of its own: two nodes (or two clusters) left to Ray's defaults can collide on an agent
    port, and actors then never start there."""
    ports = [f"--{name}={free_port()}" for name in (
        "node-manager-port", "object-manager-port", "dashboard-agent-listen-port",
        "dashboard-agent-grpc-port", "runtime-env-agent-port", "metrics-export-port")]
    base = worker_port_base or random.randrange(10000, 30000, 500)  # below ephemeral ports
    return [f"--node-ip-address={ip}", *ports,
            f"--min-worker-port={base}", f"--max-worker-port={base + 499}"]


class LoopbackCluster:
    def __init__(self, head_cpus: int = 1, dashboard: bool = False):
        self.env = {**os.environ, "RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0",
                    "PATH": f"{BIN}:{os.environ['PATH']}"}
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.dashboard_port = free_port() if dashboard else None
        self.procs: list[subprocess.Popen] = []
        args = ["--head", f"--port={self.port}", f"--num-cpus={head_cpus}",
                f"--include-dashboard={'true' if dashboard else 'false'}", "--disable-usage-stats"]
        if dashboard:
            args += ["--dashboard-host=127.0.0.1", f"--dashboard-port={self.dashboard_port}"]
        self._start(args)

    def _start(self, args: list[str]) -> None:
        proc = subprocess.Popen([str(BIN / "ray"), "start", "--block", *node_flags(),
                                 *args], env=self.env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
        self.procs.append(proc)

    def add_node(self, cpus: int) -> None:
        self._start([f"--address={self.address}", f"--num-cpus={cpus}"])

    def wait_for_nodes(self, n: int, timeout_s: float = 120) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            out = subprocess.run([str(BIN / "ray"), "status", f"--address={self.address}"],
                                 capture_output=True, text=True, env=self.env)
            if out.returncode == 0 and out.stdout.count("node_") >= n:
                return
            time.sleep(1)
        raise RuntimeError(f"the loopback cluster did not reach {n} nodes")

    def wait_until_ready(self, timeout_s: float = 90) -> None:
        """Every node runs a task with a runtime_env (the agents of a node that just joined
        may not take actors yet). Call after ray.init(address=self.address)."""
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        @ray.remote(num_cpus=0)
        def ping() -> str:
            return ray.get_runtime_context().get_node_id()

        deadline = time.monotonic() + timeout_s
        for node in [n["NodeID"] for n in ray.nodes() if n["Alive"]]:
            while True:
                try:
                    strategy = NodeAffinitySchedulingStrategy(node, soft=False)
                    ray.get(ping.options(scheduling_strategy=strategy,
                                         runtime_env={"env_vars": {"CBRLHF_PING": "1"}}).remote(),
                            timeout=30)
                    break
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(1)

    def stop(self) -> None:
        for proc in reversed(self.procs):
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                continue
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        marker = Path("/tmp/ray/ray_current_cluster")  # what `ray stop` would remove
        if marker.is_file() and marker.read_text().strip().endswith(f":{self.port}"):
            marker.unlink()
