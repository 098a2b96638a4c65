"""The live arena of a run (`qrts-swarm view`): the world's `tick` messages, read-only from the bus, drawn.

    view = ArenaView("runs/first")        # joins the bus as a monitor member
    view.poll(0.5)                        # take in the ticks and metrics that arrived
    frame = view.frame()                  # {"time", "tick", "ticks_per_s", "mcr", "members", "partition",
                                          #  "faults", "robots": [{"id", "pose", "state", "group", "site"}],
                                          #  "sites": [{"site", "tick"}] (a run with sites)}
    view.draw(fig)                        # the arena, the track, every robot with its id and heading

A run with sites is a grid of arenas, one per site (each with its own track), fed by every site's world's
ticks (`site/*/tick`); a robot's pose is in its own arena's frame, and `tick` is the slowest site's.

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
from qrts_swarm.core.sites import site_tracks
from qrts_swarm.engine import rundir
from qrts_swarm.ops.analysis import figures
from qrts_swarm.ops.live.control import RunRef, resolve
from qrts_swarm.ops.live.monitor import Monitor

GROUP_COLOURS = ("#1f77b4", "#9467bd", "#8c564b", "#e377c2", "#17becf")  # outlines of partition groups
STATE_COLOURS = {"learning": "#2ca02c", "avoiding": figures.AVOIDING_COLOUR, "holding": "#ff7f0e",
                 "gone": "#bbbbbb"}


def _site_of_world(world_id: str | None) -> int:
    """The site of a world's id: "world" (or a key without one) is site 0's, "world-<s>" site s's."""
    return int(world_id.rpartition("-")[2]) if world_id and world_id.startswith(f"{keys.WORLD_ID}-") else 0


class ViewError(ValueError):
    """The run cannot be viewed; the one-line message names the fix."""


