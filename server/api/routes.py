"""REST routes, version 1 (prefix ``/api/v1``): one router per resource."""

from __future__ import annotations

import json
import time

import numpy as np
from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request, Response, status
from fastapi.responses import FileResponse

from server.api import schemas
from server.api.auth import Principal, current_principal, require, require_lease
from server.engine.detector import Candidate
from server.runtime.host import ConflictError, EngineHost
from server.runtime.lease import LeaseConflictError
from server.runtime.snapshot import ACTIVE_STATES, Snapshot

health = APIRouter(tags=["health"])
status_router = APIRouter(tags=["status"])
targets = APIRouter(tags=["targets"])
jobs = APIRouter(tags=["jobs"])
control = APIRouter(tags=["control"])
runs = APIRouter(tags=["runs"])
logs = APIRouter(tags=["logs"])
lease = APIRouter(tags=["lease"])
admin = APIRouter(tags=["admin"])


def _host(request: Request) -> EngineHost:
    return request.app.state.host


def _list(array) -> list | None:
    return None if array is None else [float(v) for v in array]


def _lease_state(host: EngineHost) -> schemas.LeaseState:
    holder = host.lease.holder()
    now = time.monotonic()
    return schemas.LeaseState(
        holder=None
        if holder is None
        else schemas.LeaseHolder(
            token_id=holder.token_id,
            role=holder.role,
            label=holder.label,
            held_for_s=now - holder.acquired_s,
            heartbeat_age_s=now - holder.heartbeat_s,
        ),
        deadman_s=host.lease.deadman_s,
    )


def status_of(host: EngineHost, snapshot: Snapshot) -> schemas.Status:
    """The status document of a snapshot (also sent on the stream)."""
    now = host.clock.now()
    finite_pose = snapshot.arm_connected and all(v == v for row in snapshot.T_base_cam for v in row)
    return schemas.Status(
        seq=snapshot.seq,
        t_s=snapshot.t_s,
        robot=schemas.RobotStatus(
            connected=snapshot.arm_connected,
            joints_rad=_list(snapshot.joints_rad) if snapshot.arm_connected else None,
            tool_pose=[list(map(float, row)) for row in snapshot.T_base_cam]
            if finite_pose
            else None,
            state_age_s=None if snapshot.arm_stamp_s is None else now - snapshot.arm_stamp_s,
        ),
        camera={
            "image_seq": snapshot.image_seq,
            "image_stamp_s": snapshot.image_stamp_s,
            "frame_age_s": host.frame_age_s(),
            "width_px": host.world.intrinsics.width_px,
            "height_px": host.world.intrinsics.height_px,
        },
        engine_state=snapshot.state.value,
        engine_reason=snapshot.reason,
        tracker_state=snapshot.tracker_state,
        tracker_reason=snapshot.tracker_reason,
        features=_list(snapshot.features),
        desired_features=_list(snapshot.desired_features),
        features_px=_list(snapshot.features_px),
        desired_features_px=_list(snapshot.desired_features_px),
        error=_list(snapshot.error),
        error_norm=snapshot.error_norm,
        v_cam=_list(snapshot.v_cam),
        v_base=_list(snapshot.v_base),
        candidates=[
            schemas.CandidateOut(id=c.candidate_id, x=c.x_px, y=c.y_px, r=c.r_px, score=c.score)
            for c in snapshot.candidates
        ],
        roi_px=None if snapshot.roi_px is None else [float(v) for v in snapshot.roi_px],
        active_job=snapshot.job_id if snapshot.state in ACTIVE_STATES else None,
        lease=_lease_state(host),
    )


def _snapshot(host: EngineHost) -> Snapshot:
    snapshot = host.snapshot()
    if snapshot is None:
        raise HTTPException(status.HTTP_409_CONFLICT, "the engine has not ticked yet")
    return snapshot


@health.get("/health", response_model=schemas.Health)
def get_health(request: Request) -> schemas.Health:
    """Liveness (no auth): ages of the last camera frame, arm state and control tick."""
    host = _host(request)
    snapshot = host.snapshot()
    now = host.clock.now()
    tick_age = None if snapshot is None else now - snapshot.t_s
    arm_age = None
    if snapshot is not None and snapshot.arm_stamp_s is not None:
        arm_age = now - snapshot.arm_stamp_s
    frame_age = host.frame_age_s()
    ok = tick_age is not None and tick_age < 0.5 and frame_age is not None and frame_age < 1.0
    return schemas.Health(
        ok=ok,
        uptime_s=time.time() - host.started_wall,
        camera_frame_age_s=frame_age,
        arm_state_age_s=arm_age,
        control_tick_age_s=tick_age,
    )


