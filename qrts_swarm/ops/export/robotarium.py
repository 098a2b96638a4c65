"""`qrts-swarm export-robotarium`: one self-contained Python script the Robotarium accepts, carrying
a trained table.

    script = robotarium_script(q, agents=4, iterations=5000, track="ellipse", source="runs/x/tables.npz", api=2)
    export_robotarium(Path("runs/x/tables.npz"), agents=4, out=Path("qrts_robotarium.py"))

The script is robotarium_template.py with its `__NAME__` placeholders replaced by Python literals
(repr of floats, so the table and the borders are carried exactly); everything it computes is
taken from the same Config and Track the engine trains with. It imports only rps and numpy.

Two rps APIs (`API`): 2, the Robotarium's simulator today (robotarium_python_simulator 2.1.0, its
certificate `create_uni_barrier_certificate_with_boundary` with rps 2.1's defaults, wheel base 0.11 m,
`r.debug()`), and 0, the PyPI robotarium-python-simulator 0.0.0 (the robust differential-drive
certificate with our AvoidanceConfig, wheel base 0.105 m, `r.call_at_scripts_end()`).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from qrts_swarm.core.config import Config
from qrts_swarm.core.state import N_ACTIONS, N_STATES
from qrts_swarm.core.streams import world_rng
from qrts_swarm.core.tracks import get_track
from qrts_swarm.engine import rundir
from qrts_swarm.robotarium.robotarium_abc import ARobotarium

TEMPLATE = Path(__file__).with_name("robotarium_template.py")
PLACEHOLDER = re.compile(r"__[A-Z][A-Z0-9_]*[A-Z0-9]__")
DEFAULT_ITERATIONS = 5000  # one of the paper's simulations: 165 s on the testbed
DEFAULT_API = 2
START_ATTEMPTS = 1000  # draws of the start poses until every robot is a diameter from the borders (else the last)
# Per rps API: what the script calls where the APIs differ ({...} filled from the Config).
API = {
    2: {
        "name": "the Robotarium's rps 2.1 (robotarium_python_simulator 2.1.0)",
        "certificate": "create_uni_barrier_certificate_with_boundary(boundary_points=np.array(ARENA))",
        "axes": "_axes_handle",
        "end_call": "debug",
        "error_keys": {"boundary": "robots_outside_boundaries", "collision": "robots_too_close",
                       "actuator": "exceeded_actuator_limits"},
    },
    0: {
        "name": "the PyPI rps (robotarium-python-simulator 0.0.0)",
        "certificate": ("create_unicycle_differential_drive_barrier_certificate_with_boundary(\n"
                        "        max_num_robots=max(30, N_ROBOTS), disturbance=DISTURBANCE, wheel_vel_limit=MAX_WHEEL_SPEED,\n"
                        "        base_length=BASE_LENGTH, wheel_radius=WHEEL_RADIUS, projection_distance=PROJECTION_DISTANCE,\n"
                        "        barrier_gain=BARRIER_GAIN, safety_radius=SAFETY_RADIUS, boundary_points=np.array(ARENA))"),
        "axes": "axes",
        "end_call": "call_at_scripts_end",
        "error_keys": {"boundary": "boundary", "collision": "collision", "actuator": "actuator"},
    },
}


def _rows(array: np.ndarray, per_line: int, indent: str = "    ") -> str:
    """A 2-D array as a bracketed Python literal, `per_line` rows a line, floats as exact reprs."""
    rows = [f"[{', '.join(repr(float(v)) for v in row)}]" for row in np.asarray(array, dtype=np.float64)]
    lines = [", ".join(rows[i:i + per_line]) for i in range(0, len(rows), per_line)]
    return "[\n" + ",\n".join(indent + line for line in lines) + ",\n]"


def _table(q: np.ndarray) -> str:
    """The Q table, one state a line with its index, so a reader can find a row."""
    lines = [f"    [{', '.join(repr(float(v)) for v in row)}],  # {s}" for s, row in enumerate(q)]
    return "[\n" + "\n".join(lines) + "\n]"


def robotarium_script(q: np.ndarray, *, agents: int, iterations: int = DEFAULT_ITERATIONS,
                      track: str | None = None, cfg: Config | None = None, seed: int = 0,
                      source: str = "a table", api: int = DEFAULT_API) -> str:
    """The script's text for table q (162, 3) on `agents` robots for rps API `api` (2 or 0); cfg gives
    every other constant."""
    if api not in API:
        raise ValueError(f"rps API {api!r}: use one of {sorted(API)}")
    cfg = (cfg or Config()).replace(agents=agents, **({"track": track} if track else {})).validate()
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (N_STATES, N_ACTIONS):
        raise ValueError(f"table has shape {q.shape}; expected ({N_STATES}, {N_ACTIONS})")
    if iterations < 1:
        raise ValueError(f"iterations {iterations}: use at least 1")
    the_track = get_track(cfg.track)
    robot, sensors, avoidance = cfg.robot, cfg.sensors, cfg.avoidance
    # Start inside the track and clear of each other, so the run begins with the learned policy, and a
    # robot diameter from either border: rps 2.1 drives each robot to its start only to within 0.05 m.
    rng = world_rng(seed)
    for _ in range(START_ATTEMPTS):
        poses = the_track.sample_pose(rng, agents, where="track", arena=robot.arena,
                                      spacing=avoidance.nearby_distance * 1.2)
        if np.all(the_track.border_distance(poses[:2]) >= robot.diameter):
            break
    # Every robot heads the same way round the track (counter-clockwise about its centre), so none
    # meets another head on: that hands both to collision avoidance, which drives them off the track.
    x_min, x_max, y_min, y_max = the_track.bounds()
    poses[2] = np.arctan2(poses[1] - (y_min + y_max) / 2, poses[0] - (x_min + x_max) / 2) + np.pi / 2
    poses[2] = np.arctan2(np.sin(poses[2]), np.cos(poses[2]))
    values = {
        "TITLE": f"qrts-swarm on the Robotarium: {agents} robot(s) following the track {the_track.name!r}",
        "SOURCE": source,
        "Q_SHA256": rundir.q_swarm_sha256(q),
        "TRACK_NAME": the_track.name,
        "N_ROBOTS": repr(agents),
        "ITERATIONS": repr(int(iterations)),
        "SEED": repr(int(seed)),
        "INITIAL_POSES": _rows(poses, 1),
        "ARENA": repr(tuple(float(v) for v in robot.arena)),
        "WHEEL_RADIUS": repr(robot.wheel_radius),
        "BASE_LENGTH": repr(ARobotarium.BASE_LENGTH if api == 2 else robot.base_length),
        "MAX_WHEEL_SPEED": repr(robot.max_wheel_speed),
        "LINEAR_SPEED": repr(robot.linear_speed),
        "ANGULAR_SPEED": repr(robot.angular_speed),
        "SENSOR_ANGLES_DEG": repr(list(sensors.angles_deg)),
        "MAX_RANGE": repr(sensors.max_range),
        "NEAR": repr(sensors.near),
        "MID": repr(sensors.mid),
        "STEP_DELAY": repr(cfg.learning.step_delay),
        "FAR_AWAY_SEARCH": repr(cfg.learning.far_away_search),
        "NEARBY_DISTANCE": repr(avoidance.nearby_distance),
        "GOAL_DISTANCE": repr(avoidance.goal_distance),
        "VELOCITY_LIMIT": repr(avoidance.velocity_magnitude_limit),
        "BARRIER_GAIN": repr(avoidance.barrier_gain),
        "SAFETY_RADIUS": repr(avoidance.safety_radius),
        "PROJECTION_DISTANCE": repr(avoidance.projection_distance),
        "DISTURBANCE": repr(avoidance.disturbance),
        "INNER": _rows(the_track.inner, 3),
        "OUTER": _rows(the_track.outer, 3),
        "Q_TABLE": _table(q),
        "RPS_API": API[api]["name"],
        "CERTIFICATE": API[api]["certificate"],
        "AXES": API[api]["axes"],
        "END_CALL": API[api]["end_call"],
        "ERROR_KEYS": repr(API[api]["error_keys"]),
    }
    text = PLACEHOLDER.sub(lambda m: values.get(m.group(0)[2:-2], m.group(0)), TEMPLATE.read_text())
    left = sorted(set(PLACEHOLDER.findall(text)))
    if left:
        raise AssertionError(f"robotarium_template.py has placeholders the exporter does not fill: {left}")
    return text


def export_robotarium(q_file: Path, *, agents: int, out: Path, iterations: int = DEFAULT_ITERATIONS,
                      track: str | None = None, seed: int = 0, api: int = DEFAULT_API) -> Path:
    """Write the script for the table in q_file (a tables.npz); CheckpointError if unreadable.

    Without `track`, the track the table was trained on (its metadata), else the default.
    """
    q, meta, _ = rundir.load_tables(q_file)
    trained = meta.get("config", {}) if isinstance(meta.get("config"), dict) else {}
    cfg = Config.from_dict(trained) if trained else Config()
    text = robotarium_script(q, agents=agents, iterations=iterations, track=track, cfg=cfg, seed=seed,
                             source=str(q_file), api=api)
    compile(text, str(out), "exec")  # never write a script the Robotarium would reject as invalid Python
    rundir.atomic_write_bytes(out, text.encode())
    return out
