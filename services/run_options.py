"""The options of one experiment, declared once.

`ExperimentOptions` is what `cbrlhf train` and `cbrlhf run` take as flags
(`services.cli_options.experiment_flags` adds them to a command), what a sweep file holds at
its top level (services.sweep), and what the launch API accepts (`schemas.Launch` extends it);
the launcher turns it back into flags with `to_args()`.
Adding an option is one field here (and its use).
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator

from cbrlhf_core.config import PRESETS, ExperimentConfig, build_config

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
        args: list[str] = []
        for name, field in ExperimentOptions.model_fields.items():  # not a subclass's fields
            value = getattr(self, name)
            if name == "overrides":
                for item in value:
                    args += ["--set", item]
            elif value is not None and value != field.default:
                args += [f"--{name.replace('_', '-')}", str(value)]
        return args
