"""The live arena of a run (`qrts-swarm view`): the world's `tick` messages, read-only from the bus, drawn.

    view = ArenaView("runs/first")        # joins the bus as a monitor member
    view.poll(0.5)                        # take in the ticks and metrics that arrived
    frame = view.frame()                  # {"time", "tick", "ticks_per_s", "mcr", "members", "partition",
                                          #  "faults", "robots": [{"id", "pose", "state", "group"}]}
    view.draw(fig)                        # the arena, the track, every robot with its id and heading

A robot's state: `learning` (its token alive, in the tick's lockstep, no robot within the nearby
distance), `avoiding` (the same, handed to collision avoidance), `holding` (its token is alive but the
world's last tick did not list it: it left the lockstep and came back, or the world is between
episodes of its membership), `gone` (its token vanished; drawn where it was last seen). A joining
agent shows once the world lists it (its first pose). The world's `tick` carries the members' poses, so what the view shows is
what the agents were told, within one tick. Fault directives (`qrts-swarm fault`) are read too: a
partition draws each group's robots with its own outline colour and lists the groups; `faults` lists every
directive since the last `heal`, which clears both. `inside_robot_ticks / robot_ticks` counts eq. 5 (SRP) over
every tick taken in.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.patches import Circle

from qrts_swarm.bus import Inbox, SessionOptions, keys
from qrts_swarm.core.config import Config
from qrts_swarm.core.tracks import get_track
from qrts_swarm.engine import rundir
from qrts_swarm.ops.analysis import figures
from qrts_swarm.ops.live.control import RunRef, resolve
from qrts_swarm.ops.live.monitor import Monitor

GROUP_COLOURS = ("#1f77b4", "#9467bd", "#8c564b", "#e377c2", "#17becf")  # outlines of partition groups
STATE_COLOURS = {"learning": "#2ca02c", "avoiding": figures.AVOIDING_COLOUR, "holding": "#ff7f0e",
                 "gone": "#bbbbbb"}


class ViewError(ValueError):
    """The run cannot be viewed; the one-line message names the fix."""


class ArenaView:
    """The latest tick of a live run and who is a member, ready to draw (see the module docstring)."""

    def __init__(self, run: str | os.PathLike | RunRef, options: SessionOptions | None = None):
        ref = run if isinstance(run, RunRef) else resolve(run, options.connect if options else ())
        if ref.out is None or not (ref.out / "run.json").exists():
            raise ViewError(f"{run}: the view needs the run directory (its run.json names the track)")
        cfg = Config.from_dict(json.loads((ref.out / "run.json").read_text())["config"])
        self.track, self.arena = get_track(cfg.track), cfg.robot.arena
        self.monitor = Monitor(ref, options)
        self.ticks = Inbox()
        self.monitor.bus.subscribe(keys.tick(ref.run_id), "tick", self.ticks)
        self.faults = Inbox()
        self.monitor.bus.subscribe(keys.fault(ref.run_id), "fault", self.faults)
        self.partition: list[list[str]] = []  # the groups of the last partition directive (healed: none)
        self.faults_active: list[dict[str, Any]] = []  # every directive since the last heal: {"op", "args", "time"}
        self.inside_robot_ticks = self.robot_ticks = 0  # over every tick taken in: eq. 5's counts
        self.latest: dict[str, Any] | None = None
        self._world_joined: float | None = None
        self.last_pose: dict[str, np.ndarray] = {}  # every agent ever listed: where it was last seen

    def poll(self, timeout: float = 0.0) -> int:
        """Take in the ticks and metrics that arrived (waiting up to `timeout` for a tick); returns the ticks."""
        items = self.ticks.drain(timeout)
        world = [m.joined for m in self.monitor.membership.history() if m.role == "world" and m.alive]
        if world and world[-1] != self._world_joined:  # a (re)started world counts from its snapshot again
            self._world_joined, self.latest = world[-1], None
        for _, message in items:
            if self.latest is None or message["tick"] > self.latest["tick"]:
                self.latest = message
            self.inside_robot_ticks += int(np.count_nonzero(message["inside"]))
            self.robot_ticks += len(message["agents"])
        if self.latest is not None:
            for i, agent in enumerate(self.latest["agents"]):
                self.last_pose[agent] = np.asarray(self.latest["poses"])[:, i]
        for _, directive in self.faults.drain():
            if directive["op"] == "partition":
                self.partition = [[str(m) for m in group] for group in directive["args"].get("groups", [])]
            if directive["op"] == "heal":
                self.partition, self.faults_active = [], []
            elif not any(f["request_id"] == directive.get("request_id") for f in self.faults_active):  # resent: once
                self.faults_active.append({"op": directive["op"], "args": directive["args"], "time": round(time.time(), 3),
                                           "request_id": directive.get("request_id")})
        self.monitor.poll()
        return len(items)

    def frame(self) -> dict[str, Any]:
        """The state to draw: the tick, the world's rate and MCR, and every robot known so far."""
        listed = {} if self.latest is None else {a: i for i, a in enumerate(self.latest["agents"])}
        alive = set(self.monitor.membership.ids("agent"))
        robots = []
        for agent, pose in sorted(self.last_pose.items()):
            if agent not in alive:
                state = "gone"
            elif agent in listed:
                state = "avoiding" if bool(self.latest["nearby"][listed[agent]]) else "learning"
            else:
                state = "holding"
            group = next((g for g, members in enumerate(self.partition) if agent in members), None)
            robots.append({"id": agent, "pose": [round(float(v), 4) for v in pose], "state": state, "group": group})
        world = self.monitor.latest.get(("world", keys.WORLD_ID), {})
        return {"time": round(time.time(), 3), "tick": None if self.latest is None else int(self.latest["tick"]),
                "ticks_per_s": world.get("ticks_per_s"),
                "mcr": world.get("mcr"), "members": sorted(alive), "partition": self.partition,
                "faults": [{k: f[k] for k in ("op", "args", "time")} for f in self.faults_active], "robots": robots}

    def draw(self, fig, frame: dict[str, Any] | None = None) -> dict[str, Any]:
        """Draw `frame` (default: the current one) on `fig`; returns it."""
        frame = frame or self.frame()
        fig.clear()
        ax = fig.add_axes((0.01, 0.01, 0.98, 0.9))
        figures.draw_arena(ax, self.track, self.arena)
        if frame["robots"]:
            poses = np.array([r["pose"] for r in frame["robots"]]).T
            figures.draw_robots(ax, poses, colours=[STATE_COLOURS[r["state"]] for r in frame["robots"]])
            for robot in frame["robots"]:
                if robot["group"] is not None:  # a ring in the group's colour around the robot
                    ax.add_patch(Circle(robot["pose"][:2], 1.9 * figures.ROBOT_RADIUS, fill=False, lw=2.0,
                                                edgecolor=GROUP_COLOURS[robot["group"] % len(GROUP_COLOURS)], zorder=6))
            for robot in frame["robots"]:
                ax.annotate(robot["id"], (robot["pose"][0], robot["pose"][1]), xytext=(6, 6), textcoords="offset points",
                            fontsize=8, zorder=6)
        counts = {s: sum(r["state"] == s for r in frame["robots"]) for s in STATE_COLOURS}
        rate = "-" if frame["ticks_per_s"] is None else f"{frame['ticks_per_s']:,.0f}"
        mcr = "-" if frame["mcr"] is None else f"{frame['mcr']:+.3f}"
        ax.set_title(f"tick {frame['tick'] if frame['tick'] is not None else '-'}   {rate} ticks/s   MCR {mcr}   "
                     f"members {', '.join(frame['members']) or '-'}\n"
                     + "   ".join(f"{state} {counts[state]}" for state in STATE_COLOURS)
                     + (f"   partition {' | '.join(','.join(g) for g in frame['partition'])}" if frame["partition"] else ""),
                     fontsize=9)
        return frame

    def close(self) -> None:
        self.monitor.close()


