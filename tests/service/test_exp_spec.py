"""Sweep files: expansion into points, validation up front, the TOML writer."""

import math
import tomllib
from pathlib import Path

import pytest
from exp_helpers import validate, write_files
from hypothesis import given, settings
from hypothesis import strategies as st

from service.experiments import SweepError, load_sweep
from service.experiments.spec import point_id
from service.experiments.tomlwrite import dumps, value


def load(tmp_path: Path, body: str, base: str | None = None):  # type: ignore[no-untyped-def]
    sweep = write_files(tmp_path, body) if base is None else write_files(tmp_path, body, base)
    return load_sweep(sweep, validate=validate)


HEAD = 'version = 1\nname = "t"\nbase = "base.toml"\n'


def test_grid_is_the_product_in_declared_order(tmp_path: Path) -> None:
    sw = load(
        tmp_path,
        HEAD + '[parameters]\n"controller.gain_1_s" = [4.0, 8.0]\n'
        '"limits.accel_max_rad_s2" = { start = 10.0, stop = 1000.0, num = 3, log = true }\n',
    )
    assert len(sw.points) == 6
    vals = [
        (p.values["controller.gain_1_s"], p.values["limits.accel_max_rad_s2"]) for p in sw.points
    ]
    assert [v[0] for v in vals] == [4.0, 4.0, 4.0, 8.0, 8.0, 8.0]
    assert [v[1] for v in vals[:3]] == pytest.approx([10.0, 100.0, 1000.0])
    p = sw.points[4]
    assert p.data["controller"]["gain_1_s"] == 8.0
    assert p.data["limits"]["accel_max_rad_s2"] == pytest.approx(100.0)
    assert [q.index for q in sw.points] == list(range(6))


def test_nested_tables_equal_quoted_paths(tmp_path: Path) -> None:
    a = load(tmp_path, HEAD + '[parameters]\n"controller.gain_1_s" = [4.0, 8.0]\n')
    b = load(tmp_path, HEAD + "[parameters.controller]\ngain_1_s = [4.0, 8.0]\n")
    assert [p.id for p in a.points] == [p.id for p in b.points]


def test_repeats_and_seeds(tmp_path: Path) -> None:
    base = 'version = 1\nname = "b"\nseed = 5\n'
    sw = load(tmp_path, HEAD + 'repeats = 3\n[parameters]\n"controller.gain_1_s" = [4.0]\n', base)
    assert [p.seed for p in sw.points] == [5, 6, 7]
    assert len({p.id for p in sw.points}) == 3
    sw = load(tmp_path, HEAD + 'seeds = [1, 9]\n[parameters]\n"controller.gain_1_s" = [4.0, 5.0]\n')
    assert [(p.values["controller.gain_1_s"], p.seed) for p in sw.points] == [
        (4.0, 1),
        (4.0, 9),
        (5.0, 1),
        (5.0, 9),
    ]
    sw = load(tmp_path, HEAD + "[parameters]\nseed = [3, 4]\n")
    assert [p.seed for p in sw.points] == [3, 4]


def test_random_samples_are_reproducible_and_in_range(tmp_path: Path) -> None:
    body = HEAD + (
        'mode = "random"\nsamples = 20\nsample_seed = 4\n[parameters]\n'
        '"controller.gain_1_s" = { low = 2.0, high = 40.0, log = true }\n'
        '"limits.n_sides" = { low = 8, high = 32, integer = true }\n'
        '"controller.solver" = ["osqp", "daqp"]\n'
    )
    a = load(tmp_path, body)
    b = load(tmp_path, body)
    assert [p.id for p in a.points] == [p.id for p in b.points]
    gains = [p.values["controller.gain_1_s"] for p in a.points]
    assert all(2.0 <= g <= 40.0 for g in gains) and len(set(gains)) == 20
    assert all(isinstance(p.values["limits.n_sides"], int) for p in a.points)
    assert {p.values["controller.solver"] for p in a.points} == {"osqp", "daqp"}
    c = load(tmp_path, body.replace("sample_seed = 4", "sample_seed = 5"))
    assert [p.id for p in c.points] != [p.id for p in a.points]


def test_point_id_is_content_hash_and_duplicates_collapse(tmp_path: Path) -> None:
    sw = load(tmp_path, HEAD + '[parameters]\n"controller.gain_1_s" = [4.0, 4.0, 6.0]\n')
    assert len(sw.points) == 2
    assert sw.points[0].id == point_id(sw.points[0].data)
    assert point_id({"a": 1, "b": {"c": 2}}) == point_id({"b": {"c": 2}, "a": 1})
    assert point_id({"a": 1}) != point_id({"a": 2})