class ArenaView:
    """The latest tick of a live run and who is a member, ready to draw (see the module docstring)."""

    def __init__(self, run: str | os.PathLike | RunRef, options: SessionOptions | None = None):
        ref = run if isinstance(run, RunRef) else resolve(run, options.connect if options else ())
        if ref.out is None or not (ref.out / "run.json").exists():
            raise ViewError(f"{run}: the view needs the run directory (its run.json names the track)")
        cfg = Config.from_dict(json.loads((ref.out / "run.json").read_text())["config"])
        self.tracks, self.arena, self.sites = site_tracks(cfg), cfg.robot.arena, cfg.sites
        self.monitor = Monitor(ref, options)
        self.ticks = Inbox()
        self.monitor.bus.subscribe(keys.tick(ref.run_id) if self.sites == 1 else keys.site_ticks_all(ref.run_id),
                                   "tick", self.ticks)
        self.faults = Inbox()
        self.monitor.bus.subscribe(keys.fault(ref.run_id), "fault", self.faults)
        self.partition: list[list[str]] = []  # the groups of the last partition directive (healed: none)
        self.faults_active: list[dict[str, Any]] = []  # every directive since the last heal: {"op", "args", "time"}
        self.inside_robot_ticks = self.robot_ticks = 0  # over every tick taken in: eq. 5's counts
        self.latest: dict[str, Any] | None = None  # the newest tick of any site
        self.site_latest: dict[int, dict[str, Any]] = {}  # each site's newest tick
        self._world_joined: dict[str, float] = {}
        self.last_pose: dict[str, np.ndarray] = {}  # every agent ever listed: where it was last seen
        self.site_of: dict[str, int] = {}  # every agent ever listed: its site

    def poll(self, timeout: float = 0.0) -> int:
        """Take in the ticks and metrics that arrived (waiting up to `timeout` for a tick); returns the ticks."""
        items = self.ticks.drain(timeout)
        for member in self.monitor.membership.history():
            if member.role == "world" and member.alive and self._world_joined.get(member.node_id) != member.joined:
                self._world_joined[member.node_id] = member.joined  # a (re)started world counts from its snapshot again
                self.site_latest.pop(_site_of_world(member.node_id), None)
                self.latest = None
        for key, message in items:
            site = _site_of_world(keys.parse(key).node_id)
            if site not in self.site_latest or message["tick"] > self.site_latest[site]["tick"]:
                self.site_latest[site] = message
            if self.latest is None or message["tick"] > self.latest["tick"]:
                self.latest = message
            self.inside_robot_ticks += int(np.count_nonzero(message["inside"]))
            self.robot_ticks += len(message["agents"])
        for site, latest in self.site_latest.items():
            for i, agent in enumerate(latest["agents"]):
                self.last_pose[agent], self.site_of[agent] = np.asarray(latest["poses"])[:, i], site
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
        listed = {a: (message, i) for message in self.site_latest.values() for i, a in enumerate(message["agents"])}
        alive = set(self.monitor.membership.ids("agent"))
        robots = []
        for agent, pose in sorted(self.last_pose.items()):
            if agent not in alive:
                state = "gone"
            elif agent in listed:
                message, i = listed[agent]
                state = "avoiding" if bool(message["nearby"][i]) else "learning"
            else:
                state = "holding"
            group = next((g for g, members in enumerate(self.partition) if agent in members), None)
            robots.append({"id": agent, "pose": [round(float(v), 4) for v in pose], "state": state, "group": group,
                           "site": self.site_of[agent]})
        worlds = [m for (role, _), m in sorted(self.monitor.latest.items()) if role == "world"]
        rates, mcrs = [w["ticks_per_s"] for w in worlds if "ticks_per_s" in w], [w["mcr"] for w in worlds if "mcr" in w]
        ticks = [int(m["tick"]) for m in self.site_latest.values()]
        return {"time": round(time.time(), 3), "tick": min(ticks) if ticks else None,  # the slowest site's
                "ticks_per_s": min(rates) if rates else None, "mcr": float(np.mean(mcrs)) if mcrs else None,
                "members": sorted(alive), "partition": self.partition,
                "faults": [{k: f[k] for k in ("op", "args", "time")} for f in self.faults_active], "robots": robots,
                **({"sites": [{"site": s, "tick": int(m["tick"])} for s, m in sorted(self.site_latest.items())]}
                   if self.sites > 1 else {})}

    def draw(self, fig, frame: dict[str, Any] | None = None) -> dict[str, Any]:
        """Draw `frame` (default: the current one) on `fig`; returns it."""
        frame = frame or self.frame()
        fig.clear()
        columns = int(np.ceil(np.sqrt(self.sites)))
        rows = int(np.ceil(self.sites / columns))
        width, height = 0.98 / columns, 0.9 / rows
        for site in range(self.sites):  # one arena per site, in a grid
            ax = fig.add_axes((0.01 + width * (site % columns), 0.01 + height * (rows - 1 - site // columns),
                               width, height))
            figures.draw_arena(ax, self.tracks[site], self.arena)
            self._draw_robots(ax, [r for r in frame["robots"] if r["site"] == site])
            if self.sites > 1:
                ticks = {s["site"]: s["tick"] for s in frame.get("sites", [])}
                ax.text(0.01, 0.98, f"site {site}   tick {ticks.get(site, '-')}", transform=ax.transAxes,
                        fontsize=8, va="top")
        counts = {s: sum(r["state"] == s for r in frame["robots"]) for s in STATE_COLOURS}
        rate = "-" if frame["ticks_per_s"] is None else f"{frame['ticks_per_s']:,.0f}"
        mcr = "-" if frame["mcr"] is None else f"{frame['mcr']:+.3f}"
        fig.suptitle(f"tick {frame['tick'] if frame['tick'] is not None else '-'}   {rate} ticks/s   MCR {mcr}   "
                     f"members {', '.join(frame['members']) or '-'}\n"
                     + "   ".join(f"{state} {counts[state]}" for state in STATE_COLOURS)
                     + (f"   partition {' | '.join(','.join(g) for g in frame['partition'])}" if frame["partition"] else ""),
                     fontsize=9, y=0.985)
        return frame

    @staticmethod
    def _draw_robots(ax, robots: list[dict[str, Any]]) -> None:
        """Robots of one arena: discs in their state's colour, a ring in their partition group's, their ids."""
        if not robots:
            return
        figures.draw_robots(ax, np.array([r["pose"] for r in robots]).T,
                            colours=[STATE_COLOURS[r["state"]] for r in robots])
        for robot in robots:
            if robot["group"] is not None:  # a ring in the group's colour around the robot
                ax.add_patch(Circle(robot["pose"][:2], 1.9 * figures.ROBOT_RADIUS, fill=False, lw=2.0,
                                    edgecolor=GROUP_COLOURS[robot["group"] % len(GROUP_COLOURS)], zorder=6))
            ax.annotate(robot["id"], (robot["pose"][0], robot["pose"][1]), xytext=(6, 6), textcoords="offset points",
                        fontsize=8, zorder=6)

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
