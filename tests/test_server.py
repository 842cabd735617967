"""The FastAPI server end to end on the simulated arm and orchard (real-time threads): roles,
lease and deadman, a job from POST to CONVERGED, idempotency, problem+json, streams, and
records that survive a restart."""

from __future__ import annotations

import json
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.api.app import ServerSettings, check_bind, create_app
from server.runtime.host import PENDING_JOB_TIMEOUT_S, HostSettings

SCENARIO = "indoor"


@contextmanager
def running_server(data_dir, deadman_s: float = 1.0):
    settings = ServerSettings(
        data_dir=data_dir, engine=HostSettings(scenario=SCENARIO, deadman_s=deadman_s, view3d=False)
    )
    app = create_app(settings)
    with TestClient(app) as client:
        tokens = dict(app.state.new_tokens)
        yield client, tokens


def _auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("data")) as (client, tokens):
        admin = _auth(tokens["admin"])
        for role in ("observer", "planner"):
            created = client.post("/api/v1/tokens", json={"role": role}, headers=admin)
            assert created.status_code == 201
            tokens[role] = created.json()["token"]
        yield client, tokens


def _wait(predicate, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    return None


@contextmanager
def heartbeating(client, headers: dict, period_s: float = 0.1):
    """Send lease heartbeats from a thread of their own, as a planner would: beats sent
    between slow polls of the same thread could miss the deadman on a loaded machine."""
    stop = threading.Event()

    def beat():
        while not stop.wait(period_s):
            client.post("/api/v1/lease/heartbeat", headers=headers)

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def _problem(response, status: int) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert body["status"] == status and body["title"] and "detail" in body
    return body


def test_health_needs_no_token_and_reports_ages(server):
    client, _ = server
    health = _wait(lambda: client.get("/api/v1/health").json()["ok"] or None, 10.0)
    assert health
    body = client.get("/api/v1/health").json()
    assert body["camera_frame_age_s"] < 1.0 and body["control_tick_age_s"] < 0.5


ROUTE_ROLES = [
    # (method, path, body, roles allowed past authorisation)
    ("GET", "/api/v1/status", None, {"observer", "operator", "planner", "admin"}),
    ("GET", "/api/v1/candidates", None, {"observer", "operator", "planner", "admin"}),
    ("GET", "/api/v1/decision", None, {"observer", "operator", "planner", "admin"}),
    ("GET", "/api/v1/jobs", None, {"observer", "operator", "planner", "admin"}),
    ("GET", "/api/v1/runs", None, {"observer", "operator", "planner", "admin"}),
    ("GET", "/api/v1/logs", None, {"observer", "operator", "planner", "admin"}),
    ("GET", "/api/v1/lease", None, {"observer", "operator", "planner", "admin"}),
    ("POST", "/api/v1/target", {"u_px": 320, "v_px": 240}, {"operator", "admin"}),
    ("POST", "/api/v1/target/confirm", None, {"operator", "admin"}),
    ("POST", "/api/v1/jobs", {}, {"operator", "planner", "admin"}),
    ("POST", "/api/v1/lease/heartbeat", None, {"operator", "planner", "admin"}),
    ("GET", "/api/v1/tokens", None, {"admin"}),
    ("GET", "/api/v1/audit", None, {"admin"}),
]


@pytest.mark.parametrize(("method", "path", "body", "allowed"), ROUTE_ROLES)
def test_every_route_for_every_role(server, method, path, body, allowed):
    client, tokens = server
    assert client.request(method, path, json=body).status_code == 401
    assert client.request(method, path, json=body, headers=_auth("nonsense")).status_code == 401
    for role in ("observer", "operator", "planner", "admin"):
        response = client.request(method, path, json=body, headers=_auth(tokens[role]))
        if role in allowed:
            # past authorisation: success, or a state conflict such as "no lease" (409)
            assert response.status_code in (200, 201, 202, 409), (role, response.text)
        else:
            _problem(response, 403)


def test_stop_is_allowed_to_every_role(server):
    client, tokens = server
    for role in ("observer", "operator", "planner", "admin"):
        assert client.post("/api/v1/stop", headers=_auth(tokens[role])).status_code == 202


def test_lease_conflict_take_over_and_audit(server):
    client, tokens = server
    operator, planner, admin = (_auth(tokens[r]) for r in ("operator", "planner", "admin"))
    assert client.post("/api/v1/lease", headers=operator).status_code == 200
    _problem(client.post("/api/v1/lease", headers=planner), 409)
    taken = client.post("/api/v1/lease", json={"take_over": True}, headers=planner)
    assert taken.status_code == 200 and taken.json()["holder"]["role"] == "planner"
    _problem(client.post("/api/v1/lease/heartbeat", headers=operator), 409)
    assert client.delete("/api/v1/lease", headers=planner).status_code == 200
    actions = [a["action"] for a in client.get("/api/v1/audit", headers=admin).json()["audit"]]
    assert "lease take-over" in actions


def test_validation_errors_are_problems_naming_the_field(server):
    client, tokens = server
    operator = _auth(tokens["operator"])
    client.post("/api/v1/lease", headers=operator)
    try:
        body = _problem(
            client.post("/api/v1/jobs", json={"inspection_distance_m": -1}, headers=operator), 422
        )
        assert "inspection_distance_m" in body["detail"]
        body = _problem(
            client.post("/api/v1/jobs", json={"target": {"point_px": [1, "x"]}}, headers=operator),
            422,
        )
        assert "point_px" in body["detail"]
        _problem(
            client.post("/api/v1/target", json={"u_px": 5000, "v_px": 1}, headers=operator), 422
        )
        _problem(client.post("/api/v1/jobs", content=b"{not json", headers=operator), 422)
        _problem(client.get("/api/v1/jobs/unknown", headers=operator), 404)
        _problem(client.get("/api/v1/logs?level=loud", headers=operator), 422)
    finally:
        client.delete("/api/v1/lease", headers=operator)


def test_job_from_post_to_converged_with_idempotency_and_run_record(server):
    client, tokens = server
    operator = _auth(tokens["operator"])
    assert client.post("/api/v1/lease", headers=operator).status_code == 200
    with heartbeating(client, operator):
        _job_to_converged_and_its_record(client, operator)
    client.delete("/api/v1/lease", headers=operator)


def _job_to_converged_and_its_record(client, operator: dict) -> None:
    key = {"Idempotency-Key": "job-1", **operator}
    first = client.post("/api/v1/jobs", json={"inspection_distance_m": 0.2}, headers=key)
    assert first.status_code == 201, first.text
    again = client.post("/api/v1/jobs", json={"inspection_distance_m": 0.2}, headers=key)
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    assert again.headers["Idempotent-Replayed"] == "true"
    job_id = first.json()["id"]
    _problem(client.post("/api/v1/jobs", json={}, headers=operator), 409)

    def succeeded():
        job = client.get(f"/api/v1/jobs/{job_id}", headers=operator).json()
        return job if job["state"] in ("succeeded", "failed", "canceled") else None

    job = _wait(succeeded, 40.0)
    assert job is not None and job["state"] == "succeeded", job

    def holding():  # a tick without fresh features (vision lagging) reports no error
        status = client.get("/api/v1/status", headers=operator).json()
        return status if status["error_norm"] is not None else None

    status = _wait(holding, 5.0)
    assert status is not None
    assert status["engine_state"] == "CONVERGED" and status["error_norm"] < 1e-3
    assert client.post(f"/api/v1/jobs/{job_id}/cancel", headers=operator).status_code == 202

    def run_done():
        runs = client.get("/api/v1/runs", headers=operator).json()["runs"]
        done = [r for r in runs if r["job_id"] == job_id and r["state"] != "running"]
        return done[0] if done else None

    run = _wait(run_done, 10.0)
    assert run is not None and run["summary"]["converged"]
    figure = client.get(f"/api/v1/runs/{run['id']}/figure", headers=operator)
    assert figure.status_code == 200 and figure.headers["content-type"] == "image/png"
    series = client.get(f"/api/v1/runs/{run['id']}/series", headers=operator).json()
    assert len(series["series"]["t_s"]) > 20 and series["replay"]
    frame = series["replay"][0]["file"]
    assert (
        client.get(f"/api/v1/runs/{run['id']}/frames/{frame}", headers=operator).status_code == 200
    )
    _problem(client.get(f"/api/v1/runs/{run['id']}/frames/..%2Fx.jpg", headers=operator), 404)


def test_decision_matrix_peaks_on_the_tracked_apple(server):
    """GET /decision: D / T on 8 px cells over the whole 640 x 480 image; while the tracker
    follows an apple its reinforced evidence peaks (above T) in the cell of the apple's
    centre, which the status reports independently as the observed features."""
    client, tokens = server
    observer = _auth(tokens["observer"])

    def tracked():
        status = client.get("/api/v1/status", headers=observer).json()
        return status if status["tracker_state"] == "TRACKING" else None

    status = _wait(tracked, 20.0)
    assert status is not None
    decision = client.get("/api/v1/decision", headers=observer).json()
    assert (decision["rows"], decision["cols"], decision["cell_px"]) == (60, 80, 8)
    values = np.array(decision["values"])
    assert values.shape == (60, 80) and np.isfinite(values).all() and values.min() >= 0.0
    row, col = np.unravel_index(int(np.argmax(values)), values.shape)
    x_px, y_px = status["features_px"][:2]
    assert values.max() > 1.0
    assert abs(col - x_px / 8) <= 2 and abs(row - y_px / 8) <= 2, ((row, col), (x_px, y_px))


def test_a_tap_selects_the_candidate_under_it_and_elsewhere_searches(server):
    """POST /target with the tapped point: inside a candidate's disc the server selects that
    candidate from its own latest list (a client's candidate ids index a list the server
    renews every frame) and names the circle it selected, which is the one the loop logs; a
    tap away from every candidate starts a search at that point."""
    client, tokens = server
    operator = _auth(tokens["operator"])

    def candidates():
        listed = client.get("/api/v1/candidates", headers=operator).json()["candidates"]
        return listed or None

    listed = _wait(candidates, 20.0)
    assert listed, "no candidate to tap"
    lease = client.post("/api/v1/lease", json={"take_over": True}, headers=operator)
    assert lease.status_code == 200
    try:
        tapped = listed[0]
        point = {"u_px": tapped["x"] + 0.3 * tapped["r"], "v_px": tapped["y"]}
        reply = client.post("/api/v1/target", json=point, headers=operator)
        assert reply.status_code == 202, reply.text
        detail = reply.json()["detail"]
        assert "selected: centre (" in detail, detail
        x_px, y_px = (float(v) for v in detail.split("centre (")[1].split(")")[0].split(","))
        assert np.hypot(x_px - tapped["x"], y_px - tapped["y"]) < tapped["r"]
        logged = _wait(
            lambda: client.get(
                "/api/v1/logs", params={"q": "operator selected the candidate"}, headers=operator
            ).json()["logs"],
            5.0,
        )
        assert logged and f"({x_px:.0f}, {y_px:.0f}) px" in logged[0]["message"], logged

        corner = {"u_px": 3.0, "v_px": 3.0}
        assert all(np.hypot(c["x"] - 3.0, c["y"] - 3.0) > c["r"] for c in listed)
        reply = client.post("/api/v1/target", json=corner, headers=operator)
        assert (
            reply.status_code == 202
            and "searching for the apple at (3, 3) px" in reply.json()["detail"]
        )
    finally:
        client.delete("/api/v1/lease", headers=operator)


def test_deadman_stops_the_arm_when_the_heartbeat_stops(server):
    client, tokens = server
    operator = _auth(tokens["operator"])
    assert client.post("/api/v1/lease", headers=operator).status_code == 200
    status = client.get("/api/v1/status", headers=operator).json()
    if status["engine_state"] == "CONVERGED":
        client.post(f"/api/v1/jobs/{status['active_job']}/cancel", headers=operator)
    # far from where the last job left the camera: it cannot converge within the deadman time
    job = client.post("/api/v1/jobs", json={"inspection_distance_m": 0.6}, headers=operator)
    assert job.status_code == 201, job.text
    job_id = job.json()["id"]

    def ended():
        body = client.get(f"/api/v1/jobs/{job_id}", headers=operator).json()
        return body if body["state"] in ("failed", "canceled") else None

    failed = _wait(ended, 10.0)  # no heartbeat from here on
    assert failed is not None and failed["state"] == "failed" and "deadman" in failed["reason"]
    time.sleep(0.5)
    status = client.get("/api/v1/status", headers=operator).json()
    assert max(abs(v) for v in status["v_base"]) == 0.0
    client.delete("/api/v1/lease", headers=operator)


def test_state_stream_sends_snapshots_with_sequence_numbers(server):
    """Snapshots keep coming, in order, without repeats (their rate, 25 Hz, is measured by
    benchmarks/load.py: a rate bound here fails on a loaded machine, not on a slow stream)."""
    client, tokens = server
    with client.websocket_connect(f"/api/v1/stream?token={tokens['observer']}") as ws:
        started = time.monotonic()
        seqs, snapshots = [], 0
        while time.monotonic() - started < 1.0:
            message = json.loads(ws.receive_text())
            seqs.append(message["seq"])
            snapshots += message["type"] == "snapshot"
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert snapshots >= 5


def test_stream_refuses_a_bad_token(server):
    client, _ = server
    from starlette.websockets import WebSocketDisconnect

    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect("/api/v1/stream?token=bad") as ws,
    ):
        ws.receive_text()


