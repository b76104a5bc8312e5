"""The trajectory CSV fast path: the numbers of ``float()`` / ``np.loadtxt`` bit for bit, and
every file it does not accept read (or rejected) by the careful path exactly as before."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import treeloc.io.trajectory as tr
from treeloc.errors import InputError
from treeloc.io._table_kernels import OK, UNSUPPORTED, parse_table

SEED = 20261218


def _parse(text: str, n_fields: int, delimiter: str = ",") -> np.ndarray | None:
    body = text.encode()
    return tr._fast_table(body, 0, delimiter, n_fields)


def _tokens(rng: np.random.Generator, n: int) -> list[str]:
    """Numbers written as trajectories and spreadsheets write them, and awkward ones."""
    mag = 10.0 ** rng.uniform(-12, 12, n)
    v = rng.choice([-1.0, 1.0], n) * mag * rng.uniform(1, 10, n)
    out = []
    for k, x in enumerate(v):
        f = k % 8
        if f == 0:
            out.append(repr(float(x)))
        elif f == 1:
            out.append(f"{x:.17g}")
        elif f == 2:
            out.append(f"{x:.15g}")
        elif f == 3:
            out.append(f"{x:.6f}")
        elif f == 4:
            out.append(f"{x:.20e}")
        elif f == 5:
            out.append(f"{x:.25f}")  # more than 18 significant digits
        elif f == 6:
            out.append(f"{x:.3E}")
        else:  # 17 digits near UTM magnitudes and times, as the simulator writes them
            out.append(f"{rng.uniform(1e5, 1e7):.17g}")
    return out


def test_random_numbers_are_those_of_float() -> None:
    print("seed", SEED)
    rng = np.random.default_rng(SEED)
    tokens = _tokens(rng, 40_000)
    text = "\n".join(",".join(tokens[i : i + 8]) for i in range(0, len(tokens), 8)) + "\n"
    got = _parse(text, 8)
    assert got is not None
    want = np.array([float(t) for t in tokens]).reshape(-1, 8)
    assert np.array_equal(got.view(np.int64), want.view(np.int64))  # bit for bit, signs too


#: awkward numbers: signs, zeros, no integer or no fraction digits, more than 18 digits, exponents
#: beyond +-22, the ends of the double range, a midpoint (ties to even) and just above it
AWKWARD = """
0 -0 +0.0 -0.000 1 +1 -1. .5 -.5 1e5 1E-5 1.e3 007 0.1 0.30000000000000004 9007199254740993
9007199254740992.5 123456789012345678901234567890 0.000000000000000000000000001234 1e-400
4.9e-324 1.7976931348623157e308 1e309 2.2250738585072011e-308 568372.46814078582
428320.59700000001 -0.0054329894714060913 8.5e-7 123456789012345678e-22 999999999999999999e-5
1.00000000000000011102230246251565404236316680908203125
1.00000000000000011102230246251565404236316680908203126
""".split()


@pytest.mark.parametrize("token", AWKWARD)
def test_awkward_numbers(token: str) -> None:
    got = _parse(f"{token},1\n", 2)
    assert got is not None
    want = float(token)
    assert got[0, 0] == want or (np.isnan(want) and np.isnan(got[0, 0]))
    assert np.signbit(got[0, 0]) == np.signbit(want)


@pytest.mark.parametrize(
    "text",
    [
        "",  # nothing
        "1,2\n\n3,4\n",  # a blank line
        "1,2\n3,4\n\n",  # two line ends at the end
        "1, 2\n",  # white space
        "1,2,\n",  # an empty field
        "1,2,3\n",  # a field too many
        "1\n",  # a field too few
        "nan,1\n",
        "inf,1\n",
        '"1",2\n',
        "1,2 # comment\n",
        "1e,2\n",
        "-,2\n",
        ".,2\n",
        "1_000,2\n",
        "1,2\r\n",
        "1;2\n",
    ],
)
def test_what_it_does_not_accept_goes_to_the_careful_parser(text: str) -> None:
    status, _, _ = parse_table(np.frombuffer(text.encode(), np.uint8), ord(","), 2)
    assert status == UNSUPPORTED


def test_last_line_without_line_end() -> None:
    status, values, todo = parse_table(np.frombuffer(b"1,2\n3,4", np.uint8), ord(","), 2)
    assert status == OK and todo.shape == (0, 3)
    assert values.tolist() == [[1.0, 2.0], [3.0, 4.0]]


def _careful(path: Path) -> tr.Trajectory | InputError:
    """read_trajectory without the fast paths (CSV and TUM)."""
    fast = tr._fast_csv, tr._fast_tum
    tr._fast_csv = tr._fast_tum = lambda *a: None  # type: ignore[assignment]
    try:
        return tr.read_trajectory(path)
    except InputError as exc:
        return exc
    finally:
        tr._fast_csv, tr._fast_tum = fast  # type: ignore[assignment]


def _either(path: Path) -> tr.Trajectory | InputError:
    try:
        return tr.read_trajectory(path)
    except InputError as exc:
        return exc


TUM = (
    "10.0 1.5 2.5 0.25 0 0.1 0.2 0.9\n"
    "10.1 1.6 2.6 0.26 0.01 0.1 0.2 0.9\n"
    "10.2 1.7 2.7 0.2 0 0.1 0.3 0.9\n"
)
BODY = "10.0,1.5,2.5,0.25,0.001,-0.002,1.25\n10.1,1.6,2.6,0.26,0.001,-0.002,1.30\n"
HEADER = "time,x,y,z,roll,pitch,yaw\n"


@pytest.mark.parametrize(
    "content",
    [
        HEADER + BODY,
        "\ufeff" + HEADER + BODY,  # byte-order mark
        (HEADER + BODY).replace("\n", "\r\n"),
        HEADER.replace(",", ";") + BODY.replace(",", ";"),
        HEADER.replace(",", "\t") + BODY.replace(",", "\t"),
        '"Time","X","Y","Z","Roll","Pitch","Yaw"\n' + BODY,
        "yaw,time,x,y\n1.0,10.0,1.0,2.0\n1.1,10.1,1.1,2.1\n",
        "time,x,y,qx,qy,qz,qw\n10,1,2,0,0,0,1\n11,1,2,0,0,0.1,1\n",
        "# a comment\n" + HEADER + BODY,
        "\n" + HEADER + BODY,
        HEADER + BODY + "\n\n",
        HEADER + BODY.replace("0.25", " 0.25"),
        HEADER + BODY.replace("0.25", "nan"),
        HEADER + BODY.replace("10.1", "10.0"),  # duplicated time
        HEADER + BODY.replace(",1.30", ""),  # a field short
        HEADER + BODY.replace("0.25", "abc"),
        HEADER + BODY.split("\n")[0] + "\n",  # one pose
        HEADER,  # no pose
        "time,x,y,z\n10,1,2,3\n11,1,2,3\n",  # no yaw
        "time,x,x,yaw\n10,1,2,3\n11,1,2,3\n",  # a name twice
        "1 2 3 4 0 0 0 1\n2 2 3 4 0 0 0 1\n",  # TUM
        TUM,
        "# timestamp tx ty tz qx qy qz qw\n# from a SLAM tool\n" + TUM,
        TUM.replace(" ", "\t"),
        TUM.replace(" ", ","),
        TUM.replace("\n", "\r\n"),
        TUM + "\n",
        TUM.replace(" 0.1 ", "  0.1 "),  # two spaces: the careful path
        TUM.replace("\n", " \n"),  # trailing spaces
        TUM.split("\n")[0] + "\n# a comment between poses\n" + TUM.split("\n", 1)[1],
        TUM.replace("0.9 0.1", "nan 0.1"),
        TUM.replace("10.1 ", "10.0 "),  # duplicated time
        TUM.replace("0 0.1 0.2 0.9", "0 0 0 0"),  # a zero quaternion
        TUM.replace(" 0.9\n", "\n", 1),  # seven numbers on a line
        "1 2 3 4 0 0 0\n2 2 3 4 0 0 0\n",  # seven numbers everywhere
    ],
)
def test_same_trajectory_or_error_as_the_careful_path(tmp_path: Path, content: str) -> None:
    p = tmp_path / "trajectory.csv"
    p.write_bytes(content.encode("utf-8"))
    got, want = _either(p), _careful(p)
    if isinstance(want, InputError):
        assert isinstance(got, InputError) and str(got) == str(want)
    else:
        assert isinstance(got, tr.Trajectory)
        for k in ("time", "xyz", "rpy"):
            assert np.array_equal(getattr(got, k), getattr(want, k))


def test_not_utf8_body_is_the_careful_paths_error(tmp_path: Path) -> None:
    p = tmp_path / "trajectory.csv"
    p.write_bytes((HEADER + BODY).encode() + b"\xff\xfe,1,2\n")
    got = _either(p)
    assert isinstance(got, InputError) and "not a text (UTF-8)" in str(got)


def test_quaternions_give_scipys_zyx_angles() -> None:
    """Roll, pitch and yaw from quaternions in closed form: scipy's ``as_euler("ZYX")`` (yaw
    unwrapped), quaternions of any norm and sign, pitch up to 80 degrees."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(SEED)
    rpy = np.column_stack(
        [rng.uniform(-np.pi, np.pi, 5000), rng.uniform(-1.4, 1.4, 5000), rng.uniform(-20, 20, 5000)]
    )
    quat = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_quat()
    quat *= rng.choice([-1.0, 1.0], (5000, 1)) * rng.uniform(0.1, 10.0, (5000, 1))
    want = Rotation.from_quat(quat).as_euler("ZYX")[:, ::-1]
    got = tr.rpy_from_quaternions(quat)
    np.testing.assert_allclose(got[:, :2], want[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[:, 2], np.unwrap(want[:, 2]), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("content", "fast"),
    [
        (TUM, True),
        ("# timestamp tx ty tz qx qy qz qw\n" + TUM, True),
        (TUM.replace(" ", "\t"), True),
        (TUM.replace(" 0.1 ", "  0.1 "), False),
        (TUM.replace("\n", " \n"), False),
    ],
)
def test_plain_tum_files_take_the_fast_path(tmp_path: Path, content: str, fast: bool) -> None:
    p = tmp_path / "trajectory.txt"
    p.write_bytes(content.encode())
    got = tr._fast_tum(p, p.read_bytes(), np.zeros(3))
    assert (got is not None) == fast
