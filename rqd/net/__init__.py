"""Zenoh: the daemon's API, sessions, the remote client and the fleet router."""
