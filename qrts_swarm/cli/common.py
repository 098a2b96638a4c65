"""What every command family shares: the one-line error (exit code 2), reading a JSON file, checking an id."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click


def fail(message: str, code: int = 2) -> None:
    """One line on stderr, exit code 2 (the click convention for usage errors) unless told (1: the run failed)."""
    click.echo(f"qrts-swarm: error: {message}", err=True)
    sys.exit(code)


def read_json(path: str, flag: str, hint: str = "") -> Any:
    """The JSON file given to `flag`, or one line naming what is wrong with it."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        fail(f"{flag} {path}: no such file")
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        fail(f"{flag} {path}: not valid JSON ({exc}){hint}")
    except OSError as exc:  # a directory, no permission, ...
        fail(f"{flag} {path}: cannot be read ({exc.strerror or exc})")


def checked_id(value: str, what: str) -> str:
    """A run, agent or node id as the bus keys accept it, or one line naming what is wrong."""
    from qrts_swarm.bus import keys

    try:
        return keys.check_id(value, what)
    except keys.BadKey as exc:
        fail(str(exc))
    raise AssertionError("unreachable")
