"""Hypothesis strategies shared by the tests: random programs as prefix opcode arrays."""
from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from gprobot import tree

_terminals = st.sampled_from(tree.TERMINALS).map(lambda op: [op])


def _extend(children):
    return st.one_of(
        st.tuples(children, children, children, children).map(lambda t: [tree.IFLTE] + t[0] + t[1] + t[2] + t[3]),
        st.tuples(children, children).map(lambda t: [tree.PROGN2] + t[0] + t[1]))


def programs(max_leaves: int):
    """Random valid programs (uint8 opcode arrays) of at most ``max_leaves`` terminals."""
    return st.recursive(_terminals, _extend, max_leaves=max_leaves).map(lambda p: np.array(p, dtype=np.uint8))
