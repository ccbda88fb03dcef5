"""Configuration for every process: pydantic-settings with the prefix ``HANDOVER_``.

Nested fields use ``__``: ``HANDOVER_BUS__CONNECT='["tcp/zenohd:7447"]'`` sets
``settings.bus.connect``. The same fields come from the environment (compose), a ``.env`` file
in the working directory, or command-line flags (``--bus.connect``, see ``--help`` of any
service). Later issues add each service's own section here, so one model lists every knob.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.messages import CELL_PATTERN


class BusSettings(BaseModel):
    """The Zenoh session. Peer mode with explicit endpoints; multicast scouting off by default
    (Docker networks carry no multicast and tests must not find each other)."""

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/127.0.0.1:7450")
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to, e.g. tcp/zenohd:7447")
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    connect_timeout_s: float = Field(default=1.0, gt=0)


class PanelSettings(BaseModel):
    host: str = Field(default="127.0.0.1", description="bind address; 0.0.0.0 only inside a container")
    port: int = Field(default=8080, ge=1, le=65535)
    token: str | None = Field(default=None, description="bearer token for mutating endpoints; generated when unset")


class ReplaySettings(BaseModel):
    """camera_replay: which recording, how fast. The service watches ``file`` and plays each
    new version of it (a refused or finished recording is retried when the file changes)."""

    file: Path | None = Field(default=None, description="MCAP recording to replay")
    speed: float = Field(default=1.0, gt=0, description="multiple of the recorded rate")
    loop: bool = False
    start_delay_s: float = Field(
        default=0.0, ge=0, le=60, description="wait before the first frame of a recording, so subscribers can join"
    )
    poll_s: float = Field(default=0.5, gt=0, le=10, description="how often to look for a new version of file")


class LauncherSettings(BaseModel):
    """``handover up``: where the local processes listen and how crashed ones come back."""

    base_port: int = Field(default=7450, ge=1024, le=65000, description="service i listens on base_port + i")
    backoff_initial_s: float = Field(default=0.5, gt=0)
    backoff_max_s: float = Field(default=10.0, gt=0)
    healthy_after_s: float = Field(default=30.0, gt=0, description="uptime that resets the back-off")
    stop_timeout_s: float = Field(default=3.0, gt=0)


class ClassifierSettings(BaseModel):
    """classifier: which model, which hands count, how the hand position is smoothed."""

    model: Path | None = Field(default=None, description="the .onnx (its card beside it); default: models/grasp_pointnet2.onnx")
    min_confidence: int = Field(default=1, ge=0, le=3, description="lowest body-tracker confidence of the HAND joint to classify")
    smoothing: float = Field(default=0.5, gt=0, le=1, description="weight of the newest hand position in the low-pass filter")
    reset_distance_m: float = Field(default=0.10, gt=0, description="a jump larger than this restarts the filter")
    max_body_skew_s: float = Field(default=0.05, gt=0, description="largest depth-to-body stamp difference that still pairs them")
    seed: int = Field(default=0, description="seed of the crop's point resampling")


class PlannerSettings(BaseModel):
    """planner: candidate geometry, collision margins, search and time budgets (see
    services/planner for why each default is what it is)."""

    standoff_m: float = Field(default=0.10, gt=0, le=0.4, description="standoff distance back along the approach axis")
    padding_m: float = Field(default=0.005, ge=0, le=0.1, description="added to every obstacle but the block")
    motion_resolution_m: float = Field(
        default=0.01, gt=0, le=0.05, description="most any robot point may move between two collision checks"
    )
    sight_margin_m: float = Field(
        default=0.06, ge=0, le=0.3, description="the camera-to-block sight line stops this short of the block centre"
    )
    sight_radius_m: float = Field(default=0.01, gt=0, le=0.1, description="radius of the camera-to-block sight line")
    approach_step_m: float = Field(default=0.01, gt=0, le=0.05, description="Cartesian IK step of the approach")
    approach_cone_deg: float = Field(default=10.0, gt=0, le=45, description="half angle of the approach cone")
    ik_seeds: int = Field(default=6, ge=1, le=64, description="IK seeds per pose, the current configuration first")
    max_budget_s: float = Field(default=2.0, gt=0, le=30, description="cap on a request's time_budget_s")
    simplify_s: float = Field(default=0.05, ge=0, le=1, description="path simplification time per plan")
    sample_dt_s: float = Field(default=0.01, gt=0, le=0.1, description="trajectory sample period")
    queue_depth: int = Field(default=4, ge=1, le=64, description="requests waiting for the planning thread")
    seed: int = Field(default=0, description="random seed of IK restarts and of the sampling planner")


class Settings(BaseSettings):
    """Every setting of every handover process."""

    model_config = SettingsConfigDict(
        env_prefix="HANDOVER_", env_nested_delimiter="__", env_file=".env", extra="forbid", nested_model_default_partial_update=True
    )

    cell: str = Field(default="cell0", pattern=CELL_PATTERN, description="the workcell this process serves")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    heartbeat_s: float = Field(default=1.0, gt=0, description="ServiceStatus period")
    cache_dir: Path | None = Field(default=None, description="generated feeds; default $XDG_CACHE_HOME/handover")
    bus: BusSettings = Field(default_factory=BusSettings)
    panel: PanelSettings = Field(default_factory=PanelSettings)
    replay: ReplaySettings = Field(default_factory=ReplaySettings)
    launcher: LauncherSettings = Field(default_factory=LauncherSettings)
    classifier: ClassifierSettings = Field(default_factory=ClassifierSettings)
    planner: PlannerSettings = Field(default_factory=PlannerSettings)


def load_settings(argv: list[str] | None = None, prog: str = "handover") -> Settings:
    """Settings from the environment and ``.env``; with ``argv``, command-line flags on top."""
    if argv is None:
        return Settings()
    return Settings(_cli_parse_args=argv, _cli_prog_name=prog, _cli_implicit_flags=True)


def setting_paths(model: type[BaseModel] = Settings, prefix: str = "") -> set[str]:
    """Every leaf setting as its environment variable name (``HANDOVER_BUS__CONNECT``...)."""
    names: set[str] = set()
    for name, field in model.model_fields.items():
        ann = field.annotation
        key = f"{prefix}{name.upper()}"
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            names |= setting_paths(ann, key + "__")
        names.add(key)
    return {f"HANDOVER_{n}" for n in names} if not prefix else names
