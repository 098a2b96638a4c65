"""qrts-swarm: a swarm of Robotarium-class unicycle robots learning to find a track and follow
its middle with tabular Q-learning and Q-RTS knowledge sharing.

Layers (each depends only on those above it):
  core    pure numpy: geometry, tracks, dynamics, sensors, certificates, learning math
  engine  the in-process simulation loop
  bus     Zenoh sessions, keys, codec (the only layer that imports zenoh)
  nodes   one module per process role
  ops     live tools (control, monitor, faults), analysis (experiments, figures), bench, export
  cli     the `qrts-swarm` command
"""

__version__ = "0.2.0"