def test_fixed_set_applies_to_every_point(tmp_path: Path) -> None:
    sw = load(tmp_path, HEAD + 'set = ["settle_s=0.25"]\n[parameters]\n"seed" = [1, 2]\n')
    assert all(p.data["settle_s"] == 0.25 for p in sw.points)


@pytest.mark.parametrize(
    ("body", "named"),
    [
        ('[parameters]\n"controller.gian_1_s" = [4.0]\n', "controller.gian_1_s"),
        ('[parameters]\n"controller.gain_1_s" = [4.0, 2000.0]\n', "controller.gain_1_s"),
        ('[parameters]\n"limits.n_sides" = [2]\n', "limits.n_sides"),
        ('[parameters]\n"controler.gain_1_s" = [4.0]\n', "controler"),
        (
            'mode = "random"\nsamples = 2\n[parameters]\n'
            '"controller.gain_1_s" = { low = 1.0, high = 5000.0 }\n',
            "controller.gain_1_s",
        ),
        ('[parameters]\n"controller.gain_1_s" = { low = 1.0, high = 5.0 }\n', "mode = 'random'"),
        ("repeats = 2\nseeds = [1]\n", "seeds or repeats"),
        (
            '[parameters]\n"limits.accel_max_rad_s2" = '
            "{ start = 0.0, stop = 1.0, num = 2, log = true }\n",
            "start",
        ),
        ('mode = "random"\n', "samples"),
        ('[parameters]\n"controller.gain_1_s" = { low = 5.0, high = 1.0 }\n', "low must be < high"),
    ],
)
def test_invalid_sweeps_fail_up_front_naming_the_field(
    tmp_path: Path, body: str, named: str
) -> None:
    with pytest.raises(SweepError) as info:
        load(tmp_path, HEAD + body)
    assert named in str(info.value)


def test_missing_base_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(SweepError, match="no such scenario file"):
        load_sweep(write_files(tmp_path, HEAD.replace("base.toml", "nope.toml")), validate=validate)
    with pytest.raises(SweepError, match="not valid TOML"):
        load_sweep(write_files(tmp_path, "version = = 1"), validate=validate)
    with pytest.raises(SweepError, match="no such sweep file"):
        load_sweep(tmp_path / "absent.toml", validate=validate)


def test_base_is_relative_to_the_sweep_file(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "scen.toml").write_text('version = 1\nname = "up"\nseed = 3\n')
    f = tmp_path / "sub" / "s.toml"
    f.write_text('version = 1\nname = "t"\nbase = "../scen.toml"\n')
    sw = load_sweep(f, validate=validate)
    assert sw.base_path == (tmp_path / "scen.toml").resolve()
    assert sw.points[0].data["name"] == "up" and sw.points[0].seed == 3


_scalar = (
    st.booleans()
    | st.integers(-(2**40), 2**40)
    | st.floats(allow_nan=False, allow_infinity=False, width=64)
    | st.text(max_size=12)
)
_key = st.text(
    alphabet=st.characters(codec="utf-8", exclude_categories=["Cs"]), min_size=1, max_size=8
)
_table = st.recursive(
    st.dictionaries(_key, _scalar | st.lists(_scalar, max_size=3), max_size=4),
    lambda inner: st.dictionaries(
        _key, inner | st.lists(inner, min_size=1, max_size=2), max_size=3
    ),
    max_leaves=12,
)


@settings(max_examples=150, deadline=None)
@given(_table)
def test_toml_writer_round_trips(data: dict) -> None:  # type: ignore[type-arg]
    text = dumps(data, "a header\nsecond line")
    back = tomllib.loads(text)

    def same(a: object, b: object) -> bool:
        if isinstance(a, float) and isinstance(b, float):
            return a == b or (math.isnan(a) and math.isnan(b))
        if isinstance(a, dict) and isinstance(b, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        if isinstance(a, list) and isinstance(b, list):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        return type(a) is type(b) and a == b

    assert same(data, back)


@settings(max_examples=100, deadline=None)
@given(_table | st.lists(_table, max_size=2) | _scalar)
def test_a_single_value_reads_back_as_a_set_item(v: object) -> None:
    # spec.override writes each varied value inline after "path="; --set parses it back.
    text = value(v)
    assert "\n[" not in text  # never a [table] header: the whole value is on the right side
    assert tomllib.loads(f"v = {text}")["v"] == v


def test_none_is_dropped_and_the_header_is_comments() -> None:
    text = dumps({"a": 1, "b": None, "t": {"x": None, "y": [1, None, 2]}}, "one\ntwo")
    assert text.startswith("# one\n# two\n")
    assert tomllib.loads(text) == {"a": 1, "t": {"y": [1, 2]}}
