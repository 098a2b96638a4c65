"""live: tools that join a running swarm's bus: control (ctl), monitor, faults."""
