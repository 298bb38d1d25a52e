"""The simulation commands of the CLI, run as a user would: ``python -m flatvpc.cli``."""

import json
import math
import platform
import re
import subprocess
import sys
import tomllib

import pytest

import flatvpc
from flatvpc.sim import scenario as S
from tests.sim.test_scenario import MALFORMED

SHIPPED = ["bench", "exp1", "exp2", "exp3", "table1-sim1", "table1-sim2", "table1-sim3"]
FIGURES = ["image_plane", "pixel_error", "commands", "cost", "floor_path"]
METRIC_KEYS = ["scenario", "controller", "steps", "rms_px", "max_px", "criterion_px",
               "rms_px_after_transient", "max_px_after_transient", "violations",
               "infeasible_steps", "solve_ms"]


def cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "flatvpc.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return repr(v)


def dumps(data: dict, prefix: str = "") -> str:
    """A minimal TOML writer for scenario tables (scalars, arrays, nested tables, arrays of
    tables)."""
    lines, tables = [], []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables.extend((k, x, "array") for x in v)  # type: ignore[arg-type]
        else:
            lines.append(f"{k} = {_value(v)}")
    out = "\n".join(lines) + "\n"
    for entry in tables:
        name = f"{prefix}{entry[0]}"
        head = f"[[{name}]]" if len(entry) == 3 else f"[{name}]"
        out += f"\n{head}\n" + dumps(entry[1], name + ".")
    return out


def short_exp1(tmp_path, duration_s: float = 3.0):
    text = S.shipped_text("exp1")
    assert "duration_s = 40.0" in text
    path = tmp_path / "short.toml"
    path.write_text(text.replace("duration_s = 40.0", f"duration_s = {duration_s}"))
    return path


def assert_one_line_error(res, *needles, prefix="flatvpc: error:"):
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(prefix), lines[0]
    for n in needles:
        assert n in lines[0], lines[0]


def test_dumps_round_trips_every_shipped_scenario():
    for name in SHIPPED:
        data = tomllib.loads(S.shipped_text(name))
        assert tomllib.loads(dumps(data)) == data


