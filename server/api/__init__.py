"""FastAPI application: REST, WebSocket streams and the static dashboard (reads snapshots only)."""