def test_video_websocket_frames_carry_seq_and_stamp(server):
    client, tokens = server
    with client.websocket_connect(f"/api/v1/video?token={tokens['observer']}") as ws:
        headers = []
        for _ in range(4):
            data = ws.receive_bytes()
            (length,) = struct.unpack(">I", data[:4])
            header = json.loads(data[4 : 4 + length])
            assert data[4 + length : 4 + length + 2] == b"\xff\xd8"  # JPEG
            headers.append(header)
        assert [h["seq"] for h in headers] == sorted({h["seq"] for h in headers})


def test_logs_are_filtered_and_paged(server):
    client, tokens = server
    observer = _auth(tokens["observer"])
    time.sleep(0.3)
    page = client.get("/api/v1/logs?limit=2", headers=observer).json()
    assert len(page["logs"]) == 2 and page["next_before_id"] is not None
    older = client.get(f"/api/v1/logs?limit=2&before_id={page['next_before_id']}", headers=observer)
    assert all(line["id"] < page["next_before_id"] for line in older.json()["logs"])
    warnings = client.get("/api/v1/logs?level=warning", headers=observer).json()["logs"]
    assert all(line["level"] in ("WARNING", "ERROR") for line in warnings)
    found = client.get("/api/v1/logs?q=loop%20ready", headers=observer).json()["logs"]
    assert found and all("loop ready" in line["message"] for line in found)