def test_scenarios_lists_the_shipped_names(tmp_path):
    res = cli("scenarios", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert [line.split()[0] for line in lines] == SHIPPED
    assert all(len(line.split(maxsplit=1)) == 2 for line in lines)  # each with its description


def test_scenario_show_prints_toml_that_loads_back_to_the_same_spec(tmp_path):
    res = cli("scenario", "show", "exp1", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    data = tomllib.loads(res.stdout)
    assert data["name"] == "exp1"
    assert S.build(data, "shown.toml").spec == S.load("exp1").spec
    (tmp_path / "shown.toml").write_text(res.stdout)
    assert S.load(tmp_path / "shown.toml").spec == S.load_shipped("exp1").spec


def test_scenario_show_unknown_name_is_a_user_error(tmp_path):
    assert_one_line_error(cli("scenario", "show", "nope", cwd=tmp_path), "nope")


def test_run_writes_metrics_log_and_figures(tmp_path):
    path = short_exp1(tmp_path)
    out = tmp_path / "out"
    res = cli("run", path, "--out", out, "--quiet", "--seed", 3, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    assert "exp1 (flat): criterion" in res.stdout
    m = json.loads((out / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in m, key
    assert m["scenario"] == "exp1" and m["controller"] == "flat" and m["steps"] == 30
    assert set(m["violations"]) == {"actuator", "rate", "image_bounds", "forbidden"}
    assert all(isinstance(v, int) and v >= 0 for v in m["violations"].values())
    assert set(m["solve_ms"]) == {"mean", "median", "p95", "max"}
    assert 0 < m["solve_ms"]["median"] <= m["solve_ms"]["p95"] <= m["solve_ms"]["max"]
    assert m["max_px"] >= m["max_px_after_transient"] >= 0
    assert m["rms_px"] <= m["max_px"] and m["criterion_px"] > 0
    rows = (out / "log.csv").read_text().splitlines()
    assert len(rows) == 1 + 30
    assert rows[0].startswith("k,t_s,")
    assert [r.split(",")[0] for r in rows[1:]] == [str(k) for k in range(30)]
    for name in FIGURES:
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert png.stat().st_size > 5000
    assert not list(out.glob("*.pdf"))
    # the seed is the one asked for: the run is reproduced in-process with seed 3
    from flatvpc.sim.runner import simulate

    log = simulate(S.load(path), seed=3)
    k5 = rows[6].split(",")
    assert float(k5[6]) == log.measured_px[5][0] and float(k5[7]) == log.measured_px[5][1]


def test_run_with_nonlinear_controller_and_default_out(tmp_path):
    # before: every run of a scenario went to flatvpc-runs/NAME, so a second run of it
    # (another controller, or the same again) was refused
    path = short_exp1(tmp_path, 2.0)
    for controller in ("nonlinear", None, "nonlinear"):
        res = cli("run", path, *(["--controller", controller] if controller else []), "--quiet",
                  cwd=tmp_path)
        assert res.returncode == 0, res.stderr
    folders = sorted(p.name for p in (tmp_path / "flatvpc-runs").iterdir())
    assert len(folders) == 3, folders
    by = {re.sub(r"-\d{8}-\d{6}(-\d+)?$", "", f): f for f in folders}
    assert set(by) == {"exp1-nonlinear", "exp1-flat"}
    m = json.loads((tmp_path / "flatvpc-runs" / by["exp1-nonlinear"] / "metrics.json").read_text())
    assert m["controller"] == "nonlinear" and m["steps"] == 20
    assert f"wrote flatvpc-runs/{folders[-1]}/metrics.json" in res.stdout
    # where the numbers came from: the seed, the step whose times these are, the code
    p = m["provenance"]
    assert p["seed"] == 1 and p["step"] in ("compiled", "pure Python")
    assert p["flatvpc"] == flatvpc.__version__ and p["python"] == platform.python_version()
    assert set(p) >= {"git_commit", "numba", "daqp", "cpu", "platform"}
    assert res.stdout.splitlines()[0].endswith(f" ms ({p['step']})")
    # the scenario that ran is kept whole beside the results
    assert (tmp_path / "flatvpc-runs" / folders[0] / "scenario.toml").read_text() == path.read_text()


def test_run_rejects_an_unknown_controller(tmp_path):
    res = cli("run", short_exp1(tmp_path), "--controller", "linear", "--quiet", cwd=tmp_path)
    # the registry decides (any registered model, the baselines included), not argparse
    assert_one_line_error(res, "--controller", "linear", prefix="flatvpc: error:")
    assert "ibvs" in res.stderr and "flat_feedback" in res.stderr


@pytest.mark.parametrize(("mutate", "needle"), [(m, n) for _, m, n in MALFORMED],
                         ids=[c for c, _, _ in MALFORMED])
def test_run_malformed_scenario_file_is_one_line_error(tmp_path, mutate, needle):
    data = tomllib.loads(S.shipped_text("exp1"))
    mutate(data)
    path = tmp_path / "bad.toml"
    path.write_text(dumps(data))
    res = cli("run", path, "--quiet", "--out", tmp_path / "out", cwd=tmp_path)
    assert_one_line_error(res, "bad.toml", needle)
    assert not (tmp_path / "out").exists()


def test_run_invalid_toml_is_one_line_error(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("name = 'x'\n[controller\nNp = 3\n")
    assert_one_line_error(cli("run", path, "--quiet", cwd=tmp_path), "broken.toml", "not valid TOML")


@pytest.mark.parametrize("name", ["missing.toml", "missing"])
def test_run_missing_file_is_one_line_error(tmp_path, name):
    assert_one_line_error(cli("run", tmp_path / name, "--quiet", cwd=tmp_path), name)


def test_run_infinite_duration_is_one_line_error(tmp_path):
    path = tmp_path / "inf.toml"
    path.write_text(S.shipped_text("exp1").replace("duration_s = 40.0", "duration_s = inf"))
    assert_one_line_error(cli("run", path, "--quiet", cwd=tmp_path), "duration_s")


def test_run_zero_step_duration_names_the_key(tmp_path):
    path = short_exp1(tmp_path, 0.01)
    assert_one_line_error(cli("run", path, "--quiet", cwd=tmp_path), "duration_s")
