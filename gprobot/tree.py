"""Programs as flat prefix arrays; populations as concatenated arrays.

A program is a ``uint8`` array of opcodes in prefix (Polish) order, e.g.
``(IFLTE FR FL TL TR)`` is ``[IFLTE, FR, FL, TL, TR]``.  Beside it lives a
``int32`` array of *spans*: ``span[i]`` is the number of nodes in the subtree
rooted at ``i``, so that subtree is ``codes[i : i + span[i]]``.  The compiled
interpreter uses spans to skip the branch of ``IFLTE`` it does not take.

Depth convention (Koza 1992, counting edges): a lone terminal has depth 0,
``(PROGN2 TL TR)`` has depth 1.  The ramp "depths 2..6" of ramped
half-and-half and the maximum depth 17 mean what they mean in Koza's and the
paper's runs.  (ECJ counts nodes instead, so its "17" is Koza's 16.)

Size = number of nodes.  Both are defined here once: :func:`size`,
:func:`depth`.

Nothing here recurses: trees of any depth parse, print and measure.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

# --- the primitive set (paper 3.1, 3.2; spec "Terminals", "Functions") -----
IFLTE, PROGN2, FL, FM, FR, BL, BM, BR, SS, EDG, MSD, TL, RHALT, TR = range(14)

NAMES = ("IFLTE", "PROGN2", "FL", "FM", "FR", "BL", "BM", "BR", "SS",
         "EDG", "MSD", "TL", "RHALT", "TR")
ARITY = np.array([4, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], dtype=np.int8)
OPCODE = {name: code for code, name in enumerate(NAMES)}
FUNCTIONS = (IFLTE, PROGN2)
TERMINALS = tuple(range(FL, TR + 1))
SENSOR_TERMINALS = (FL, FM, FR, BL, BM, BR, SS)
MOTOR_TERMINALS = (TL, RHALT, TR)
N_OPCODES = len(NAMES)


class ProgramSyntaxError(ValueError):
    """A malformed s-expression: carries the character position and the symbol."""

    def __init__(self, message: str, position: int, symbol: str = ""):
        self.position = position
        self.symbol = symbol
        super().__init__(f"{message} at position {position}" + (f" ({symbol!r})" if symbol else ""))


class InvalidProgramError(ValueError):
    """An opcode array that is not one complete tree."""


# --- measuring ------------------------------------------------------------
def spans(codes: np.ndarray) -> np.ndarray:
    """Subtree sizes of a prefix program (one backwards pass with a stack)."""
    codes = np.asarray(codes)
    n = len(codes)
    out = np.empty(n, dtype=np.int32)
    stack: list[int] = []
    for i in range(n - 1, -1, -1):
        op = int(codes[i])
        if not 0 <= op < N_OPCODES:
            raise InvalidProgramError(f"unknown opcode {op} at node {i}")
        a = int(ARITY[op])
        if len(stack) < a:
            raise InvalidProgramError(f"node {i} ({NAMES[op]}) is missing arguments")
        s = 1
        for _ in range(a):
            s += stack.pop()
        out[i] = s
        stack.append(s)
    if len(stack) != 1:
        raise InvalidProgramError(f"{len(stack)} trees where one was expected" if stack else "empty program")
    return out


def node_depths(codes: np.ndarray) -> np.ndarray:
    """Depth (edges from the root) of every node."""
    codes = np.asarray(codes)
    out = np.empty(len(codes), dtype=np.int32)
    pending: list[list[int]] = []   # [depth of children, children still to come]
    for i, op in enumerate(codes):
        d = pending[-1][0] if pending else 0
        out[i] = d
        if pending:
            pending[-1][1] -= 1
            if pending[-1][1] == 0:
                pending.pop()
        a = int(ARITY[int(op)])
        if a:
            pending.append([d + 1, a])
    return out


def size(codes: np.ndarray) -> int:
    """Number of nodes."""
    return int(len(codes))


def depth(codes: np.ndarray) -> int:
    """Longest root-to-leaf path in edges (Koza); a lone terminal has depth 0."""
    return int(node_depths(codes).max()) if len(codes) else 0


def validate(codes: np.ndarray) -> np.ndarray:
    """Return ``codes`` as a ``uint8`` array if it is exactly one tree, else raise."""
    arr = np.asarray(codes)
    if arr.ndim != 1:
        raise InvalidProgramError("a program is a 1-D opcode array")
    spans(arr)
    return arr.astype(np.uint8, copy=False)


# --- s-expressions --------------------------------------------------------
def _tokens(text: str):
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c.isspace():
            i += 1
        elif c in "()":
            yield c, i
            i += 1
        elif c == ";":                      # comment to end of line
            while i < n and text[i] != "\n":
                i += 1
        else:
            j = i
            while j < n and not text[j].isspace() and text[j] not in "();":
                j += 1
            yield text[i:j], i
            i = j


def parse(text: str) -> np.ndarray:
    """Parse an s-expression such as ``(IFLTE FR FL TL TR)`` into opcodes.

    Symbols are case-insensitive.  Raises :class:`ProgramSyntaxError` naming
    the position and the symbol on any error, arity errors included.
    """
    out: list[int] = []
    # each open list: [opcode or None, arguments seen, position of its "("]
    frames: list[list] = []
    done = False
    for tok, pos in _tokens(text):
        if done:
            raise ProgramSyntaxError("text after the end of the program", pos, tok)
        if tok == "(":
            if frames and frames[-1][0] is None:
                raise ProgramSyntaxError("a list cannot be the head of a list", pos, tok)
            frames.append([None, 0, pos])
            continue
        if tok == ")":
            if not frames:
                raise ProgramSyntaxError("unbalanced ')'", pos, tok)
            op, nargs, start = frames.pop()
            if op is None:
                raise ProgramSyntaxError("empty list", start, "()")
            if nargs != ARITY[op]:
                raise ProgramSyntaxError(f"{NAMES[op]} takes {ARITY[op]} arguments, got {nargs}", start, NAMES[op])
            if frames:
                frames[-1][1] += 1
            else:
                done = True
            continue
        name = tok.upper()
        if name not in OPCODE:
            raise ProgramSyntaxError("unknown symbol", pos, tok)
        op = OPCODE[name]
        if frames and frames[-1][0] is None:          # head of a list
            if ARITY[op] == 0:
                raise ProgramSyntaxError(f"terminal {name} cannot be called like a function", pos, tok)
            frames[-1][0] = op
            out.append(op)
            continue
        if ARITY[op] != 0:
            raise ProgramSyntaxError(f"function {name} must be written as ({name} ...)", pos, tok)
        out.append(op)
        if frames:
            frames[-1][1] += 1
        else:
            done = True
    if frames:
        raise ProgramSyntaxError("unbalanced '(': missing ')'", frames[-1][2], "(")
    if not out:
        raise ProgramSyntaxError("empty program", 0)
    return np.array(out, dtype=np.uint8)


def to_sexpr(codes: np.ndarray) -> str:
    """Print opcodes as an s-expression; ``parse(to_sexpr(p))`` equals ``p``."""
    parts: list[str] = []
    remaining: list[int] = []        # arguments still to print for each open list
    for op in np.asarray(codes):
        op = int(op)
        if parts and parts[-1] != "(":
            parts.append(" ")
        a = int(ARITY[op])
        if a:
            parts.append("(")
            parts.append(NAMES[op])
            remaining.append(a)
            continue
        parts.append(NAMES[op])
        while remaining:
            remaining[-1] -= 1
            if remaining[-1]:
                break
            remaining.pop()
            parts.append(")")
    return "".join(parts)


# --- a population as arrays ----------------------------------------------
@dataclass(frozen=True)
class Population:
    """Programs concatenated: program ``i`` is ``codes[offsets[i]:offsets[i+1]]``.

    ``spans`` is aligned with ``codes`` (subtree sizes within each program).
    """

    codes: np.ndarray     # uint8[total]
    spans: np.ndarray     # int32[total]
    offsets: np.ndarray   # int64[n + 1]

    @classmethod
    def from_programs(cls, programs: Iterable[np.ndarray]) -> "Population":
        progs = [validate(p) for p in programs]
        offsets = np.zeros(len(progs) + 1, dtype=np.int64)
        if progs:
            offsets[1:] = np.cumsum([len(p) for p in progs])
        codes = np.concatenate(progs).astype(np.uint8) if progs else np.zeros(0, np.uint8)
        sp = np.concatenate([spans(p) for p in progs]) if progs else np.zeros(0, np.int32)
        return cls(codes, sp.astype(np.int32), offsets)

    @classmethod
    def from_sexprs(cls, texts: Sequence[str]) -> "Population":
        return cls.from_programs(parse(t) for t in texts)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def program(self, i: int) -> np.ndarray:
        return self.codes[self.offsets[i]:self.offsets[i + 1]]

    def programs(self) -> list[np.ndarray]:
        return [self.program(i) for i in range(len(self))]

    def sexpr(self, i: int) -> str:
        return to_sexpr(self.program(i))

    def sizes(self) -> np.ndarray:
        return np.diff(self.offsets)

    def depths(self) -> np.ndarray:
        return np.array([depth(self.program(i)) for i in range(len(self))], dtype=np.int32)

    def subset(self, indices: Sequence[int]) -> "Population":
        return Population.from_programs(self.program(int(i)) for i in indices)
