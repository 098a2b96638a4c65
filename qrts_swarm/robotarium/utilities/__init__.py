"""rps 2.1's utilities on qrts-swarm's vectorised core: transformations, controllers, barrier_certificates (OSQP), misc, sensors."""
