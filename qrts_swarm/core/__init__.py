"""core: pure numpy, no I/O. Geometry, tracks, unicycle dynamics, sensors, barrier certificates, controllers, state, reward, and the Q-learning / Q-RTS math (eqs. 1-3)."""
