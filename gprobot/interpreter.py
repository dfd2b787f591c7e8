"""The one interpreter of gprobot programs.

:func:`execute` is the only function in the project that evaluates a tree.
The simulator's batched kernel, the single-robot simulator, the B21 bridge
and the gap diagnosis all call it, so a controller behaves the same wherever
it runs.  It is compiled with numba and not recursive: it walks the prefix
array with an explicit frame stack and skips the branch of ``IFLTE`` that is
not taken with the subtree spans (``tree.spans``).

Semantics (paper 3.1, 3.2; ``docs/conventions.md``, "Terminals", "Functions"):

* sensor terminals return the minimum of their four sonars, ``SS`` of all 24;
  ``EDG`` = 0.50 m, ``MSD`` = 0.70 m;
* ``TL`` / ``RHALT`` / ``TR`` set the rotation to +w / 0 / -w and return the
  mean of sonars 11+12 / 12+13 / 13+14;
* ``IFLTE a b c d`` evaluates a, then b, then exactly one of c (a <= b) or d;
* ``PROGN2 a b`` evaluates a then b and returns b;
* the command in force after one evaluation is the one set by the last motor
  terminal executed; if none ran, the previous command stays.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from . import tree
from .config import EDGING_DISTANCE_M, MIN_SAFE_DISTANCE_M, RobotConfig

EDG_M = EDGING_DISTANCE_M      # the value of the terminal EDG
MSD_M = MIN_SAFE_DISTANCE_M    # the value of the terminal MSD

_IFLTE, _PROGN2 = tree.IFLTE, tree.PROGN2
_FIRST_TERMINAL = tree.FL
_FL, _FM, _FR, _BL, _BM, _BR, _SS, _EDG, _MSD = (tree.FL, tree.FM, tree.FR, tree.BL, tree.BM, tree.BR,
                                                 tree.SS, tree.EDG, tree.MSD)
_TL, _RHALT, _TR = tree.TL, tree.RHALT, tree.TR
_N_OPCODES = tree.N_OPCODES


@numba.njit(cache=True, nogil=True)
def terminal_values(sonar, out):
    """Fill ``out[op]`` with the value of every terminal opcode for these 24 readings."""
    s = sonar
    out[_FL] = min(min(s[6], s[7]), min(s[8], s[9]))        # sonars 7..10
    out[_FM] = min(min(s[10], s[11]), min(s[12], s[13]))    # sonars 11..14
    out[_FR] = min(min(s[14], s[15]), min(s[16], s[17]))    # sonars 15..18
    out[_BL] = min(min(s[2], s[3]), min(s[4], s[5]))        # sonars 3..6
    out[_BM] = min(min(s[22], s[23]), min(s[0], s[1]))      # sonars 23, 24, 1, 2
    out[_BR] = min(min(s[18], s[19]), min(s[20], s[21]))    # sonars 19..22
    m = s[0]
    for i in range(1, 24):
        if s[i] < m:
            m = s[i]
    out[_SS] = m                                            # all 24
    out[_EDG] = EDG_M
    out[_MSD] = MSD_M
    out[_TL] = 0.5 * (s[10] + s[11])                        # mean of sonars 11, 12
    out[_RHALT] = 0.5 * (s[11] + s[12])                     # 12, 13
    out[_TR] = 0.5 * (s[12] + s[13])                        # 13, 14


@numba.njit(cache=True, nogil=True)
def execute(codes, spans, start, sonar, turn_rps, turn_rate_rps, frames, saved):
    """Evaluate the program at ``codes[start:]`` once, for one control period.

    ``sonar``: the 24 readings (m).  ``turn_rps``: the command in force before
    this period.  ``frames`` (int64) and ``saved`` (float64) are scratch arrays
    at least ``depth + 1`` long (the program's length always suffices).
    Returns ``(turn_rps, nodes_evaluated)``.
    """
    vals = np.empty(_N_OPCODES)
    terminal_values(sonar, vals)
    pc = start
    sp = 0
    nodes = 0
    turn = turn_rps
    while True:
        op = codes[pc]
        nodes += 1
        if op < _FIRST_TERMINAL:                 # a function: open a frame, enter child 1
            frames[sp] = pc << 2
            sp += 1
            pc += 1
            continue
        v = vals[op]
        if op == _TL:
            turn = turn_rate_rps
        elif op == _RHALT:
            turn = 0.0
        elif op == _TR:
            turn = -turn_rate_rps
        pc += 1
        # hand the value v up until some frame wants another child evaluated
        while True:
            if sp == 0:
                return turn, nodes
            f = frames[sp - 1]
            phase = f & 3
            node = f >> 2
            if codes[node] == _PROGN2:
                if phase == 0:
                    frames[sp - 1] = f + 1       # evaluate b next
                    break
                sp -= 1                          # return b's value
                continue
            # IFLTE
            if phase == 0:
                saved[sp - 1] = v                # a
                frames[sp - 1] = f + 1           # evaluate b next
                break
            if phase == 1:
                if saved[sp - 1] <= v:           # a <= b: evaluate c, later skip d
                    frames[sp - 1] = (node << 2) | 2
                else:                            # skip c, evaluate d
                    pc += spans[pc]
                    frames[sp - 1] = (node << 2) | 3
                break
            if phase == 2:                       # c done: skip d, return c's value
                pc += spans[pc]
            sp -= 1


@dataclass(frozen=True)
class Program:
    """One parsed controller: opcodes, spans and its own scratch space."""

    codes: np.ndarray
    spans: np.ndarray = field(repr=False)

    @classmethod
    def from_codes(cls, codes) -> "Program":
        codes = tree.validate(codes)
        return cls(np.ascontiguousarray(codes, dtype=np.uint8), tree.spans(codes))

    @classmethod
    def parse(cls, text: str) -> "Program":
        return cls.from_codes(tree.parse(text))

    @property
    def sexpr(self) -> str:
        return tree.to_sexpr(self.codes)

    @property
    def size(self) -> int:
        return tree.size(self.codes)

    @property
    def depth(self) -> int:
        return tree.depth(self.codes)


class Controller:
    """A program plus the command it has in force: call it once per control period.

    This is how the robot bridge and the single-robot simulator drive a tree;
    the batched simulator calls :func:`execute` directly inside its kernel.
    """

    def __init__(self, program: Program | str, turn_rate_rps: float = RobotConfig().turn_rate_rps):
        self.program = Program.parse(program) if isinstance(program, str) else program
        self.turn_rate_rps = float(turn_rate_rps)
        n = len(self.program.codes) + 1
        self._frames = np.zeros(n, dtype=np.int64)
        self._saved = np.zeros(n, dtype=np.float64)
        self.turn_rps = 0.0        # conventions: the command at the start of a case is 0

    def reset(self) -> None:
        self.turn_rps = 0.0

    def step(self, sonar) -> float:
        """Run the tree on 24 readings (m) and return the rotation command (rad/s)."""
        s = np.ascontiguousarray(sonar, dtype=np.float64)
        if s.shape != (24,):
            raise ValueError(f"expected 24 sonar readings, got shape {s.shape}")
        self.turn_rps, _ = execute(self.program.codes, self.program.spans, 0, s,
                                   self.turn_rps, self.turn_rate_rps, self._frames, self._saved)
        return self.turn_rps