@status_router.get("/me", response_model=schemas.Me)
def get_me(principal: Principal = Depends(current_principal)) -> schemas.Me:
    """Who the token belongs to and what it may do (the dashboard's sign-in)."""
    from server.api.auth import PERMISSIONS

    return schemas.Me(
        token_id=principal.token_id,
        role=principal.role,
        label=principal.label,
        permissions=sorted(PERMISSIONS[principal.role]),
    )


@status_router.get("/status", response_model=schemas.Status)
def get_status(request: Request, _: Principal = Depends(require("read"))) -> schemas.Status:
    """Robot, camera, engine and tracker state, features, error, active job, lease."""
    host = _host(request)
    return status_of(host, _snapshot(host))


@targets.get("/candidates", response_model=schemas.CandidateList)
def get_candidates(
    request: Request, _: Principal = Depends(require("read"))
) -> schemas.CandidateList:
    """The apple candidates of the latest processed frame (image pixels)."""
    snapshot = _snapshot(_host(request))
    return schemas.CandidateList(
        image_seq=snapshot.image_seq,
        candidates=[
            schemas.CandidateOut(id=c.candidate_id, x=c.x_px, y=c.y_px, r=c.r_px, score=c.score)
            for c in snapshot.candidates
        ],
    )


@targets.get("/decision", response_model=schemas.DecisionMap)
def get_decision(request: Request, _: Principal = Depends(require("read"))) -> schemas.DecisionMap:
    """The decision matrix of the latest processed frame (D / T per cell), so an operator
    sees where evidence for an apple is building up and why one is (not yet) selected."""
    snapshot = _snapshot(_host(request))
    shown = snapshot.decision_map
    values = [] if shown is None else np.round(shown.astype(np.float64), 3).tolist()
    return schemas.DecisionMap(
        image_seq=snapshot.image_seq,
        tracker_state=snapshot.tracker_state,
        cell_px=snapshot.decision_cell_px,
        rows=len(values),
        cols=len(values[0]) if values else 0,
        values=values,
    )


@targets.post("/target", response_model=schemas.Accepted, status_code=202)
def post_target(
    body: schemas.TargetRequest,
    request: Request,
    principal: Principal = Depends(require_lease("select")),
) -> schemas.Accepted:
    """Select the apple: a candidate id of the latest /candidates, or the image point (u, v) px
    the operator tapped (the candidate whose disc holds it, else a search for an apple there).
    The reply names the circle selected, so a client whose candidate list is older than the
    server's sees which apple it got."""
    host = _host(request)
    try:
        if body.candidate_id is not None:
            chosen = host.select_candidate(body.candidate_id)
            detail = f"candidate {body.candidate_id} selected: {_circle(chosen)}"
        else:
            chosen = host.pick(body.u_px, body.v_px)
            point = f"({body.u_px:.0f}, {body.v_px:.0f}) px"
            detail = (
                f"searching for the apple at {point}"
                if chosen is None
                else f"the candidate under {point} selected: {_circle(chosen)}"
            )
    except (KeyError, ValueError) as error:
        raise HTTPException(422, str(error).strip("'\"")) from error
    host.store.audit(principal.label, principal.role, "select", detail)
    return schemas.Accepted(detail=detail)


def _circle(candidate: Candidate) -> str:
    """A candidate's circle in words (px)."""
    return f"centre ({candidate.x_px:.0f}, {candidate.y_px:.0f}) px, radius {candidate.r_px:.0f} px"


@targets.post("/target/confirm", response_model=schemas.Accepted, status_code=202)
def post_confirm(
    request: Request, principal: Principal = Depends(require_lease("select"))
) -> schemas.Accepted:
    """Confirm the automatic selection."""
    host = _host(request)
    try:
        host.confirm()
    except ConflictError as error:
        raise HTTPException(409, str(error)) from error
    host.store.audit(principal.label, principal.role, "confirm", "")
    return schemas.Accepted(detail="selection confirmed")


@jobs.post("/jobs", response_model=schemas.Job, status_code=201)
def post_job(
    body: schemas.JobRequest,
    request: Request,
    response: Response,
    principal: Principal = Depends(require_lease("jobs")),
    idempotency_key: str | None = Header(default=None, max_length=200),
) -> schemas.Job:
    """Start a servo job. Honours ``Idempotency-Key``: a retry returns the same job."""
    host = _host(request)
    try:
        job, replayed = host.start_job(body.model_dump(), principal.label, idempotency_key)
    except ConflictError as error:
        raise HTTPException(409, str(error)) from error
    except (KeyError, ValueError) as error:
        raise HTTPException(422, str(error).strip("'\"")) from error
    if replayed:
        response.status_code = 200
        response.headers["Idempotent-Replayed"] = "true"
        return schemas.Job(**job)
    host.store.audit(principal.label, principal.role, "start", f"job {job['id']}")
    response.headers["Location"] = f"/api/v1/jobs/{job['id']}"
    return schemas.Job(**job)


