"""Fuzzing every command-line option and the allocation API (hypothesis): each input ends in a
clean error or a documented result, never a traceback, a NaN or a value outside the bounds."""

from __future__ import annotations

import contextlib
import io
import math
import re
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_bridge import cli as bridge_cli
from firmware_bridge.config import BridgeConfig
from rtalloc import AllocationBounds, AnalyticAllocator, QuadParams, SQPAllocator
from rtalloc import cli as rtalloc_cli
from rtalloc.core.inputs import MAX_ACCELERATION

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

#: Texts a user might type for a number: garbage, specials, extremes, ordinary values.
number_text = st.one_of(
    st.sampled_from(
        ["nan", "inf", "-inf", "1e12", "1e308", "-0", "0", "abc", "", "0x10", "1e-320"]
    ),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**20), 10**20).map(str),
)

#: Arguments each command needs besides the option under test.
BASE_ARGS = {
    ("rtalloc", "codegen"): ["--out", "x"],
    ("rtalloc", "allocate"): ["--tau", "1", "0", "0"],
    ("rtalloc", "campaign"): ["spec.toml", "--out", "x"],
    ("rtalloc", "pil"): ["--out", "x"],
    **{
        ("firmware-bridge", c): ["--connect", "udpin:127.0.0.1:0"] for c in ("run", "sitl", "check")
    },
}


def _numeric_options() -> list[tuple[str, str, str, object, int]]:
    """(tool, command, option, range) of every option of every command of both tools that has
    a ``type``: each must be a checked number (a plain ``float`` would take NaN and 1e308)."""
    import argparse

    out = []
    for tool, prog in (("rtalloc", rtalloc_cli), ("firmware-bridge", bridge_cli)):
        parser = prog.build_parser()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        for command, cp in sub.choices.items():
            for action in cp._actions:
                if action.type is None or not action.option_strings:
                    continue
                rng = getattr(action.type, "range", None)
                assert rng is not None, f"{tool} {command} {action.option_strings}: unchecked"
                n = action.nargs if isinstance(action.nargs, int) else 1
                out.append((tool, command, action.option_strings[-1], rng, n))
    return out


NUMERIC_OPTIONS = _numeric_options()
PARSERS = {"rtalloc": rtalloc_cli.build_parser(), "firmware-bridge": bridge_cli.build_parser()}


def test_the_fuzzed_options_are_every_numeric_option_of_every_command() -> None:
    seen = {(tool, command, opt) for tool, command, opt, _, _ in NUMERIC_OPTIONS}
    bridge = [("run", "--baud"), ("run", "--link-capacity"), ("check", "--link-capacity"),
              ("run", "--rate"), ("run", "--time-scale"), ("sitl", "--clock-rate")]  # fmt: skip
    for command, opt in bridge:
        assert ("firmware-bridge", command, opt) in seen, (command, opt)
    assert ("rtalloc", "run", "--rate") in seen
    assert len(seen) >= 30


#: What argparse takes for a negative number after an option (argparse's own rule).
NEGATIVE_NUMBER = re.compile(r"^-\d+$|^-\d*\.\d+$")


def _accepts(rng, text: str) -> float | int | None:
    """The test's own reading of a range: the value the option must take, or None (refused)."""
    lo, hi, lo_open, integer = rng
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        return None
    if not math.isfinite(value):
        return None
    if lo is not None and (value < lo or (lo_open and value == lo)):
        return None
    if hi is not None and value > hi:
        return None
    return value


def _near_limits(rng) -> list[str]:
    """Texts at, just inside and just outside each finite limit of a range."""
    out = []
    for limit in (rng[0], rng[1]):
        if limit is not None:
            for v in (
                limit,
                limit * (1 + 1e-9) + 1e-9,
                limit * (1 - 1e-9) - 1e-9,
                limit + 1,
                limit - 1,
            ):
                out.append(str(int(v)) if rng[3] else repr(float(v)))
    return out


