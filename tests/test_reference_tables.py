"""Structure and consistency checks for the UD-VLA paper reference tables.

The CSVs under ``vla_bench/reference/`` (package data) come from
``../shared/reference/ud-vla-paper.tex`` (beside the repository) (UD-VLA, ICLR 2026 submission);
see ``vla_bench/reference/README.md``.  These tests check:

* each file has exactly the expected columns, with no duplicate rows;
* rates are fractions in [0, 1] and CALVIN average lengths are in [0, 5];
* the UD-VLA rows match the numbers the paper states in its results prose
  (the abstract gives no benchmark numbers, only "4x faster inference");
* the table's own arithmetic holds (average = mean of the suites, avg_len =
  sum of the k-in-a-row rates, speedup = tokens/s ratio), apart from an
  explicit list of rows where the paper's printed numbers disagree with each
  other.  We test that those rows really do disagree, so the list can't go
  stale.  The aim is to catch transcription slips, not to fix the paper.
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
import pytest

REF_DIR = Path(__file__).resolve().parents[1] / "vla_bench" / "reference"

CALVIN_COLUMNS = ["method", "split", "task1", "task2", "task3", "task4", "task5", "avg_len", "source"]
LIBERO_COLUMNS = ["method", "spatial", "object", "goal", "long", "average", "source"]
SIMPLER_COLUMNS = ["method", "spoon", "carrot", "block", "eggplant", "overall", "source"]
DECODING_COLUMNS = ["method", "tokens_per_s", "speedup", "avg_len", "avg_len_delta", "source"]

CALVIN_TASKS = ["task1", "task2", "task3", "task4", "task5"]
LIBERO_SUITES = ["spatial", "object", "goal", "long"]
SIMPLER_TASKS = ["spoon", "carrot", "block", "eggplant"]

ALLOWED_SPLITS = {"ABCD_D", "ABC_D", "D_D"}

# Table numbers follow the order of the captions in the .tex source
# (Table 1 = tab:method_components, 2 = tab:calvin_results, 3 = tab:libero,
#  4 = tab:simplerenv_bridge, 5 = tab:abl_attention, 6 = tab:abl_visual_cot,
#  7 = tab:abl_decode).
EXPECTED_SOURCE = {
    "calvin.csv": "ud-vla-paper Table 2",
    "libero.csv": "ud-vla-paper Table 3",
    "simpler.csv": "ud-vla-paper Table 4",
    "decoding.csv": "ud-vla-paper Table 7",
}

# --- Numbers the paper states in prose --------------------------------------
# Sec. 4.2 "Main Results in Simulation", CALVIN paragraph: "UD-VLA achieves an
# average success length of 4.64 on CALVIN ABCD->D benchmark".  Sec. 4.3 repeats
# 4.64 (hybrid attention paragraph and the JD3P paragraph).
PROSE_CALVIN_UDVLA_AVG_LEN = 4.64
# Sec. 4.2, LIBERO paragraph: "achieves an average success rate of 92.7% ...
# it attains 95.7% on the Object suite and 89.6% on the Long suite".
PROSE_LIBERO_UDVLA_AVERAGE = 0.927
PROSE_LIBERO_UDVLA_OBJECT = 0.957
PROSE_LIBERO_UDVLA_LONG = 0.896
# Sec. 4.2, SimplerEnv paragraph: "UD-VLA achieves an average success rate of
# 59.4%".  This CONTRADICTS Table 4, which prints 62.5% for UD-VLA Overall
# (and 62.5% is the mean of its four task rates); 59.4% is F1's Overall in the
# same table.  The CSV keeps the table value; see test_simpler_prose_discrepancy.
PROSE_SIMPLER_UDVLA_AVERAGE_STATED = 0.594
TABLE_SIMPLER_UDVLA_OVERALL = 0.625
# Sec. 4.2, SimplerEnv paragraph: "In the stack block task ... our approach
# achieves a 24.9% higher success rate than SpatialVLA".
PROSE_SIMPLER_BLOCK_MARGIN_OVER_SPATIALVLA = 0.249
# Sec. 4.3 "Effectiveness of JD3P": AR runs at "only 50.2 tokens per second and
# a limited average length of 4.18"; Jacobi "improves decoding speed 2x"; ID
# reaches "an average length of 4.35"; JD3P attains "4.64 and the 4.3x faster
# decoding speed".  The abstract and introduction round this to "4x faster".
PROSE_DECODING = {
    "AR": {"tokens_per_s": 50.2, "avg_len": 4.18},
    "Jacobi": {"speedup": 2.0},
    "ID": {"avg_len": 4.35},
    "JD3P": {"avg_len": 4.64, "speedup": 4.3},
}
ABSTRACT_SPEEDUP_CLAIM = 4  # abstract: "with 4x faster inference than autoregressive methods"

# --- Rows where the paper's printed numbers disagree with each other ---------
# CALVIN: avg_len should be the sum of the five k-in-a-row rates.
CALVIN_AVG_LEN_INCONSISTENT = {"ReconVLA", "UniVLA*"}  # 4.215 vs 4.23; 4.240 vs 4.26
# LIBERO: Average should be the mean of the four suites.
LIBERO_AVERAGE_INCONSISTENT = {"CoT-VLA", "MolmoAct"}  # 83.9 vs 81.1; 86.8 vs 86.6
# SimplerEnv: Overall should be the mean of the four tasks.
SIMPLER_OVERALL_INCONSISTENT = {"OpenVLA-OFT", "pi0", "pi0-FAST"}  # 15.6/27.1/32.1 vs 39.6/40.1/48.3
# Decoding: the printed delta for ID (+0.19) differs from 4.35 - 4.18 = 0.17.
DECODING_DELTA_INCONSISTENT = {"ID"}

# Tolerances: a printed number is rounded to its last digit, so half a unit of
# that digit, plus a little slack for floating point.
TOL_3DP = 0.0005 + 1e-9  # fractions printed to 0.001 (or percentages to 0.1%)
# avg_len is printed to 0.01 (+-0.005), and each of the five summed rates to 0.001.
TOL_AVG_LEN_SUM = 0.005 + 5 * 0.0005 + 1e-9
TOL_SPEEDUP = 0.05 + 1e-9  # speedup printed to 0.1


def _load(name: str) -> pd.DataFrame:
    path = REF_DIR / name
    assert path.is_file(), f"missing {path}"
    return pd.read_csv(path)


@pytest.fixture(scope="module")
def calvin() -> pd.DataFrame:
    return _load("calvin.csv")


@pytest.fixture(scope="module")
def libero() -> pd.DataFrame:
    return _load("libero.csv")


@pytest.fixture(scope="module")
def simpler() -> pd.DataFrame:
    return _load("simpler.csv")


@pytest.fixture(scope="module")
def decoding() -> pd.DataFrame:
    return _load("decoding.csv")


def _one(df: pd.DataFrame, method: str, **match) -> pd.Series:
    mask = df["method"] == method
    for col, val in match.items():
        mask &= df[col] == val
    rows = df[mask]
    assert len(rows) == 1, f"expected exactly one {method!r} row {match or ''}, got {len(rows)}"
    return rows.iloc[0]


def _assert_rates(df: pd.DataFrame, cols: list[str]) -> None:
    for col in cols:
        assert pd.api.types.is_numeric_dtype(df[col]), f"{col} is not numeric"
        vals = df[col].dropna()
        bad = vals[(vals < 0) | (vals > 1)]
        assert bad.empty, f"{col} has values outside [0, 1]: {bad.tolist()}"


# --------------------------------------------------------------------------- structure


@pytest.mark.parametrize(
    "name, columns",
    [
        ("calvin.csv", CALVIN_COLUMNS),
        ("libero.csv", LIBERO_COLUMNS),
        ("simpler.csv", SIMPLER_COLUMNS),
        ("decoding.csv", DECODING_COLUMNS),
    ],
)
def test_columns_and_source(name: str, columns: list[str]) -> None:
    df = _load(name)
    assert list(df.columns) == columns
    assert len(df) > 0
    assert df["method"].notna().all() and (df["method"].str.strip() == df["method"]).all()
    assert (df["source"] == EXPECTED_SOURCE[name]).all()
    # No LaTeX should have survived the transcription.
    for col in ("method", "source"):
        assert not df[col].str.contains(r"[\\$\{\}~]", regex=True).any(), f"LaTeX left in {name}:{col}"


def test_row_counts(calvin, libero, simpler, decoding) -> None:
    # Every method row printed in each table.
    assert len(calvin) == 10
    assert len(libero) == 10
    assert len(simpler) == 10
    assert len(decoding) == 4


def test_calvin_structure(calvin) -> None:
    assert not calvin.duplicated(["method", "split"]).any()
    assert set(calvin["split"]) <= ALLOWED_SPLITS
    # Table 2 only has ABCD->D rows.
    assert set(calvin["split"]) == {"ABCD_D"}
    _assert_rates(calvin, CALVIN_TASKS)
    assert calvin[CALVIN_TASKS + ["avg_len"]].notna().all().all()
    assert calvin["avg_len"].between(0, 5).all()
    # Succeeding at k+1 tasks in a row implies succeeding at k.
    for _, row in calvin.iterrows():
        rates = [row[c] for c in CALVIN_TASKS]
        assert rates == sorted(rates, reverse=True), f"{row['method']}: not non-increasing {rates}"


@pytest.mark.parametrize(
    "fixture, cols",
    [("libero", LIBERO_SUITES + ["average"]), ("simpler", SIMPLER_TASKS + ["overall"])],
)
def test_rate_tables_structure(request, fixture: str, cols: list[str]) -> None:
    df = request.getfixturevalue(fixture)
    assert not df.duplicated(["method"]).any()
    _assert_rates(df, cols)
    assert df[cols].notna().all().all()


def test_decoding_structure(decoding) -> None:
    assert not decoding.duplicated(["method"]).any()
    assert list(decoding["method"]) == ["AR", "Jacobi", "ID", "JD3P"]
    assert (decoding["tokens_per_s"] > 0).all()
    assert decoding["avg_len"].between(0, 5).all()
    ar = _one(decoding, "AR")
    assert ar["speedup"] == 1.0
    assert math.isnan(ar["avg_len_delta"])  # baseline row: no delta printed
    assert decoding.loc[decoding["method"] != "AR", "avg_len_delta"].notna().all()


def test_udvla_rows_present(calvin, libero, simpler) -> None:
    _one(calvin, "UD-VLA", split="ABCD_D")
    _one(libero, "UD-VLA")
    _one(simpler, "UD-VLA")


# --------------------------------------------------------------------------- prose values


def test_calvin_udvla_matches_prose(calvin) -> None:
    row = _one(calvin, "UD-VLA", split="ABCD_D")
    assert row["avg_len"] == pytest.approx(PROSE_CALVIN_UDVLA_AVG_LEN, abs=1e-9)
    # UD-VLA is the best row, as the prose says ("outperforming all baselines").
    assert row["avg_len"] == calvin["avg_len"].max()


def test_libero_udvla_matches_prose(libero) -> None:
    row = _one(libero, "UD-VLA")
    assert row["average"] == pytest.approx(PROSE_LIBERO_UDVLA_AVERAGE, abs=1e-9)
    assert row["object"] == pytest.approx(PROSE_LIBERO_UDVLA_OBJECT, abs=1e-9)
    assert row["long"] == pytest.approx(PROSE_LIBERO_UDVLA_LONG, abs=1e-9)


def test_simpler_udvla_matches_table(simpler) -> None:
    row = _one(simpler, "UD-VLA")
    assert row["overall"] == pytest.approx(TABLE_SIMPLER_UDVLA_OVERALL, abs=1e-9)
    margin = row["block"] - _one(simpler, "SpatialVLA")["block"]
    assert margin == pytest.approx(PROSE_SIMPLER_BLOCK_MARGIN_OVER_SPATIALVLA, abs=1e-9)


def test_simpler_prose_discrepancy(simpler) -> None:
    """The prose figure (59.4%) is F1's Overall, not UD-VLA's (62.5%).

    This records a known inconsistency in the paper.  If this test fails,
    either the CSV was "corrected" to the prose number (don't do that: the
    table value agrees with UD-VLA's per-task rates) or the paper changed.
    """
    udvla = _one(simpler, "UD-VLA")
    f1 = _one(simpler, "F1")
    assert udvla["overall"] != pytest.approx(PROSE_SIMPLER_UDVLA_AVERAGE_STATED, abs=1e-9)
    assert f1["overall"] == pytest.approx(PROSE_SIMPLER_UDVLA_AVERAGE_STATED, abs=1e-9)
    assert udvla[SIMPLER_TASKS].mean() == pytest.approx(udvla["overall"], abs=TOL_3DP)


def test_decoding_matches_prose(decoding) -> None:
    for method, expected in PROSE_DECODING.items():
        row = _one(decoding, method)
        for col, val in expected.items():
            assert row[col] == pytest.approx(val, abs=1e-9), f"{method}.{col}"
    # JD3P's decoding avg_len is the same 4.64 as the CALVIN main-table row.
    assert _one(decoding, "JD3P")["avg_len"] == pytest.approx(PROSE_CALVIN_UDVLA_AVG_LEN, abs=1e-9)
    assert math.floor(_one(decoding, "JD3P")["speedup"]) == ABSTRACT_SPEEDUP_CLAIM


# --------------------------------------------------------------------------- internal arithmetic


def _check_consistency(df, key, expected, tol, known_bad):
    ok, bad = [], []
    for _, row in df.iterrows():
        exp = expected(row)
        (ok if abs(row[key] - exp) <= tol else bad).append(row["method"])
    assert set(bad) == set(known_bad), (
        f"{key}: rows disagreeing with their own components {sorted(bad)}, "
        f"documented as disagreeing {sorted(known_bad)}"
    )


def test_calvin_avg_len_is_sum_of_rates(calvin) -> None:
    _check_consistency(
        calvin, "avg_len", lambda r: sum(r[c] for c in CALVIN_TASKS), TOL_AVG_LEN_SUM, CALVIN_AVG_LEN_INCONSISTENT
    )


def test_libero_average_is_mean(libero) -> None:
    _check_consistency(
        libero, "average", lambda r: r[LIBERO_SUITES].mean(), TOL_3DP + 1e-6, LIBERO_AVERAGE_INCONSISTENT
    )


def test_simpler_overall_is_mean(simpler) -> None:
    _check_consistency(
        simpler, "overall", lambda r: r[SIMPLER_TASKS].mean(), TOL_3DP + 1e-6, SIMPLER_OVERALL_INCONSISTENT
    )


def test_decoding_speedup_and_delta(decoding) -> None:
    ar = _one(decoding, "AR")
    # Speedup vs AR: 219.3 / 50.2 = 4.37, printed x4.3 (truncated rather than rounded),
    # so allow up to one unit of the last printed digit.
    for _, row in decoding.iterrows():
        ratio = row["tokens_per_s"] / ar["tokens_per_s"]
        assert abs(ratio - row["speedup"]) <= 2 * TOL_SPEEDUP, f"{row['method']}: {ratio:.3f} vs {row['speedup']}"
    rest = decoding[decoding["method"] != "AR"]
    _check_consistency(
        rest, "avg_len_delta", lambda r: r["avg_len"] - ar["avg_len"], 1e-6, DECODING_DELTA_INCONSISTENT
    )


# --------------------------------------------------------------------------- package data


def test_reference_csvs_are_found_through_the_package() -> None:
    from importlib import resources

    from vla_bench import report

    for name in EXPECTED_SOURCE:
        assert resources.files("vla_bench").joinpath("reference", name).is_file()
        assert report.reference_path(name).is_file()


def _copy_source(dst: Path) -> Path:
    """The checkout without the venv, git data and build outputs (the wheel is built from the copy, so the
    build never writes into the shared checkout)."""
    import shutil

    root = Path(__file__).resolve().parents[1]
    skip = {".venv", ".git", "build", "dist", "results", ".pytest_cache", "__pycache__", "benchmarks"}
    shutil.copytree(root, dst, ignore=lambda d, names: [n for n in names if n in skip or n.endswith(".egg-info")])
    return dst


@pytest.mark.slow
def test_a_wheel_ships_the_reference_csvs(tmp_path) -> None:
    """A non-editable install has the published rows: the wheel lists them, and an unpacked wheel on
    sys.path (nothing else of the checkout) finds them with importlib.resources."""
    import json
    import subprocess
    import sys
    import zipfile

    src = _copy_source(tmp_path / "src")
    out = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(src),
                    "-w", str(out)], check=True, capture_output=True, text=True, cwd=tmp_path)
    wheel = next(out.glob("vla_bench-*.whl"))
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for name in EXPECTED_SOURCE:
            assert f"vla_bench/reference/{name}" in names, sorted(n for n in names if "reference" in n)
        z.extractall(tmp_path / "site")
    code = ("import json; from importlib import resources; import vla_bench, vla_bench.report as r; "
            "names = %r; "
            "print(json.dumps([vla_bench.__file__] "
            "+ [resources.files('vla_bench').joinpath('reference', n).is_file() for n in names] "
            "+ [len(r.reference_frame(r.ReportLayout(tables=(), reference_csv='calvin.csv')))]))"
            % (sorted(EXPECTED_SOURCE),))
    site = tmp_path / "site"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                         env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    assert res.returncode == 0, res.stderr
    found = json.loads(res.stdout.strip().splitlines()[-1])
    assert found[0].startswith(str(site)), f"imported {found[0]}, not the unpacked wheel"
    assert found[1:-1] == [True] * len(EXPECTED_SOURCE) and found[-1] == 10