def record(run: str | os.PathLike, seconds: float, *, frames_dir: Path | None = None, gif: Path | None = None,
           interval: float = 0.25, options: SessionOptions | None = None) -> list[dict[str, Any]]:
    """Headless: draw the live view every `interval` s for `seconds`, as PNGs in `frames_dir`
    (frame-NNNN.png and frames.json, what every frame shows) and/or one GIF; returns the frames' states.
    Ctrl-C stops it early: the frames so far are still written."""
    view = ArenaView(run, options)
    fig = figures.new_figure()
    states = []
    try:
        start = time.monotonic()
        try:
            while time.monotonic() < start + seconds:
                view.poll(interval if view.latest is None else 0.0)
                state = view.draw(fig)
                if frames_dir is not None:
                    figures.save_png(fig, frames_dir / f"frame-{len(states):04d}.png", tight_layout=False)
                states.append(state)
                time.sleep(max(0.0, start + len(states) * interval - time.monotonic()))  # one frame per interval
        except KeyboardInterrupt:  # Ctrl-C ends the recording early and keeps every frame drawn so far
            pass
        if frames_dir is not None:
            rundir.write_json(frames_dir / "frames.json", states)
        if gif is not None and states:  # every recorded state drawn again, one GIF frame each
            figures.save_gif(fig, lambda k: view.draw(fig, states[k]), len(states), gif, fps=max(1, round(1 / interval)))
    finally:
        view.close()
    return states


def show(run: str | os.PathLike, interval: float = 0.25, options: SessionOptions | None = None) -> None:
    """A matplotlib window following the run until it is closed."""
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation

    view = ArenaView(run, options)
    try:
        fig = plt.figure(figsize=figures.FRAME_SIZE)
        animation = FuncAnimation(fig, lambda _: (view.poll(), view.draw(fig)), interval=int(interval * 1000),
                                  cache_frame_data=False)
        plt.show()
        del animation
    finally:
        view.close()
