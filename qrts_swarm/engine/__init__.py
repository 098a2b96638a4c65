"""engine: the in-process simulation loop that composes the core (all agents in one process)."""
