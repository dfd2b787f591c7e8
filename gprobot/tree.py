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

import numba
import numpy as np

# --- the primitive set (paper 3.1, 3.2; docs/conventions.md "Terminals", "Functions") --
IFLTE, PROGN2, FL, FM, FR, BL, BM, BR, SS, EDG, MSD, TL, RHALT, TR = range(14)

NAMES = ("IFLTE", "PROGN2", "FL", "FM", "FR", "BL", "BM", "BR", "SS",
         "EDG", "MSD", "TL", "RHALT", "TR")
ARITY = np.array([4, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], dtype=np.int8)
OPCODE = {name: code for code, name in enumerate(NAMES)}
FUNCTIONS = (IFLTE, PROGN2)
TERMINALS = tuple(range(FL, TR + 1))
N_OPCODES = len(NAMES)


class ProgramSyntaxError(ValueError):
    """A malformed s-expression: carries the character position and the symbol."""

    def __init__(self, message: str, position: int, symbol: str = ""):
        self.position = position
        self.symbol = symbol
        super().__init__(f"{message} at position {position}" + (f" ({symbol!r})" if symbol else ""))


class InvalidProgramError(ValueError):
    """An opcode array that is not one complete tree."""


# --- measuring (compiled passes: the one definition of spans and depths) -----
_ARITY64 = ARITY.astype(np.int64)
_OK, _BAD_OPCODE, _MISSING_ARGS, _EXTRA_TREES, _EMPTY = range(5)   # spans_kernel's verdicts


@numba.njit(cache=True, nogil=True)
def spans_kernel(codes, offsets, out):
    """Fill ``out`` with the subtree sizes of the programs ``codes[offsets[k]:offsets[k+1]]``.

    One backwards pass per program with an array stack.  Returns ``(verdict,
    program, node_or_count)``: verdict ``_OK`` when every program is exactly
    one tree, else why the first bad program is not (unknown opcode / missing
    arguments at a node, more than one tree (the count), empty).
    """
    stack = np.empty(len(codes) + 1, np.int64)
    for k in range(len(offsets) - 1):
        sp = 0
        for i in range(offsets[k + 1] - 1, offsets[k] - 1, -1):
            op = codes[i]
            if op >= N_OPCODES:
                return _BAD_OPCODE, k, i
            a = _ARITY64[op]
            if sp < a:
                return _MISSING_ARGS, k, i
            s = 1
            for _ in range(a):
                sp -= 1
                s += stack[sp]
            out[i] = s
            stack[sp] = s
            sp += 1
        if sp == 0:
            return _EMPTY, k, 0
        if sp != 1:
            return _EXTRA_TREES, k, sp
    return _OK, 0, 0


@numba.njit(cache=True, nogil=True)
def node_depths_kernel(codes):
    """Depth (edges) of every node of valid programs; a new program starts when the last is complete."""
    n = len(codes)
    out = np.empty(n, np.int32)
    dep = np.empty(n + 1, np.int64)      # per open function: depth of its children
    left = np.empty(n + 1, np.int64)     # per open function: children still to come
    sp = 0
    for i in range(n):
        d = dep[sp - 1] if sp > 0 else 0
        out[i] = d
        if sp > 0:
            left[sp - 1] -= 1
            if left[sp - 1] == 0:
                sp -= 1
        a = _ARITY64[codes[i]]
        if a > 0:
            dep[sp] = d + 1
            left[sp] = a
            sp += 1
    return out


def _as_codes(codes) -> np.ndarray:
    """``codes`` as a contiguous ``uint8`` 1-D array; raise on a wrong shape or an out-of-range opcode."""
    arr = np.asarray(codes)
    if arr.ndim != 1:
        raise InvalidProgramError("a program is a 1-D opcode array")
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise InvalidProgramError(f"opcodes must be integers, got {arr.dtype}")
    bad = np.flatnonzero((arr < 0) | (arr >= N_OPCODES)) if arr.size else ()
    if len(bad):
        raise InvalidProgramError(f"unknown opcode {int(arr[bad[-1]])} at node {int(bad[-1])}")
    return arr.astype(np.uint8)


def _raise_invalid(verdict: int, where: int, codes: np.ndarray, program: str = "") -> None:
    if verdict == _BAD_OPCODE:
        raise InvalidProgramError(f"{program}unknown opcode {int(codes[where])} at node {where}")
    if verdict == _MISSING_ARGS:
        raise InvalidProgramError(f"{program}node {where} ({NAMES[int(codes[where])]}) is missing arguments")
    if verdict == _EXTRA_TREES:
        raise InvalidProgramError(f"{program}{where} trees where one was expected")
    raise InvalidProgramError(f"{program}empty program")


def spans(codes: np.ndarray) -> np.ndarray:
    """Subtree sizes of one prefix program; raise :class:`InvalidProgramError` unless it is one tree."""
    arr = _as_codes(codes)
    out = np.empty(len(arr), np.int32)
    verdict, _, where = spans_kernel(arr, np.array([0, len(arr)], np.int64), out)
    if verdict != _OK:
        _raise_invalid(verdict, where, arr)
    return out


def node_depths(codes: np.ndarray) -> np.ndarray:
    """Depth (edges from the root) of every node of one program."""
    arr = validate(codes)
    return node_depths_kernel(arr)


def size(codes: np.ndarray) -> int:
    """Number of nodes."""
    return int(len(codes))


def depth(codes: np.ndarray) -> int:
    """Longest root-to-leaf path in edges (Koza); a lone terminal has depth 0."""
    return int(node_depths(codes).max()) if len(codes) else 0


def validate(codes: np.ndarray) -> np.ndarray:
    """Return ``codes`` as a ``uint8`` array if it is exactly one tree, else raise."""
    arr = _as_codes(codes)
    spans(arr)
    return arr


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
        return population_of(list(programs))

    @classmethod
    def from_sexprs(cls, texts: Sequence[str]) -> "Population":
        return population_of([parse(t) for t in texts])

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
        return program_depths(self)

    def subset(self, indices: Sequence[int]) -> "Population":
        return population_of([self.program(int(i)) for i in indices])


def population_of(programs: Sequence[np.ndarray]) -> Population:
    """A :class:`Population` from opcode arrays: validated, spans by one compiled pass."""
    progs = []
    for k, p in enumerate(programs):
        try:
            progs.append(_as_codes(p))
        except InvalidProgramError as exc:
            raise InvalidProgramError(f"program {k}: {exc}") from None
    offsets = np.zeros(len(progs) + 1, dtype=np.int64)
    if progs:
        offsets[1:] = np.cumsum([len(p) for p in progs])
        codes = np.concatenate(progs)
    else:
        codes = np.zeros(0, np.uint8)
    sp = np.empty(len(codes), np.int32)
    verdict, k, where = spans_kernel(codes, offsets, sp)
    if verdict != _OK:
        _raise_invalid(verdict, where - (offsets[k] if verdict in (_BAD_OPCODE, _MISSING_ARGS) else 0),
                       progs[k], f"program {k}: ")
    return Population(codes, sp, offsets)


def program_depths(population: Population) -> np.ndarray:
    """Koza depth of every program of a population."""
    if len(population) == 0:
        return np.zeros(0, np.int32)
    nd = node_depths_kernel(population.codes)
    return np.maximum.reduceat(nd, population.offsets[:-1]).astype(np.int32)
