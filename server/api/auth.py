"""Bearer tokens with roles, and the FastAPI dependencies that enforce them.

Roles: ``observer`` (read, STOP), ``operator`` (observer + select, confirm, start, cancel, with
the control lease), ``planner`` (read, STOP and the jobs API, with the control lease), ``admin``
(everything, tokens and configuration). With auth disabled (loopback only) every caller is an
admin named "local".
"""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import Depends, HTTPException, Request, WebSocket, status

PERMISSIONS: dict[str, frozenset[str]] = {
    "observer": frozenset({"read", "stop"}),
    "operator": frozenset({"read", "stop", "select", "jobs", "lease"}),
    "planner": frozenset({"read", "stop", "jobs", "lease"}),
    "admin": frozenset({"read", "stop", "select", "jobs", "lease", "admin"}),
}


@dataclass(frozen=True)
class Principal:
    """Who is calling."""

    token_id: str
    role: str
    label: str

    def may(self, permission: str) -> bool:
        return permission in PERMISSIONS[self.role]


LOCAL = Principal("local", "admin", "local")


def _bearer(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, token = header.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def principal_for(token: str | None, request_app) -> Principal:
    """Resolve a token (None: missing) to a principal, or raise 401."""
    state = request_app.state
    if not state.auth_enabled:
        return LOCAL
    if token is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "a bearer token is required",
            headers={"WWW-Authenticate": "Bearer"},
        )
    info = state.store.resolve_token(token)
    if info is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "unknown or revoked token",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return Principal(info.token_id, info.role, info.label)


def current_principal(request: Request) -> Principal:
    """The caller of an HTTP request."""
    return principal_for(_bearer(request.headers.get("authorization")), request.app)


def websocket_principal(websocket: WebSocket) -> Principal:
    """The caller of a WebSocket: the bearer header, or ``?token=`` (browsers cannot set
    headers on a WebSocket)."""
    token = _bearer(websocket.headers.get("authorization")) or websocket.query_params.get("token")
    return principal_for(token, websocket.app)


def require(permission: str):
    """Dependency: the caller must have ``permission`` (403 otherwise)."""

    def check(principal: Principal = Depends(current_principal)) -> Principal:
        if not principal.may(permission):
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"role {principal.role} may not do this (needs {permission!r})",
            )
        return principal

    return check


def require_lease(permission: str):
    """Dependency: the permission and the control lease (409 without the lease)."""

    def check(request: Request, principal: Principal = Depends(require(permission))) -> Principal:
        lease = request.app.state.host.lease
        if not request.app.state.auth_enabled:
            return principal
        if not lease.holds(principal.token_id):
            holder = lease.holder()
            who = "nobody" if holder is None else f"{holder.label} ({holder.role})"
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"this needs the control lease, held by {who}: POST /api/v1/lease first",
            )
        return principal

    return check
