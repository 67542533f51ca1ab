"""The daemon's runtime shell: clocked loop, supervision, systemd, flight log, secrets, processes."""