@pytest.mark.parametrize(("tool", "command", "option", "rng", "nargs"), NUMERIC_OPTIONS,
                         ids=[f"{t} {c} {o}" for t, c, o, _, _ in NUMERIC_OPTIONS])  # fmt: skip
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=number_text)
def test_every_numeric_option_takes_its_range_and_refuses_the_rest(
    tool, command, option, rng, nargs, text
):
    parser = PARSERS[tool]
    dest = option.lstrip("-").replace("-", "_")
    for t in (text, *_near_limits(rng)):
        given = [f"{option}={t}"] if nargs == 1 else [option, *[t] * nargs]
        args = _parse(parser, [command, *BASE_ARGS.get((tool, command), []), *given])
        want = _accepts(rng, t)
        if nargs > 1 and t.startswith("-") and not NEGATIVE_NUMBER.match(t):
            want = None  # argparse reads "-1e-3" after an option as another option: refused
        if want is None:
            assert args is None, (option, t, "accepted, but outside its range")
        else:
            assert args is not None, (option, t, "refused, but inside its range")
            got = getattr(args, dest)
            if isinstance(got, list) and got and isinstance(got[0], list):
                got = got[-1]  # action="append": the last occurrence
            assert got == (want if nargs == 1 else [want] * nargs)


def _parse(parser, argv: list[str]):
    with contextlib.redirect_stderr(io.StringIO()):
        try:
            return parser.parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 2
            return None


@FUZZ
@given(tau=st.lists(number_text, min_size=3, max_size=3), yaw=number_text, dt=number_text)
def test_rtalloc_allocate_never_raises(tau, yaw, dt) -> None:
    argv = ["allocate", "--method", "analytic-saturated", "--tau", *tau, "--yaw", yaw,
            "--sample-time", dt]  # fmt: skip
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = rtalloc_cli.main(argv)
    assert code in (0, 2)
    if code == 0:
        assert "nan" not in out.getvalue().split("time [us]")[-1].lower()
    else:
        assert "error" in err.getvalue()


def test_bad_qp_back_end_is_one_line(capsys) -> None:
    assert rtalloc_cli.main(["allocate", "--tau", "1", "0", "0", "--qp", "bogus"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bogus" in err[0]


@pytest.mark.parametrize(
    "url", ["udpin:127.0.0.1:99999", "udpout:host", "tcp::5760", "bogus", "/dev/ttyNOPE0"]
)
def test_bridge_bad_connection_strings_are_one_line(url, capsys) -> None:
    code = bridge_cli.main(["sitl", "--connect", url, "--duration", "0.1"])
    assert code == 2
    assert capsys.readouterr().err.startswith("error:")


toml_values = st.one_of(
    st.booleans(), st.integers(-(10**6), 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=5), st.lists(st.integers(), max_size=2),
)  # fmt: skip


@FUZZ
@given(key=st.sampled_from([f for f in BridgeConfig.__dataclass_fields__]), value=toml_values)
def test_every_bridge_setting_is_validated(key, value) -> None:
    try:
        cfg = BridgeConfig(**{key: value})
    except ValueError as exc:
        assert key in str(exc)
        return
    got = getattr(cfg, key)
    assert type(got) in (int, float, bool, str)
    if isinstance(got, float):
        assert math.isfinite(got)


def test_bridge_toml_errors_name_the_key(tmp_path) -> None:
    for text, key in (('heartbeat_timeout = "3"', "heartbeat_timeout"), ('rate = "50"', "rate"),
                      ("hover_fraction = 5", "hover_fraction"),
                      ("allocation_fraction = 50", "allocation_fraction"),
                      ('land_on_exit = "no"', "land_on_exit"), ("bogus = 1", "bogus")):  # fmt: skip
        p = tmp_path / "c.toml"
        p.write_text(text + "\n")
        tomllib.loads(text)
        with pytest.raises(ValueError, match=key):
            BridgeConfig.from_toml(p)


P = QuadParams()
B = AllocationBounds.paper()
ALLOCATORS = [
    AnalyticAllocator(P, 0.0),
    AnalyticAllocator(P, 0.0, B, on_invalid="hold"),
    # Both SQP engines, free and fixed yaw.
    *(SQPAllocator(P, B, on_invalid="hold", engine=e) for e in ("python", "native")),
    *(SQPAllocator(P, B, yaw=0.05, on_invalid="hold", engine=e) for e in ("python", "native")),
    SQPAllocator(P, B, engine="native"),  # "raise": the same clean error from C's checks
]
any_float = st.floats(allow_nan=True, allow_infinity=True)


@FUZZ
@given(
    tau=st.lists(any_float, min_size=3, max_size=3),
    prev=st.lists(st.floats(-1.0, 25.0), min_size=4, max_size=4),
    which=st.integers(0, len(ALLOCATORS) - 1),
)
def test_allocators_give_a_bounded_finite_answer_or_a_clean_error(tau, prev, which) -> None:
    alloc = ALLOCATORS[which]
    try:
        r = alloc.allocate(tau, prev)
    except ValueError:
        assert alloc.on_invalid == "raise"
        assert not all(math.isfinite(v) and abs(v) <= MAX_ACCELERATION for v in tau)
        return
    assert np.all(np.isfinite(r.zeta))  # always, also for the safe fallback of invalid input
    if alloc.bounds is not None:
        assert alloc.bounds.contains(r.zeta, tol=1e-9)
    if r.status.value == "converged":
        assert math.isfinite(r.residual)


@pytest.mark.parametrize("bad", [[1j, 0, 0], ["a", "b", "c"], [object(), 1, 2], [[1], [2], [3]],
                                 [1, 2], None])  # fmt: skip
def test_non_real_or_misshapen_input_is_a_value_error(bad) -> None:
    for alloc in ALLOCATORS:
        with pytest.raises(ValueError):
            alloc.allocate(bad, [0, 0, 0, 6.0])


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        # The last waypoint at t = 1e12 s, no --duration: refused by the waypoint limits.
        (["simulate", "--waypoints", "{wp}"], "waypoint 2: t = 1e+12 s is more than 86400 s"),
        (["simulate", "--duration", "1e6"], "GiB"),  # within --duration's range: a 37 GiB log
        (["run", "--rate", "1e5", "--duration", "86400"], "GiB"),
    ],
)
def test_huge_flights_are_refused_in_one_line_before_anything_runs(argv, says, tmp_path, capsys):
    wp = tmp_path / "far.csv"
    wp.write_text("t,x,y,z\n0,0,0,0\n1e12,1,0,1\n")
    args = [a.format(wp=wp) for a in argv] + ["--out", str(tmp_path / "out")]
    assert rtalloc_cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and says in err[0], err