@jobs.get("/jobs", response_model=schemas.JobList)
def get_jobs(
    request: Request,
    limit: int = Query(50, ge=1, le=500),
    offset: int = Query(0, ge=0),
    _: Principal = Depends(require("read")),
) -> schemas.JobList:
    """Jobs, newest first."""
    return schemas.JobList(
        jobs=[schemas.Job(**j) for j in _host(request).store.jobs(limit, offset)]
    )


@jobs.get("/jobs/{job_id}", response_model=schemas.Job)
def get_job(job_id: str, request: Request, _: Principal = Depends(require("read"))) -> schemas.Job:
    """One job: state, phase, reason, timestamps, run id."""
    job = _host(request).store.job(job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id}")
    return schemas.Job(**job)


@jobs.post("/jobs/{job_id}/cancel", response_model=schemas.Job, status_code=202)
def cancel_job(
    job_id: str, request: Request, principal: Principal = Depends(require_lease("jobs"))
) -> schemas.Job:
    """Cancel the active job: the arm stops, the job ends canceled."""
    host = _host(request)
    try:
        job = host.cancel_job(job_id)
    except KeyError as error:
        raise HTTPException(404, f"no job {job_id}") from error
    except ConflictError as error:
        raise HTTPException(409, str(error)) from error
    host.store.audit(principal.label, principal.role, "cancel", f"job {job_id}")
    return schemas.Job(**job)


@control.post("/stop", response_model=schemas.Accepted, status_code=202)
def post_stop(
    request: Request, principal: Principal = Depends(require("stop"))
) -> schemas.Accepted:
    """STOP: the arm halts at the next control tick (every signed-in role, no lease needed)."""
    host = _host(request)
    host.stop(f"STOP by {principal.label}")
    host.store.audit(principal.label, principal.role, "stop", "")
    return schemas.Accepted(detail="STOP sent: the arm halts at the next control tick")


def _run(request: Request, run_id: str) -> dict:
    run = _host(request).store.run(run_id)
    if run is None:
        raise HTTPException(404, f"no run {run_id}")
    return run


@runs.get("/runs", response_model=schemas.RunList)
def get_runs(
    request: Request,
    limit: int = Query(50, ge=1, le=500),
    offset: int = Query(0, ge=0),
    _: Principal = Depends(require("read")),
) -> schemas.RunList:
    """Runs, newest first."""
    rows = _host(request).store.runs(limit, offset)
    return schemas.RunList(
        runs=[schemas.Run(**{k: r[k] for k in schemas.Run.model_fields}) for r in rows]
    )


@runs.get("/runs/{run_id}", response_model=schemas.Run)
def get_run(run_id: str, request: Request, _: Principal = Depends(require("read"))) -> schemas.Run:
    """A run's summary."""
    run = _run(request, run_id)
    return schemas.Run(**{k: run[k] for k in schemas.Run.model_fields})


@runs.get("/runs/{run_id}/series", response_model=schemas.Series)
def get_series(
    run_id: str, request: Request, _: Principal = Depends(require("read"))
) -> schemas.Series:
    """The run's time series (25 Hz) and its replay frames' index."""
    run = _run(request, run_id)
    directory = _host(request).store.runs_dir / run_id
    if not (directory / "series.json").is_file():
        raise HTTPException(409, f"run {run_id} is {run['state']}: its series is not written yet")
    series = json.loads((directory / "series.json").read_text())
    replay_file = directory / "replay.json"
    replay = json.loads(replay_file.read_text()) if replay_file.is_file() else []
    return schemas.Series(format=series["format"], series=series["series"], replay=replay)


@runs.get(
    "/runs/{run_id}/figure",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}}}},
)
def get_figure(run_id: str, request: Request, _: Principal = Depends(require("read"))):
    """The paper-style figure of the run (PNG)."""
    run = _run(request, run_id)
    path = _host(request).store.runs_dir / run_id / "figure.png"
    if not path.is_file():
        raise HTTPException(409, f"run {run_id} is {run['state']}: no figure yet")
    return FileResponse(path, media_type="image/png")


@runs.get(
    "/runs/{run_id}/frames/{name}",
    response_class=FileResponse,
    responses={200: {"content": {"image/jpeg": {}}}},
)
def get_run_frame(
    run_id: str, name: str, request: Request, _: Principal = Depends(require("read"))
):
    """One recorded frame of a run (for the replay)."""
    _run(request, run_id)
    directory = (_host(request).store.runs_dir / run_id).resolve()
    path = (directory / name).resolve()
    if path.parent != directory or path.suffix not in (".jpg", ".png") or not path.is_file():
        raise HTTPException(404, f"no frame {name} in run {run_id}")
    return FileResponse(path)


