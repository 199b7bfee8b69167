"""The study's runs in parallel: a process pool and a Dask cluster give the serial tables.

One scenario, two fixes that share a plan (baseline, kalman), the realistic plant, two seeds: one
plan and four simulations per study (~15 s serial here).  Every number of the table and of every
run is compared exactly, except wall and CPU times.
"""

import json
import sys

import pytest

from magman_drake import cli
from magman_drake.study import parallel
from magman_drake import study
from magman_drake.trajectory import jsonable

SCEN, FIXES, SEEDS, PLANTS = "thesis_simple_force", ["baseline", "kalman"], 2, ("realistic",)
TIMING = {"wall_time_s", "sim_wall_time_s", "solve_times_s", "solve_cpu_s", "plan_wall_time_s", "cached"}


def _numbers(rows):
    """Rows as JSON values (exact float round trip) without the timing fields."""
    return [{k: v for k, v in r.items() if k not in TIMING and not k.startswith("mpc_")}
            for r in json.loads(json.dumps(jsonable(rows)))]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    return study.run_study([SCEN], FIXES, SEEDS, tmp_path_factory.mktemp("serial"), plants=PLANTS, workers=1)


def test_serial_result_shape(serial):
    assert [(r["fix"], r["plant"]) for r in serial.summary] == [("baseline", "realistic"), ("kalman", "realistic")]
    assert [(r["fix"], r["seed"]) for r in serial.runs] == [("baseline", 0), ("baseline", 1), ("kalman", 0),
                                                            ("kalman", 1)]
    # different seeds are different runs
    assert serial.runs[0]["rms_error_m"] != serial.runs[1]["rms_error_m"]


def test_cli_workers_2_gives_the_serial_table(serial, tmp_path, capsys):
    """`magman study --workers 2` (a spawn process pool, plans made in the workers) == workers 1."""
    rows = tmp_path / "rows.json"
    rc = cli.main(["study", "--scenarios", SCEN, "--fixes", *FIXES, "--seeds", str(SEEDS), "--workers", "2",
                   "--out", str(tmp_path / "out"), "--json", str(rows)])
    assert rc == 0
    err = capsys.readouterr().err
    # the progress counter over completed runs: 1 plan + 2 fixes x (nominal 1 + realistic 2) runs
    assert "study: 7/7 done" in err
    summary = [r for r in json.loads(rows.read_text()) if r["plant"] == "realistic"]
    assert _numbers(summary) == _numbers(serial.summary)
    doc = json.loads((tmp_path / "out" / "study.json").read_text())
    assert _numbers([r for r in doc["runs"] if r["plant"] == "realistic"]) == _numbers(serial.runs)


def test_dask_local_cluster_gives_the_serial_table(serial, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as lc, distributed.Client(lc) as client:
        res = study.run_study([SCEN], FIXES, SEEDS, tmp_path, plants=PLANTS, cluster=client)
    assert _numbers(res.summary) == _numbers(serial.summary)
    assert _numbers(res.runs) == _numbers(serial.runs)
    assert set(res.logs) == set(serial.logs)


def test_cluster_without_dask_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(parallel.EngineError, match=r"pip install -e '\.\[cluster\]'"):
        parallel.make_engine(cluster="tcp://127.0.0.1:8786")
    assert cli.main(["study", "--cluster", "tcp://127.0.0.1:8786", "--out", str(tmp_path / "o")]) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["magman: error: --cluster needs Dask distributed: pip install -e '.[cluster]'"]
    assert cli.main(["bench", "--only", "tracking", "--cluster", "tcp://127.0.0.1:8786"]) == cli.EXIT_USAGE
    assert "pip install -e '.[cluster]'" in capsys.readouterr().err


def test_bad_workers_is_one_line(tmp_path, capsys):
    assert cli.main(["study", "--workers", "0", "--out", str(tmp_path / "o")]) == cli.EXIT_USAGE
    assert capsys.readouterr().err.strip() == "magman: error: --workers must be an integer >= 1, got 0"
    assert isinstance(parallel.make_engine(1), parallel.SerialEngine)


def test_progress_counter_without_tqdm(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "tqdm", None)
    bar = parallel.Progress(3, "study", stream=sys.stderr)
    bar.step()
    bar.drop(1)
    bar.step()
    bar.close()
    assert capsys.readouterr().err.splitlines() == ["study: 1/3 done", "study: 2/2 done"]


class _ReverseEngine:
    """Runs the newest submitted task first: the opposite of the serial order."""

    workers = 2

    def __init__(self):
        self.queue = []

    def submit(self, fn, *args):
        import concurrent.futures as cf

        fut = cf.Future()
        self.queue.append((fut, fn, args))
        return fut

    def wait_any(self, futures):
        fut, fn, args = self.queue.pop()
        fut.set_result(fn(*args))
        return [fut]

    def close(self):
        pass


def test_table_order_does_not_depend_on_completion_order(tmp_path, monkeypatch):
    def fake_plan(path, fix, params, period, cache, ident, say=None):
        return object(), 1.0, {"error": None, "horizon_s": 1.0 + study.FIXES[fix].headroom, "key": fix}

    def fake_sim(path, cfgs, plant, fix, seed, gain, params, traj, keep_log, replay):
        v = 1e-3 * (1 + seed) * (2 if plant == "realistic" else 1) * (3 if fix == "kalman" else 1)
        m = dict(rms_error_m=v, max_error_m=2 * v, final_error_m=v, overshoot_m=0.0, lead_m=0.0,
                 saturated_fraction=0.0, collision=False, success=True, wall_time_s=0.0)
        return {"rec": {"scenario": "s", "fix": fix, "plant": plant, "seed": seed, **m}, "log": None}

    monkeypatch.setattr(study.runs, "_plan_task", fake_plan)
    monkeypatch.setattr(study.runs, "_sim_task", fake_sim)
    args = (["thesis_simple_force"], ["baseline", "headroom", "kalman"], 3, tmp_path)
    ser = study.run_study(*args, workers=1)
    monkeypatch.setattr(parallel, "make_engine", lambda workers, cluster: _ReverseEngine())
    rev = study.run_study(*args, workers=2)
    assert _numbers(rev.summary) == _numbers(ser.summary)
    assert _numbers(rev.runs) == _numbers(ser.runs)
    assert [(r["fix"], r["plant"]) for r in rev.summary] == [
        (f, p) for f in ("baseline", "headroom", "kalman") for p in ("nominal", "realistic")]
    assert [r["seed"] for r in rev.runs if r["plant"] == "realistic"] == [0, 1, 2] * 3


def test_bench_tracking_engine_options(monkeypatch):
    from magman_drake.bench import tracking as bench_tracking

    monkeypatch.delenv("MAGMAN_WORKERS", raising=False)
    monkeypatch.delenv("MAGMAN_CLUSTER", raising=False)
    assert bench_tracking.engine_options() == {"workers": None, "cluster": None}  # None: os.cpu_count()
    monkeypatch.setenv("MAGMAN_WORKERS", "1")
    monkeypatch.setenv("MAGMAN_CLUSTER", "tcp://10.0.0.1:8786")
    assert bench_tracking.engine_options() == {"workers": 1, "cluster": "tcp://10.0.0.1:8786"}
    assert parallel.check_request(3, None) == {"MAGMAN_WORKERS": "3"}
