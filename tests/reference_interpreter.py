"""A plain, recursive, pure-Python evaluator of programs: used ONLY by the tests.

It is written from the spec (``docs/conventions.md``, "Terminals" and
"Functions"), independently of the compiled ``gprobot.interpreter.execute``,
so that the two can be compared on random trees.  It is slow and recursive on
purpose (short and obviously right); it is not part of the package and nothing
in the package may call it.
"""
from __future__ import annotations

from gprobot import tree

EDG_M = 0.50
MSD_M = 0.70

# 1-based sonar numbers of each sensor terminal (spec table)
GROUPS = {
    "FL": (7, 8, 9, 10), "FM": (11, 12, 13, 14), "FR": (15, 16, 17, 18),
    "BL": (3, 4, 5, 6), "BM": (23, 24, 1, 2), "BR": (19, 20, 21, 22),
    "SS": tuple(range(1, 25)),
}
MOTOR = {"TL": (11, 12), "RHALT": (12, 13), "TR": (13, 14)}


def to_nested(codes):
    """Prefix opcodes -> nested tuples ``(name, child, ...)`` (recursive)."""
    codes = [int(c) for c in codes]

    def build(i):
        name = tree.NAMES[codes[i]]
        i += 1
        kids = []
        for _ in range(int(tree.ARITY[codes[i - 1]])):
            kid, i = build(i)
            kids.append(kid)
        return (name, *kids), i

    node, end = build(0)
    assert end == len(codes)
    return node


class Reference:
    """Evaluates a nested program; ``turn`` is the command in force (rad/s)."""

    def __init__(self, codes, turn_rate_rps):
        self.program = to_nested(codes)
        self.w = turn_rate_rps
        self.nodes = 0

    def step(self, sonar, turn):
        self.turn = turn
        self.nodes = 0
        self.sonar = [float(x) for x in sonar]
        self._eval(self.program)
        return self.turn, self.nodes

    def _s(self, k):             # 1-based sonar k
        return self.sonar[k - 1]

    def _eval(self, node):
        self.nodes += 1
        name = node[0]
        if name == "IFLTE":
            a = self._eval(node[1])
            b = self._eval(node[2])
            return self._eval(node[3]) if a <= b else self._eval(node[4])
        if name == "PROGN2":
            self._eval(node[1])
            return self._eval(node[2])
        if name in GROUPS:
            return min(self._s(k) for k in GROUPS[name])
        if name == "EDG":
            return EDG_M
        if name == "MSD":
            return MSD_M
        if name in MOTOR:
            self.turn = {"TL": self.w, "RHALT": 0.0, "TR": -self.w}[name]
            i, j = MOTOR[name]
            return (self._s(i) + self._s(j)) / 2.0
        raise ValueError(name)
