"""rps 2.1's utilities: transformations, controllers, barrier_certificates (OSQP), sensors on qrts-swarm's vectorised core;
misc and graph are rps 2.1's code (qrts_swarm.robotarium.rps21 holds the rest of its own, for --certificates rps)."""
