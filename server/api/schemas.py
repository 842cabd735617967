"""Request and response models of the REST API (pydantic), so OpenAPI documents every route."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Vec3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _finite(values) -> None:
    flat = values if isinstance(values, list | tuple) else [values]
    if not all(isinstance(v, int | float) and math.isfinite(v) for v in flat):
        raise ValueError("must be finite numbers")


class Problem(BaseModel):
    """RFC 9457 problem details."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str = ""
    instance: str = ""
    errors: list[dict] | None = None


class Me(BaseModel):
    token_id: str
    role: str
    label: str
    permissions: list[str]


class Health(BaseModel):
    ok: bool
    uptime_s: float
    camera_frame_age_s: float | None
    arm_state_age_s: float | None
    control_tick_age_s: float | None


class AppleModelIn(_Strict):
    """The planner's sphere model of the apple (base frame, m): the paper's preprocessing."""

    center_base_m: Vec3
    radius_m: float = Field(gt=0.0, le=0.1)
    inspect_point_base_m: Vec3

    @field_validator("center_base_m", "inspect_point_base_m")
    @classmethod
    def _finite_vec(cls, value: Vec3) -> Vec3:
        _finite(list(value))
        return value


class TargetIn(_Strict):
    """Which apple: a candidate id, an image point (px), or a 3-D model; none: automatic."""

    candidate_id: int | None = Field(default=None, ge=0)
    point_px: tuple[float, float] | None = None
    apple_model: AppleModelIn | None = None

    @model_validator(mode="after")
    def _one_of(self) -> TargetIn:
        given = [v for v in (self.candidate_id, self.point_px, self.apple_model) if v is not None]
        if len(given) > 1:
            raise ValueError("give at most one of candidate_id, point_px, apple_model")
        if self.point_px is not None:
            _finite(list(self.point_px))
        return self


class JobRequest(_Strict):
    """A servo job."""

    target: TargetIn | None = None
    inspection_distance_m: float = Field(default=0.2, gt=0.05, le=1.0)
    apple_diameter_m: float | None = Field(default=None, gt=0.0, le=0.2)
    view_distance_m: float = Field(default=0.5, gt=0.1, le=1.0)
    require_confirmation: bool = False
    timeout_s: float = Field(default=60.0, gt=0.0, le=600.0)


class Job(BaseModel):
    id: str
    state: Literal["queued", "running", "succeeded", "failed", "canceled"]
    phase: str
    reason: str
    created: float
    updated: float
    started: float | None = None
    ended: float | None = None
    run_id: str | None = None
    owner: str | None = None
    spec: dict


class JobList(BaseModel):
    jobs: list[Job]


class TargetRequest(_Strict):
    """Select an apple: a candidate id or an image point (px)."""

    candidate_id: int | None = Field(default=None, ge=0)
    u_px: float | None = None
    v_px: float | None = None

    @model_validator(mode="after")
    def _one(self) -> TargetRequest:
        point = self.u_px is not None or self.v_px is not None
        if (self.candidate_id is None) == (not point):
            raise ValueError("give either candidate_id or both u_px and v_px")
        if point:
            if self.u_px is None or self.v_px is None:
                raise ValueError("give both u_px and v_px")
            _finite([self.u_px, self.v_px])
        return self


class Accepted(BaseModel):
    ok: bool = True
    detail: str


class CandidateOut(BaseModel):
    id: int
    x: float
    y: float
    r: float
    score: float


class CandidateList(BaseModel):
    image_seq: int | None
    candidates: list[CandidateOut]


class DecisionMap(BaseModel):
    """The decision matrix D of the latest processed frame, for display (empty before the
    first frame)."""

    image_seq: int | None
    tracker_state: str
    cell_px: int = Field(description="side of one cell in image pixels")
    rows: int
    cols: int
    values: list[list[float]] = Field(
        description="D / T per cell, row-major from the image's top-left; >= 1 where the "
        "decision matrix would select an apple"
    )


class LeaseHolder(BaseModel):
    token_id: str
    role: str
    label: str
    held_for_s: float
    heartbeat_age_s: float


class LeaseState(BaseModel):
    holder: LeaseHolder | None
    deadman_s: float


class LeaseRequest(_Strict):
    take_over: bool = False


class RobotStatus(BaseModel):
    connected: bool
    joints_rad: list[float] | None
    tool_pose: list[list[float]] | None
    state_age_s: float | None


class Status(BaseModel):
    seq: int
    t_s: float
    robot: RobotStatus
    camera: dict
    engine_state: str
    engine_reason: str
    tracker_state: str
    tracker_reason: str
    features: list[float] | None
    desired_features: list[float] | None
    features_px: list[float] | None
    desired_features_px: list[float] | None
    error: list[float] | None
    error_norm: float | None
    v_cam: list[float]
    v_base: list[float]
    candidates: list[CandidateOut]
    roi_px: list[float] | None
    active_job: str | None
    lease: LeaseState


class Run(BaseModel):
    id: str
    job_id: str
    started: float
    ended: float | None
    state: str
    summary: dict


class RunList(BaseModel):
    runs: list[Run]


class Series(BaseModel):
    format: str
    series: dict
    replay: list[dict]


class LogLine(BaseModel):
    id: int
    wall: float
    t_s: float
    level: str
    message: str
    state: str
    job_id: str | None


class LogPage(BaseModel):
    logs: list[LogLine]
    next_before_id: int | None


class TokenCreate(_Strict):
    role: Literal["observer", "operator", "planner", "admin"]
    label: str = Field(default="", max_length=80)


class TokenOut(BaseModel):
    token_id: str
    role: str
    label: str
    created: float
    revoked: float | None
    token: str | None = None
    """Only in the response that created it."""


class TokenList(BaseModel):
    tokens: list[TokenOut]


class AuditLine(BaseModel):
    id: int
    wall: float
    actor: str
    role: str
    action: str
    detail: str


class AuditPage(BaseModel):
    audit: list[AuditLine]
