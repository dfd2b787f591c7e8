"""Run logs, format version 1: write and read (``docs/runlog.md``).

One fitness case driven by one controller = one ``.jsonl`` file: a header
line, one step line per control period in which the controller ran, and an
end line.  The robot bridge, the B21 emulator and the simulator all write it
with :class:`RunLogWriter`; the gap diagnosis and the figures read it with
:func:`read_runlog` / :func:`read_runlogs`.

Writing is append-only and every line is flushed as soon as it is written
(the file is fsync'ed at the end line and at close), so a crash loses at most
the line being written.  Reading accepts a file whose last line is truncated
or that has no end line: the complete steps are kept, ``end["reason"]`` is
``"incomplete"``, ``complete`` is False and ``warnings`` says why.  Any other
malformed line raises :class:`gprobot.errors.UsageError` naming the file and
the line number.  Unknown keys are ignored (forward compatibility).

Precision *(choice)*: sonar readings, poses and ``t`` are written rounded to
1e-6 (a micrometre, a microsecond); ``cmd_turn`` / ``cmd_speed`` are written
exactly, so rotation sums computed from a log equal the writer's.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from . import config, outcome
from .errors import UsageError

FORMAT = "gprobot-runlog"
VERSION = 1
N_SONAR = 24
#: reasons a writer may give; "incomplete" is set only by a reader (spec): one list, in gprobot.outcome
END_REASONS, INCOMPLETE = outcome.END_REASONS, outcome.INCOMPLETE
POSE_SOURCES = ("odometry", "tracker")
_STEP_KEYS = frozenset({"t", "sonar", "bump", "cmd_turn", "cmd_speed", "odometry", "tracker", "end"})
_DIGITS = 6


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _finite(x: Any, what: str) -> float:
    v = float(x)
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {x!r}")
    return v


def make_header(controller_sexpr: str, env_name: str, env_file: str | os.PathLike | None,
                env_sha256: str | None, case: int, start_pose: Sequence[float],
                robot_cfg: config.RobotConfig, source: str,
                pose_sources: Sequence[str], created: str | None = None) -> dict:
    """Build a version-1 header (spec "Header") from a :class:`gprobot.config.RobotConfig`."""
    if not isinstance(robot_cfg, config.RobotConfig):
        raise TypeError(f"robot_cfg must be a RobotConfig, got {type(robot_cfg).__name__}")
    pose = [float(v) for v in start_pose]
    if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
        raise ValueError(f"start_pose must be 3 finite numbers [x, y, theta], got {start_pose!r}")
    sources = [str(s) for s in pose_sources]
    if not source or not isinstance(source, str):
        raise ValueError(f"source must be a non-empty string, got {source!r}")
    return {
        "format": FORMAT,
        "version": VERSION,
        "source": source,
        "created": created or _utc_now(),
        "controller": str(controller_sexpr),
        "environment": {"name": str(env_name),
                        "file": None if env_file is None else str(env_file),
                        "sha256": env_sha256},
        "case": int(case),
        "start_pose": pose,
        "control_period_s": float(robot_cfg.control_period_s),
        "time_limit_s": float(robot_cfg.time_limit_s),
        "robot": {
            "radius_m": float(robot_cfg.radius_m),
            "speed_mps": float(robot_cfg.speed_mps),
            "turn_rate_rps": float(robot_cfg.turn_rate_rps),
            "sonar_bearings_rad": [float(b) for b in config.sonar_bearings_rad()],
            "sonar_origin": robot_cfg.sonar_origin,
            "sonar_min_m": float(robot_cfg.sonar_offset_m),
            "sonar_max_m": float(robot_cfg.sonar_limit_m),
        },
        "pose_sources": sources,
    }


class RunLogWriter:
    """Append one case to a new ``.jsonl`` run log, one flushed line at a time.

    ``with RunLogWriter(path, header) as log: log.step(...); log.end(...)``.
    Refuses to overwrite an existing file; a place that cannot be written is a
    :class:`UsageError`.  Leaving the block without :meth:`end` leaves the file
    without an end line, which a reader reports as ``incomplete`` - the honest
    record of a case that did not finish.
    """

    def __init__(self, path: str | os.PathLike, header: Mapping[str, Any]):
        self.path = Path(path)
        _check_header(dict(header), self.path, write=True)
        self.header = dict(header)
        self._max_m = float(self.header["robot"]["sonar_max_m"])
        self._sources = tuple(self.header.get("pose_sources", ()))
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"cannot write run log {self.path}: cannot create directory "
                             f"{self.path.parent} ({exc.strerror or exc})") from None
        try:
            self._f = open(self.path, "x", encoding="utf-8")
        except FileExistsError:
            raise UsageError(f"run log {self.path} already exists; refusing to overwrite it") from None
        except OSError as exc:
            raise UsageError(f"cannot write run log {self.path}: {exc.strerror or exc}") from None
        self._ended = False
        self._closed = False
        self.steps = 0
        self._line(self.header)

    # -- lines ----------------------------------------------------------------
    def _line(self, obj: Mapping[str, Any]) -> None:
        if self._closed:
            raise ValueError(f"run log {self.path} is closed")
        text = json.dumps(obj, separators=(", ", ": "), allow_nan=False)
        self._f.write(text + "\n")
        self._f.flush()

    def _sonar(self, sonar: Sequence[Any]) -> list:
        if len(sonar) != N_SONAR:
            raise ValueError(f"expected {N_SONAR} sonar readings, got {len(sonar)}")
        out: list = []
        for v in sonar:
            if v is None:
                out.append(None)
                continue
            f = float(v)
            # no echo (the controller saw the maximum) is written as null (spec)
            out.append(None if not math.isfinite(f) or f >= self._max_m else round(f, _DIGITS))
        return out

    @staticmethod
    def _pose(p: Any, what: str) -> list | None:
        if p is None:
            return None
        vals = [float(v) for v in p]
        if len(vals) != 3:
            raise ValueError(f"{what} must be [x, y, theta], got {p!r}")
        if not all(math.isfinite(v) for v in vals):
            return None
        return [round(v, _DIGITS) for v in vals]

    def step(self, t: float, sonar: Sequence[Any], bump: bool, cmd_turn: float, cmd_speed: float,
             odometry: Sequence[float] | None = None, tracker: Sequence[float] | None = None,
             **extra: Any) -> None:
        """One control period in which the controller ran (spec "Step")."""
        if self._ended:
            raise ValueError(f"run log {self.path}: step after the end line")
        clash = _STEP_KEYS.intersection(extra)
        if clash:
            raise ValueError(f"extra step keys clash with the format: {sorted(clash)}")
        obj: dict[str, Any] = {
            "t": round(_finite(t, "t"), _DIGITS),
            "sonar": self._sonar(sonar),
            "bump": bool(bump),
            "cmd_turn": _finite(cmd_turn, "cmd_turn"),
            "cmd_speed": _finite(cmd_speed, "cmd_speed"),
        }
        for name, value in (("odometry", odometry), ("tracker", tracker)):
            if name in self._sources:
                obj[name] = self._pose(value, name)
            elif value is not None:
                raise ValueError(f"step has {name} but the header's pose_sources is {list(self._sources)}")
        obj.update(extra)
        self._line(obj)
        self.steps += 1

    def end(self, t: float, reason: str, survival_s: float, sonar: Sequence[Any] | None = None,
            detail: str | None = None, **extra: Any) -> None:
        """The end line (spec "End line"); fsyncs the file."""
        if self._ended:
            raise ValueError(f"run log {self.path}: end line written twice")
        if reason not in END_REASONS:
            raise ValueError(f"end reason must be one of {END_REASONS}, got {reason!r}")
        body: dict[str, Any] = {"t": round(_finite(t, "t"), _DIGITS), "reason": reason,
                                "survival_s": round(_finite(survival_s, "survival_s"), _DIGITS)}
        if sonar is not None:
            body["sonar"] = self._sonar(sonar)
        if detail is not None:
            body["detail"] = " ".join(str(detail).split())
        body.update(extra)
        self._line({"end": body})
        self._ended = True
        self._sync()

    @property
    def ended(self) -> bool:
        return self._ended

    def _sync(self) -> None:
        try:
            os.fsync(self._f.fileno())
        except OSError:  # e.g. a pipe or a filesystem without fsync: the flush already happened
            pass

    def close(self) -> None:
        """Fsync and close; safe to call twice."""
        if self._closed:
            return
        self._sync()
        self._f.close()
        self._closed = True

    def __enter__(self) -> "RunLogWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        f = getattr(self, "_f", None)
        if f is not None and not f.closed:
            f.close()


# --- reading ----------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RunLog:
    """One run log, as arrays (spec "Step"; units SI).

    ``sonar`` has no-echo readings (``null``) replaced by the header's
    ``sonar_max_m`` and flagged in ``sonar_null``; ``odometry`` / ``tracker``
    are ``float64[n, 3]`` with NaN rows where a step has no value, or ``None``
    when the header's ``pose_sources`` does not list that source.
    """

    path: Path
    header: dict
    t: np.ndarray
    sonar: np.ndarray
    sonar_null: np.ndarray
    bump: np.ndarray
    cmd_turn: np.ndarray
    cmd_speed: np.ndarray
    odometry: np.ndarray | None
    tracker: np.ndarray | None
    end: dict
    complete: bool
    warnings: tuple = field(default=())

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def controller(self) -> str:
        return self.header["controller"]

    @property
    def environment(self) -> dict:
        return self.header["environment"]

    @property
    def case(self) -> int:
        return self.header["case"]

    @property
    def start_pose(self) -> np.ndarray:
        return np.asarray(self.header["start_pose"], dtype=np.float64)

    @property
    def source(self) -> str:
        return self.header["source"]

    @property
    def reason(self) -> str:
        return self.end["reason"]

    @property
    def survival_s(self) -> float:
        return float(self.end["survival_s"])

    @property
    def sonar_max_m(self) -> float:
        return float(self.header["robot"]["sonar_max_m"])


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_header(h: Any, path: Path, write: bool = False) -> None:
    where = f"{path}" if write else f"{path}:1"

    def bad(msg: str) -> UsageError:
        return UsageError(f"run log {where}: bad header: {msg}")

    if not isinstance(h, dict):
        raise bad("not a JSON object")
    if h.get("format") != FORMAT:
        raise bad(f"format is {h.get('format')!r}, expected {FORMAT!r}")
    if h.get("version") != VERSION:
        raise bad(f"version {h.get('version')!r} is not supported (this reader knows {VERSION})")
    for key in ("source", "controller", "environment", "case", "start_pose", "control_period_s",
                "time_limit_s", "robot", "pose_sources"):
        if key not in h:
            raise bad(f"missing {key!r}")
    if not isinstance(h["environment"], dict) or "name" not in h["environment"]:
        raise bad("'environment' must be an object with a 'name'")
    sp = h["start_pose"]
    if not (isinstance(sp, list) and len(sp) == 3 and all(_is_num(v) for v in sp)):
        raise bad("'start_pose' must be [x, y, theta]")
    robot = h["robot"]
    if not isinstance(robot, dict):
        raise bad("'robot' must be an object")
    for key in ("radius_m", "speed_mps", "turn_rate_rps", "sonar_max_m"):
        if not _is_num(robot.get(key)):
            raise bad(f"robot.{key} must be a number")
    bearings = robot.get("sonar_bearings_rad")
    if bearings is not None and not (isinstance(bearings, list) and len(bearings) == N_SONAR
                                     and all(_is_num(b) for b in bearings)):
        raise bad(f"robot.sonar_bearings_rad must be {N_SONAR} numbers")
    ps = h["pose_sources"]
    if not (isinstance(ps, list) and all(isinstance(s, str) for s in ps)):
        raise bad("'pose_sources' must be a list of names")
    for key in ("control_period_s", "time_limit_s"):
        if not _is_num(h[key]):
            raise bad(f"{key!r} must be a number")
    bc = h.get("base_clock")              # optional: the base's report clock as measured (docs/runlog.md)
    if bc is not None and not (isinstance(bc, dict) and _is_num(bc.get("unit_s")) and bc["unit_s"] > 0):
        raise bad("'base_clock' must be an object with a positive 'unit_s' (seconds per timestamp tick)")


def _parse_step(obj: dict, where: str, sources: tuple) -> tuple:
    def bad(msg: str) -> UsageError:
        return UsageError(f"run log {where}: bad step: {msg}")

    t = obj.get("t")
    if not _is_num(t):
        raise bad("'t' must be a number")
    sonar = obj.get("sonar")
    if not (isinstance(sonar, list) and len(sonar) == N_SONAR
            and all(v is None or _is_num(v) for v in sonar)):
        raise bad(f"'sonar' must be {N_SONAR} numbers or nulls")
    if not isinstance(obj.get("bump"), bool):
        raise bad("'bump' must be true or false")
    for key in ("cmd_turn", "cmd_speed"):
        if not _is_num(obj.get(key)):
            raise bad(f"{key!r} must be a number")
    poses = []
    for name in POSE_SOURCES:
        p = obj.get(name)
        if p is not None and not (isinstance(p, list) and len(p) == 3 and all(_is_num(v) for v in p)):
            raise bad(f"{name!r} must be [x, y, theta] or null")
        poses.append(p if name in sources else None)
    return (float(t), sonar, obj["bump"], float(obj["cmd_turn"]), float(obj["cmd_speed"]), *poses)


def _parse_end(obj: dict, where: str) -> dict:
    end = obj["end"]
    if not isinstance(end, dict):
        raise UsageError(f"run log {where}: bad end line: 'end' must be an object")
    if end.get("reason") not in END_REASONS:
        raise UsageError(f"run log {where}: bad end line: reason {end.get('reason')!r} "
                         f"is not one of {', '.join(END_REASONS)}")
    for key in ("t", "survival_s"):
        if not _is_num(end.get(key)):
            raise UsageError(f"run log {where}: bad end line: {key!r} must be a number")
    s = end.get("sonar")
    if s is not None and not (isinstance(s, list) and len(s) == N_SONAR
                              and all(v is None or _is_num(v) for v in s)):
        raise UsageError(f"run log {where}: bad end line: 'sonar' must be {N_SONAR} numbers or nulls")
    return dict(end)


def read_runlog(path: str | os.PathLike) -> RunLog:
    """Read one run log; see the module docstring for what is accepted."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UsageError(f"cannot read run log {path}: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        # a truncation can split a multi-byte character only in the last line
        last_nl = data.rfind(b"\n")
        if exc.start <= last_nl:
            line_no = data[:exc.start].count(b"\n") + 1
            raise UsageError(f"run log {path}:{line_no}: not UTF-8") from None
        text = data[:last_nl + 1].decode("utf-8") + "\ufffd"
    lines = text.split("\n")
    trailing_newline = lines[-1] == ""
    if trailing_newline:
        lines.pop()
    if not lines:
        raise UsageError(f"run log {path}: empty file (no header line)")
    warnings: list[str] = []
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError:
        raise UsageError(f"run log {path}:1: header line is not JSON") from None
    _check_header(header, path)
    sources = tuple(s for s in header["pose_sources"] if s in POSE_SOURCES)
    max_m = float(header["robot"]["sonar_max_m"])

    steps: list[tuple] = []
    end: dict | None = None
    last = len(lines)
    for i in range(1, last):
        line_no = i + 1
        where = f"{path}:{line_no}"
        raw = lines[i]
        try:
            obj = json.loads(raw)
        except json.JSONDecodeError:
            if line_no == last and end is None:
                warnings.append(f"{path}:{line_no}: last line is truncated; it was dropped")
                break
            raise UsageError(f"run log {where}: not a JSON line") from None
        if not isinstance(obj, dict):
            raise UsageError(f"run log {where}: not a JSON object")
        if end is not None:
            raise UsageError(f"run log {where}: line after the end line")
        if "end" in obj:
            end = _parse_end(obj, where)
        else:
            steps.append(_parse_step(obj, where, sources))

    n = len(steps)
    t = np.array([s[0] for s in steps], dtype=np.float64)
    sonar = np.full((n, N_SONAR), max_m, dtype=np.float64)
    sonar_null = np.zeros((n, N_SONAR), dtype=bool)
    for k, s in enumerate(steps):
        for j, v in enumerate(s[1]):
            if v is None:
                sonar_null[k, j] = True
            else:
                sonar[k, j] = v
    bump = np.array([s[2] for s in steps], dtype=bool)
    cmd_turn = np.array([s[3] for s in steps], dtype=np.float64)
    cmd_speed = np.array([s[4] for s in steps], dtype=np.float64)
    poses: dict[str, np.ndarray | None] = {}
    for j, name in enumerate(POSE_SOURCES):
        if name not in sources:
            poses[name] = None
            continue
        arr = np.full((n, 3), np.nan, dtype=np.float64)
        for k, s in enumerate(steps):
            if s[5 + j] is not None:
                arr[k] = s[5 + j]
        poses[name] = arr
    complete = end is not None
    if end is None:
        if not warnings:
            warnings.append(f"{path}: no end line (the case did not finish)")
        t_last = float(t[-1]) if n else 0.0
        end = {"t": t_last, "reason": INCOMPLETE, "survival_s": t_last}
    return RunLog(path=path, header=header, t=t, sonar=sonar, sonar_null=sonar_null, bump=bump,
                  cmd_turn=cmd_turn, cmd_speed=cmd_speed, odometry=poses["odometry"],
                  tracker=poses["tracker"], end=end, complete=complete, warnings=tuple(warnings))


def read_runlogs(paths_or_dirs: str | os.PathLike | Iterable[str | os.PathLike]) -> list[RunLog]:
    """Read many logs: files as given, directories searched for ``*.jsonl`` (recursively).

    The result is sorted by path and has no duplicates, so it is the same on
    every machine.  A path that does not exist is a :class:`UsageError`.
    """
    if isinstance(paths_or_dirs, (str, os.PathLike)):
        paths_or_dirs = [paths_or_dirs]
    files: set[Path] = set()
    for p in paths_or_dirs:
        p = Path(p)
        if p.is_dir():
            files.update(q for q in p.rglob("*.jsonl") if q.is_file())
        elif p.is_file():
            files.add(p)
        else:
            raise UsageError(f"no run log or directory at {p}")
    return [read_runlog(f) for f in sorted(files, key=lambda q: str(q))]
