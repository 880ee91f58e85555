"""Fuzzing the rig, protocol and study files: the packaged files, edited by hypothesis.

Two kinds of edit: a value of some ``key = value`` line replaced by another
TOML literal (wrong types, nan, inf, huge, negative, empty arrays, tables),
which reaches the pydantic validators and the cross-field checks; and raw
text edits (characters inserted, deleted, lines cut), which reach the TOML
parser. Property: parsing returns a model or raises ConfigError (the
documented error of hicdev.config, a ValueError) whose message names the
file; nothing else escapes.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from hicdev.config import ConfigError, parse_rig
from hicdev.experiment.dyadic_protocol import is_dyadic, parse_dyadic
from hicdev.experiment.schema import parse_protocol
from hicdev.study.spec import parse_study

ROOT = Path(__file__).resolve().parents[1]
RIGS = sorted((ROOT / "rigs").glob("*.toml"))
PROTOCOLS = sorted((ROOT / "protocols").glob("*.toml"))
STUDIES = sorted((ROOT / "studies").glob("*.toml"))
_ASSIGN = re.compile(r"^(\s*[A-Za-z0-9_.\"-]+\s*=\s*)(.+?)\s*(#.*)?$")

literals = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "0", "-0.0", "-1", "1e308", "-1e308", "1e-320", "true", "false",
                     '""', '"x"', '"virtual:rig"', "[]", "[0]", "[1, 2]", "[[1, 2], [3, 4]]", "[-1.0, 1.0]",
                     "[1.0, -1.0]", "{}", "{ a = 1 }", "2147483648", "9223372036854775807", "127", "128",
                     "1979-05-27", '"static"', '"force"']),
    st.integers(-(2**63), 2**63 - 1).map(str),
    st.floats(allow_nan=False, allow_infinity=False).map(repr),
    st.text(alphabet=st.characters(blacklist_categories=["Cs", "Cc"]), max_size=10).map(
        lambda s: '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'),
)


def edit_values(text: str, edits: list[tuple[int, str]]) -> str:
    lines = text.splitlines()
    spots = [i for i, line in enumerate(lines) if _ASSIGN.match(line) and not line.lstrip().startswith("#")]
    for k, lit in edits:
        if not spots:
            break
        i = spots[k % len(spots)]
        m = _ASSIGN.match(lines[i])
        lines[i] = m.group(1) + lit
    return "\n".join(lines) + "\n"


def edit_text(text: str, edits: list[tuple[int, int, str]]) -> str:
    for pos, cut, ins in edits:
        pos %= len(text) + 1
        text = text[:pos] + ins + text[pos + cut:]
    return text


value_edits = st.lists(st.tuples(st.integers(0, 10_000), literals), min_size=1, max_size=3)
text_edits = st.lists(st.tuples(st.integers(0, 100_000), st.integers(0, 20), st.text(max_size=5)), min_size=1,
                      max_size=3)


def _parses_or_says_why(parse, text: str, source: str) -> None:
    try:
        parse(text, source)
    except ConfigError as exc:
        assert str(exc).startswith(source) or source in str(exc), str(exc)


@given(path=st.sampled_from(RIGS), edits=value_edits)
def test_rig_files_with_wrong_values(path, edits):
    _parses_or_says_why(parse_rig, edit_values(path.read_text(), edits), str(path))


@given(path=st.sampled_from(RIGS), edits=text_edits)
def test_rig_files_with_wrong_text(path, edits):
    _parses_or_says_why(parse_rig, edit_text(path.read_text(), edits), str(path))


def _protocol_parser(path: Path):
    """The wrist rig's dyadic protocols have their own parser (hicdev/experiment/dyadic_protocol.py)."""
    return parse_dyadic if is_dyadic(path.read_text()) else parse_protocol


@given(path=st.sampled_from(PROTOCOLS), edits=value_edits)
def test_protocol_files_with_wrong_values(path, edits):
    _parses_or_says_why(_protocol_parser(path), edit_values(path.read_text(), edits), str(path))


@given(path=st.sampled_from(PROTOCOLS), edits=text_edits)
def test_protocol_files_with_wrong_text(path, edits):
    _parses_or_says_why(_protocol_parser(path), edit_text(path.read_text(), edits), str(path))


@settings(max_examples=max(10, settings.default.max_examples // 3))  # each parse loads its rig and protocols
@given(path=st.sampled_from(STUDIES), edits=value_edits)
def test_study_files_with_wrong_values(path, edits):
    _parses_or_says_why(parse_study, edit_values(path.read_text(), edits), str(path))


@settings(max_examples=max(10, settings.default.max_examples // 3))
@given(path=st.sampled_from(STUDIES), edits=text_edits)
def test_study_files_with_wrong_text(path, edits):
    _parses_or_says_why(parse_study, edit_text(path.read_text(), edits), str(path))


# Found by fuzzing: a study whose rig or protocol path was wrong (rig = "0", rig = "", a protocol path
# with a stray character) failed with the rig's or protocol's own message only, naming neither the
# study file nor its field.
@pytest.mark.parametrize("old, new, field", [('rig = "../rigs/linear-axes-arm.toml"', 'rig = "0"', "study.rig"),
                                             ('rig = "../rigs/linear-axes-arm.toml"', 'rig = ""', "study.rig"),
                                             ('"../protocols/static_posture.toml"', '"0../protocols/static_posture.toml"',
                                              "protocols.static")])
def test_found_by_fuzzing_a_wrong_path_in_a_study_names_the_study_and_the_field(old, new, field):
    path = ROOT / "studies" / "chapter4_table42.toml"
    text = path.read_text()
    assert old in text
    with pytest.raises(ConfigError) as exc:
        parse_study(text.replace(old, new, 1), str(path))
    assert str(exc.value).startswith(f"{path}: {field}: "), str(exc.value)
