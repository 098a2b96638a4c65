"""cli: the thin `qrts-swarm` command."""
