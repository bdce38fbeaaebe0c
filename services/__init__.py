"""cbrlhf: the services around the algorithm library cbrlhf_core -- the CLI, the labeling
service, the Ray rollout workers and trainer actor, sweeps and reports. Installed under the
import name `cbrlhf` from the services/ folder (pyproject.toml's package-dir)."""
