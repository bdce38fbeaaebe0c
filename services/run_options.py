"""The options of one run, declared once: what it learns, and how it uses the cluster.

`ExperimentOptions` (preset, budget, seed, overrides) is what `cbrlhf train` and `cbrlhf run`
take as flags, what a sweep file holds at its top level, and what the launch API accepts.
`PipelineOptions` (workers, CPUs, clips, label timeout) is what `cbrlhf run` takes besides,
a sweep file's `pipeline:` mapping, and the rest of the launch body; the Ray trainer actor
runs with it. `cbrlhf.cli_options` turns both models' fields into typer options,
`schemas.Launch` is both, and the launcher turns them back into flags with `to_args()`.
Adding an option is one field here (and its use).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator

from cbrlhf.rollout.render import RenderSettings
from cbrlhf_core.config import PRESETS, ExperimentConfig, build_config, run_name

Override = Annotated[str, Field(max_length=200, pattern=r"^[A-Za-z0-9_.]+=[^\s;&|`$]*$")]


def one_of(kind: str, choices):
    """A field validator: the value must be one of `choices` ("unknown preset 'x'; choose
    one of ...")."""

    def check(v: str) -> str:
        if v not in choices:
            raise ValueError(f"unknown {kind} {v!r}; choose one of {', '.join(choices)}")
        return v

    return check


class ExperimentOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    # demo for every command: a default must finish on a laptop (paper's is 1M env steps)
    preset: str = Field(
        "demo", description="Starting configuration: paper (appendix A.10, 1M steps), medium "
                            "(~15 min a run on one core), demo (minutes), test (seconds).")
    steps: int | None = Field(None, ge=1, le=10**9, description="Total environment steps.")
    steps_per_iter: int | None = Field(None, ge=1, le=10**9,
                                       description="Environment steps per outer iteration.")
    pairs_per_iter: int | None = Field(None, ge=1, le=100_000,
                                        description="Pairs labelled per outer iteration.")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="Random seed.")
    overrides: list[Override] = Field(
        default_factory=list, max_length=100,
        description="Any setting as key=value, e.g. sac.lr=3e-4 (the flag --set, repeatable).")

    _known_preset = field_validator("preset")(one_of("preset", PRESETS))

    def config(self, env: str, algo: str, seed: int | None = None,
               device: str = "auto") -> ExperimentConfig:
        """The validated configuration (raises ConfigError or ValueError with a message)."""
        return build_config(self.preset, env, algo, self.seed if seed is None else seed,
                            steps=self.steps, steps_per_iter=self.steps_per_iter,
                            pairs_per_iter=self.pairs_per_iter, overrides=self.overrides,
                            device=device)

    def to_args(self) -> list[str]:
        """The same options as `cbrlhf train` / `cbrlhf run` flags (defaults left out)."""
        return _to_args(self, ExperimentOptions)



@dataclass(frozen=True)
class GivenFlags:
    """The experiment flags as the command line gave them, for a resume: it builds on the
    checkpoint's settings, with only the flags given explicitly on top (a preset given sets
    every setting)."""

    options: ExperimentOptions
    env: str
    algorithm: str
    device: str
    names: frozenset[str]
    """The flags given explicitly (field names: env, algorithm, device, seed, steps, ...)."""

    @property
    def run_name(self) -> str:
        return run_name(self.env, self.algorithm, self.options.seed)

    def on(self, saved: ExperimentConfig) -> ExperimentConfig:
        """`saved` with the given flags applied (raises ConfigError or ValueError)."""
        o, given = self.options, self.names
        if "preset" in given:
            return o.config(self.env, self.algorithm, device=self.device)

        def pick(flag, value):
            return value if flag in given else None

        return build_config(saved, pick("env", self.env), pick("algorithm", self.algorithm),
                            pick("seed", o.seed), steps=pick("steps", o.steps),
                            steps_per_iter=pick("steps_per_iter", o.steps_per_iter),
                            pairs_per_iter=pick("pairs_per_iter", o.pairs_per_iter),
                            overrides=o.overrides, device=pick("device", self.device))


def flag_name(name: str) -> str:
    return f"--{name.replace('_', '-')}"


def _to_args(options: BaseModel, model: type[BaseModel]) -> list[str]:
    """`model`'s fields of `options` as command-line flags, defaults left out."""
    args: list[str] = []
    for name, field in model.model_fields.items():  # not a subclass's fields
        value = getattr(options, name)
        if name == "overrides":
            for item in value:
                args += ["--set", item]
        elif isinstance(value, bool):
            if value != field.default:
                args.append(flag_name(name) if value else "--no-" + flag_name(name)[2:])
        elif value is not None and value != field.default:
            args += [flag_name(name), str(value)]
    return args


GL_BACKENDS = ("auto", "egl", "osmesa")


class PipelineOptions(BaseModel):
    """How one experiment runs on the cluster (what it learns is in ExperimentOptions)."""

    model_config = ConfigDict(extra="forbid")

    workers: int = Field(2, ge=1, le=1024, description="Rollout workers.")
    cpus_per_worker: float = Field(0.5, gt=0, le=1024, description="Ray CPUs per rollout worker.")
    trainer_cpus: float = Field(1.0, gt=0, le=1024, description="Ray CPUs of the trainer actor.")
    clips: bool = Field(True, description="Render clips of the queried pairs (people need "
                                          "them; the synthetic oracle reads the ground truth).")
    clip_size: int = Field(256, description="Clip width and height in pixels.")
    gl: str = Field("auto", description="Off-screen GL for the clips: auto, egl or osmesa.")
    label_timeout_s: float = Field(600.0, gt=0, le=7 * 86400, description=(
        "Seconds an iteration waits for its labels, then goes on with what it has (sync "
        "feedback; async never waits)."),
        json_schema_extra={"aliases": ["--label-timeout"]})
    labels_per_query: int | None = Field(None, ge=1, le=100, description=(
        "Answers wanted per pair (default: the experiment's, 1)."))
    tensorboard: bool = Field(True, description="Write TensorBoard logs in the run directory.")

    _known_gl = field_validator("gl")(one_of("GL backend", GL_BACKENDS))

    @field_validator("clip_size")
    @classmethod
    def _renderable(cls, v: int) -> int:
        RenderSettings(width=v, height=v)  # the encoder's rule on sizes, written there once
        return v

    def render(self) -> RenderSettings | None:
        """The clips' RenderSettings, or None without clips."""
        return RenderSettings(width=self.clip_size, height=self.clip_size) if self.clips else None

    def to_args(self) -> list[str]:
        return _to_args(self, PipelineOptions)
