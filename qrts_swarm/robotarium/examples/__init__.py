"""rps 2.1's rps.examples package (served as rps.examples by `qrts-swarm rps`): what an installed rps 2.1 holds of it."""
