"""nodes: one module per process role (world server, agent, coordinator, router, launcher). Each node is the core plus the bus."""
