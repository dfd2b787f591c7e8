"""Programs as prefix arrays: parse/print, errors, Koza's depth and size."""
from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings

from gprobot import tree
from gprobot.tree import ProgramSyntaxError
import strategies

programs = strategies.programs(max_leaves=80)


@settings(max_examples=300, deadline=None)
@given(programs)
def test_parse_print_round_trip(codes):
    text = tree.to_sexpr(codes)
    back = tree.parse(text)
    assert back.dtype == np.uint8 and np.array_equal(back, codes)
    assert tree.to_sexpr(back) == text
    # whitespace, case and comments do not matter
    messy = "  ; a comment\n" + text.lower().replace(" ", " \n\t ") + "  ; end"
    assert np.array_equal(tree.parse(messy), codes)


@settings(max_examples=200, deadline=None)
@given(programs)
def test_spans_and_depths_are_consistent(codes):
    sp = tree.spans(codes)
    nd = tree.node_depths(codes)
    assert sp[0] == len(codes)
    for i in range(len(codes)):
        sub = codes[i:i + sp[i]]
        assert np.array_equal(tree.spans(sub), sp[i:i + sp[i]])          # a subtree is a tree
        assert tree.depth(sub) == nd[i:i + sp[i]].max() - nd[i]
    # the compiled passes agree with a plain recursive walk
    ref_sp, ref_nd = _recursive_spans_and_depths(codes)
    assert np.array_equal(sp, ref_sp) and np.array_equal(nd, ref_nd)


def _recursive_spans_and_depths(codes):
    sp, nd = np.zeros(len(codes), int), np.zeros(len(codes), int)

    def walk(i, d):
        nd[i], j = d, i + 1
        for _ in range(tree.ARITY[codes[i]]):
            j = walk(j, d + 1)
        sp[i] = j - i
        return j

    assert walk(0, 0) == len(codes)
    return sp, nd


@pytest.mark.parametrize("text, size, depth", [
    ("TL", 1, 0),                                        # a lone terminal: depth 0 (Koza counts edges)
    ("(PROGN2 TL TR)", 3, 1),
    ("(IFLTE FR FL TL TR)", 5, 1),                       # the paper's best individual
    ("(PROGN2 TL (PROGN2 TR SS))", 5, 2),
    ("(PROGN2 (PROGN2 TR SS) TL)", 5, 2),
    ("(IFLTE FL FR (PROGN2 TL (IFLTE SS EDG MSD TR)) BM)", 11, 3),
])
def test_size_and_depth_hand_cases(text, size, depth):
    codes = tree.parse(text)
    assert tree.size(codes) == size and tree.depth(codes) == depth


def test_depth_table_koza_vs_ecj_vs_deap():
    # docs/gp.md: Koza and DEAP count edges, ECJ counts nodes (ECJ depth = Koza depth + 1)
    assert tree.depth(tree.parse("TL")) == 0
    assert tree.depth(tree.parse("(PROGN2 TL TR)")) == 1
    chain16 = "(PROGN2 TL " * 16 + "TR" + ")" * 16
    assert tree.depth(tree.parse(chain16)) == 16           # ECJ would call it 17


@pytest.mark.parametrize("text, position, symbol, words", [
    ("(FOO TL)", 1, "FOO", "unknown symbol"),
    ("(PROGN2 TL TX)", 11, "TX", "unknown symbol"),
    ("(PROGN2 TL", 0, "(", "unbalanced"),
    ("(PROGN2 TL (PROGN2 TL TR)", 0, "(", "unbalanced"),
    (")", 0, ")", "unbalanced"),
    ("(PROGN2 TL TR))", 14, ")", "after the end"),
    ("(PROGN2 TL)", 0, "PROGN2", "takes 2 arguments, got 1"),
    ("(IFLTE TL TR TL TR TL)", 0, "IFLTE", "takes 4 arguments, got 5"),
    ("(PROGN2 TL (IFLTE SS EDG MSD))", 11, "IFLTE", "takes 4 arguments, got 3"),
    ("(TL)", 1, "TL", "terminal"),
    ("PROGN2", 0, "PROGN2", "must be written"),
    ("(PROGN2 TL PROGN2)", 11, "PROGN2", "must be written"),
    ("TL TR", 3, "TR", "after the end"),
    ("(PROGN2 TL TR) x", 15, "x", "after the end"),
    ("()", 0, "()", "empty list"),
    ("((PROGN2 TL TR) TL)", 1, "(", "head of a list"),
    ("", 0, "", "empty program"),
    ("   ; only a comment\n", 0, "", "empty program"),
])
def test_malformed_programs_name_position_and_symbol(text, position, symbol, words):
    with pytest.raises(ProgramSyntaxError) as info:
        tree.parse(text)
    err = info.value
    assert (err.position, err.symbol) == (position, symbol)
    assert words in str(err) and f"position {position}" in str(err)
    assert isinstance(err, ValueError)


@pytest.mark.parametrize("bad, words", [
    ([tree.PROGN2, tree.TL], "node 0 (PROGN2) is missing arguments"),
    ([tree.TL, tree.TR], "2 trees where one was expected"),
    ([], "empty program"),
    ([99], "unknown opcode 99 at node 0"),
    ([tree.PROGN2, tree.TL, 300], "unknown opcode 300 at node 2"),
])
def test_invalid_opcode_arrays_are_refused_saying_why(bad, words):
    dtype = np.int64 if any(b > 255 for b in bad) else np.uint8
    with pytest.raises(tree.InvalidProgramError, match=re.escape(words)):
        tree.validate(np.array(bad, dtype=dtype))
    good = np.array([tree.TL], np.uint8)
    with pytest.raises(tree.InvalidProgramError, match=re.escape("program 1: " + words)):
        tree.population_of([good, np.array(bad, dtype=dtype), good])


def test_deep_chain_parses_prints_and_measures_without_recursion():
    text = "(PROGN2 TL " * 5000 + "TR" + ")" * 5000
    codes = tree.parse(text)
    assert tree.depth(codes) == 5000 and tree.size(codes) == 10001
    assert tree.to_sexpr(codes) == text
    assert tree.spans(codes)[0] == 10001


def test_population_arrays():
    texts = ["(IFLTE FR FL TL TR)", "SS", "(PROGN2 TL (PROGN2 TR SS))"]
    pop = tree.Population.from_sexprs(texts)
    assert len(pop) == 3 and [pop.sexpr(i) for i in range(3)] == texts
    assert pop.sizes().tolist() == [5, 1, 5] and pop.depths().tolist() == [1, 0, 2]
    assert pop.offsets.tolist() == [0, 5, 6, 11]
    fast = tree.population_of(pop.programs())
    for name in ("codes", "spans", "offsets"):
        assert np.array_equal(getattr(fast, name), getattr(pop, name))
    assert tree.program_depths(pop).tolist() == [1, 0, 2]
    assert pop.subset([2, 0]).sexpr(0) == texts[2]