@logs.get("/logs", response_model=schemas.LogPage)
def get_logs(
    request: Request,
    level: str | None = Query(None, pattern="^(?i:debug|info|warning|error)$"),
    since: float | None = Query(None, description="wall time (s since the epoch)"),
    q: str | None = Query(None, max_length=200),
    limit: int = Query(100, ge=1, le=1000),
    before_id: int | None = Query(None, ge=1),
    _: Principal = Depends(require("read")),
) -> schemas.LogPage:
    """The structured log, newest first, paged with ``before_id``."""
    rows = _host(request).store.logs(level, since, q, limit, before_id)
    next_id = rows[-1]["id"] if len(rows) == limit else None
    return schemas.LogPage(logs=[schemas.LogLine(**r) for r in rows], next_before_id=next_id)


@lease.get("/lease", response_model=schemas.LeaseState)
def get_lease(request: Request, _: Principal = Depends(require("read"))) -> schemas.LeaseState:
    """Who holds the control lease."""
    return _lease_state(_host(request))


@lease.post("/lease", response_model=schemas.LeaseState)
def post_lease(
    request: Request,
    body: schemas.LeaseRequest | None = None,
    principal: Principal = Depends(require("lease")),
) -> schemas.LeaseState:
    """Acquire the control lease; ``take_over`` takes it from its holder (audited)."""
    host = _host(request)
    take_over = bool(body and body.take_over)
    previous = host.lease.holder()
    try:
        host.lease.acquire(principal.token_id, principal.role, principal.label, take_over)
    except LeaseConflictError as error:
        raise HTTPException(409, f"{error}; take it over with take_over=true") from error
    action = "lease take-over" if previous and previous.token_id != principal.token_id else "lease"
    detail = f"from {previous.label}" if action == "lease take-over" and previous else ""
    host.store.audit(principal.label, principal.role, action, detail)
    return _lease_state(host)


@lease.post("/lease/heartbeat", response_model=schemas.LeaseState)
def post_heartbeat(
    request: Request, principal: Principal = Depends(require("lease"))
) -> schemas.LeaseState:
    """Renew the caller's lease."""
    host = _host(request)
    try:
        host.lease.heartbeat(principal.token_id)
    except KeyError as error:
        raise HTTPException(409, "no control lease is held: POST /api/v1/lease") from error
    except LeaseConflictError as error:
        raise HTTPException(409, str(error)) from error
    return _lease_state(host)


@lease.delete("/lease", response_model=schemas.LeaseState)
def delete_lease(
    request: Request, principal: Principal = Depends(require("lease"))
) -> schemas.LeaseState:
    """Release the caller's lease."""
    host = _host(request)
    if not host.lease.release(principal.token_id):
        raise HTTPException(409, "you do not hold the control lease")
    host.store.audit(principal.label, principal.role, "lease release", "")
    return _lease_state(host)


@admin.get("/tokens", response_model=schemas.TokenList)
def get_tokens(request: Request, _: Principal = Depends(require("admin"))) -> schemas.TokenList:
    """Every token (ids and roles, never the tokens)."""
    return schemas.TokenList(
        tokens=[schemas.TokenOut(**vars(t)) for t in _host(request).store.tokens()]
    )


@admin.post("/tokens", response_model=schemas.TokenOut, status_code=201)
def post_token(
    body: schemas.TokenCreate, request: Request, principal: Principal = Depends(require("admin"))
) -> schemas.TokenOut:
    """Create a token; the response is the only place it is shown."""
    store = _host(request).store
    token, info = store.create_token(body.role, body.label)
    store.audit(principal.label, principal.role, "token create", f"{info.token_id} {info.role}")
    return schemas.TokenOut(**vars(info), token=token)


@admin.delete("/tokens/{token_id}", response_model=schemas.Accepted)
def delete_token(
    token_id: str, request: Request, principal: Principal = Depends(require("admin"))
) -> schemas.Accepted:
    """Revoke a token."""
    store = _host(request).store
    if not store.revoke_token(token_id):
        raise HTTPException(404, f"no live token {token_id}")
    store.audit(principal.label, principal.role, "token revoke", token_id)
    return schemas.Accepted(detail=f"token {token_id} revoked")


@admin.get("/audit", response_model=schemas.AuditPage)
def get_audit(
    request: Request,
    limit: int = Query(100, ge=1, le=1000),
    _: Principal = Depends(require("admin")),
) -> schemas.AuditPage:
    """Who did what when, newest first."""
    rows = _host(request).store.audit_entries(limit)
    return schemas.AuditPage(audit=[schemas.AuditLine(**r) for r in rows])


ROUTERS = (health, status_router, targets, jobs, control, runs, logs, lease, admin)
