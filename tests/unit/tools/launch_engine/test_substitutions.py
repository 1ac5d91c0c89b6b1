"""``$(var ...)`` and ``$(env ...)``: parsing and performing, with their error messages."""

from __future__ import annotations

import pytest

from tools.launch_engine.substitutions import Env, Literal, Var, parse_text, perform


@pytest.mark.parametrize(
    ("text", "parts"),
    [
        ("plain", (Literal("plain"),)),
        ("", (Literal(""),)),
        ("$(var clip)", (Var("clip"),)),
        ("a/$(var x)/b", (Literal("a/"), Var("x"), Literal("/b"))),
        ("$(env HOME)", (Env("HOME", None),)),
        ("$(env RATE 120)", (Env("RATE", "120"),)),
        ("$(env GREETING hello world)", (Env("GREETING", "hello world"),)),
        ("$(env EMPTY '')", (Env("EMPTY", ""),)),
        ("$(var a)$(var b)", (Var("a"), Var("b"))),
        ("cost: $5 (cheap)", (Literal("cost: $5 (cheap)"),)),
    ],
)
def test_parse(text: str, parts: tuple[object, ...]) -> None:
    assert parse_text(text) == parts


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("$(var clip", "never closed"),
        ("$(find pkg)", r"unknown substitution '\$\(find pkg\)'"),
        ("$(var)", "must name one argument"),
        ("$(var a b)", "must name one argument"),
        ("$(env)", "must name a variable"),
        ("$(env 1X)", "must name a variable"),
        ("$(var $(var a))", "cannot be nested"),
    ],
)
def test_parse_errors(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_text(text)


def test_perform() -> None:
    text = parse_text("$(var root)/$(env SUB)/$(env MISSING fallback)")
    got = perform(text, variables={"root": "/data"}, environ={"SUB": "hdm05"})
    assert got == "/data/hdm05/fallback"


def test_perform_prefers_the_environment_over_the_default() -> None:
    text = parse_text("$(env RATE 30)")
    assert perform(text, variables={}, environ={"RATE": "120"}) == "120"
    assert perform(text, variables={}, environ={}) == "30"


def test_perform_undeclared_argument_lists_the_declared_ones() -> None:
    with pytest.raises(ValueError, match=r"\$\(var clp\) but no argument 'clp'.*declared: clip"):
        perform(parse_text("$(var clp)"), variables={"clip": "x"}, environ={})


def test_perform_unset_variable_suggests_a_default() -> None:
    with pytest.raises(ValueError, match=r"NOPE is not set; give a default as in \$\(env NOPE"):
        perform(parse_text("$(env NOPE)"), variables={}, environ={})