def test_a_baseline_allocator_needs_the_yaw_held() -> None:
    assert BridgeConfig(allocator="tilt-limited").allocator == "tilt-limited"
    with pytest.raises(ValueError, match=r"allocator.*yaw_mode"):
        BridgeConfig(allocator="tilt-limited", yaw_mode="free")
    with pytest.raises(ValueError, match="allocator"):
        BridgeConfig(allocator="pid")
    code = bridge_cli.main(["run", "--connect", "udpout:127.0.0.1:9", "--allocator", "nope"])
    assert code == 2


#: Waypoint values a file might hold: ordinary, huge, tiny, special (TOML and CSV alike).
waypoint_value = st.one_of(
    st.sampled_from([0.0, 1.0, -3.5, 1e6, 1e6 + 1, 1e300, -1e300, 1e-300, 86_400.0, 86_401.0]),
    st.floats(-1e9, 1e9, allow_nan=False),
)


def _waypoint_file(tmp, kind: str, rows: list[list[float]]) -> str:
    if kind == "csv":
        text = "t,x,y,z\n" + "".join(",".join(repr(v) for v in r) + "\n" for r in rows)
    else:
        text = "".join(
            f"[[waypoint]]\nt = {r[0]!r}\nposition = [{r[1]!r}, {r[2]!r}, {r[3]!r}]\n" for r in rows
        )
    path = tmp / f"path.{kind}"
    path.write_text(text.replace("inf", "1e999"))
    return str(path)


@settings(FUZZ, max_examples=25)
@given(
    kind=st.sampled_from(["csv", "toml"]),
    rows=st.lists(st.lists(waypoint_value, min_size=4, max_size=4), min_size=2, max_size=4),
)
def test_a_waypoint_file_flies_or_is_refused_in_one_line(tmp_path_factory, kind, rows) -> None:
    """Python loop and engine (``--engine python``): any waypoint file either flies a short
    simulation (exit 0, finite log) or is one line naming the waypoint and the limit (exit 2);
    never a traceback (1e300 m used to end in an IndexError in compute_metrics)."""
    tmp = tmp_path_factory.mktemp("wp")
    rows = sorted(rows, key=lambda r: r[0])
    path = _waypoint_file(tmp, kind, rows)
    err = io.StringIO()
    argv = ["simulate", "--waypoints", path, "--duration", "0.2", "--no-figures", "--quiet",
            "--engine", "python", "--scenario", "fixed-yaw", "--out", str(tmp / "out")]  # fmt: skip
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = rtalloc_cli.main(argv)
    text = err.getvalue().strip()
    assert "Traceback" not in text
    assert code in (0, 2), text
    if code == 2:
        assert len(text.splitlines()) == 1 and "waypoint" in text, text