def test_racing_starts_give_one_job_and_no_server_error(tmp_path):
    """Retries of one start sent at once (a planner on a flaky link) get one job: one 201 and
    replays of it; a different start racing them is a conflict, never a 500."""
    with running_server(tmp_path) as (client, tokens):
        operator = _auth(tokens["operator"])
        assert client.post("/api/v1/lease", headers=operator).status_code == 200
        barrier = threading.Barrier(7)

        def post(key: str):
            barrier.wait()
            headers = {"Idempotency-Key": key, **operator}
            return client.post("/api/v1/jobs", json={}, headers=headers)

        with ThreadPoolExecutor(max_workers=7) as pool:
            keys = ["retry"] * 6 + ["other"]
            responses = list(pool.map(post, keys))
        assert all(r.status_code in (200, 201, 409) for r in responses), [r.text for r in responses]
        created = [r for r in responses if r.status_code == 201]
        assert len(created) == 1
        job_id = created[0].json()["id"]
        retries, other = responses[:6], responses[6]
        if other.status_code == 201:  # the other start won: every retry is a conflict
            assert all(r.status_code == 409 for r in retries)
        else:
            _problem(other, 409)
            assert {r.json()["id"] for r in retries} == {job_id}
            assert all(
                r.headers.get("Idempotent-Replayed") == "true"
                for r in retries
                if r.status_code == 200
            )
        jobs = client.get("/api/v1/jobs", headers=operator).json()["jobs"]
        assert [j["id"] for j in jobs] == [job_id]


