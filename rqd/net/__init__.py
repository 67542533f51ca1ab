"""The network: Zenoh (the daemon's API, sessions, the remote client, the fleet router) and
the live Foxglove view."""