def test_a_job_the_control_loop_never_takes_up_is_failed_not_left_queued(tmp_path):
    """With the control loop's threads gone (a crashed loop), a start is accepted and
    recorded, but the host fails the job after PENDING_JOB_TIMEOUT_S instead of leaving it
    queued for ever, and the next start is not blocked by it."""
    with running_server(tmp_path) as (client, tokens):
        operator = _auth(tokens["operator"])
        assert client.post("/api/v1/lease", headers=operator).status_code == 200
        client.app.state.host.runner.close()
        job = client.post("/api/v1/jobs", json={}, headers=operator)
        assert job.status_code == 201, job.text
        _problem(client.post("/api/v1/jobs", json={}, headers=operator), 409)

        def settled():
            stored = client.get(f"/api/v1/jobs/{job.json()['id']}", headers=operator).json()
            return stored if stored["state"] != "queued" else None

        stored = _wait(settled, PENDING_JOB_TIMEOUT_S + 3.0)
        assert stored is not None and stored["state"] == "failed", stored
        assert stored["phase"] == "refused" and "did not start" in stored["reason"]
        assert client.post("/api/v1/jobs", json={}, headers=operator).status_code == 201


def test_records_survive_a_restart_and_a_running_job_is_failed(tmp_path):
    with running_server(tmp_path) as (client, tokens):
        operator = _auth(tokens["operator"])
        client.post("/api/v1/lease", headers=operator)
        job = client.post("/api/v1/jobs", json={}, headers=operator).json()
        with heartbeating(client, operator):
            _wait(
                lambda: (
                    client.get(f"/api/v1/jobs/{job['id']}", headers=operator).json()["state"]
                    == "running"
                ),
                5.0,
            )
    with running_server(tmp_path) as (client, tokens):
        assert tokens == {}, "first-start tokens are created only once"
    from server.store import Store

    store = Store(tmp_path)
    admin_token, _ = store.create_token("admin")
    store.close()
    with running_server(tmp_path) as (client, _):
        admin = _auth(admin_token)
        stored = client.get(f"/api/v1/jobs/{job['id']}", headers=admin).json()
        assert stored["state"] in ("failed", "canceled", "succeeded")
        if stored["state"] == "failed":
            assert "server stopped" in stored["reason"] or "shutting down" in stored["reason"]
        assert client.get("/api/v1/logs", headers=admin).json()["logs"]
        actions = [a["action"] for a in client.get("/api/v1/audit", headers=admin).json()["audit"]]
        assert "start" in actions
        assert client.get("/api/v1/runs", headers=admin).json()["runs"]


def test_refuses_to_serve_other_machines_without_auth(tmp_path):
    with pytest.raises(ValueError, match="without auth"):
        check_bind(ServerSettings(host="0.0.0.0", auth=False, data_dir=tmp_path))
    check_bind(ServerSettings(host="127.0.0.1", auth=False, data_dir=tmp_path))
