"""`jaxquad bench`: the JSON it writes and its errors (small sizes; the real numbers live in
BENCHMARKS.md, measured by the command, never by timed tests)."""
import json

import pytest

from jaxquad.studies.bench import closed_loop
from jaxquad.cli.commands import main


def test_bench_json_closed_loop_and_numpy(tmp_path, capsys):
    out = tmp_path / "b.json"
    assert main(["bench", "--batch", "1", "300", "--integrator", "euler", "--duration", "0.05",
                 "--repeats", "1", "--skip", "crazyflow", "gradient", "memory",
                 "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    rows = res["closed_loop"]
    assert [(r["batch"], r["integrator"]) for r in rows] == [(1, "euler"), (300, "euler")]
    for r in rows:
        assert r["steps_per_s"] > 0 and r["compile_s"] > 0
    assert res["numpy"]["steps_per_s"] > 0
    assert res["ratios"]["euler_batch1_over_numpy"] == pytest.approx(
        rows[0]["steps_per_s"] / res["numpy"]["steps_per_s"])
    assert res["machine"]["cores"] >= 1 and res["machine"]["jax"]
    assert "closed loop euler batch    300" in capsys.readouterr().out  # progress lines


def test_closed_loop_counts_physics_steps():
    (row,) = closed_loop([2], ("euler",), duration=0.05, repeats=1)
    assert row["simulated_s"] == 0.05 and row["seconds"] > 0
    assert row["steps_per_s"] == pytest.approx(2 * 50 / row["seconds"])


@pytest.mark.parametrize("argv, word", [
    (["bench", "--batch", "0"], "--batch"),
    (["bench", "--duration", "-1"], "--duration"),
    (["bench", "--tuner-batch", "0"], "--tuner-batch"),
    (["bench", "--skip", "everything"], "invalid choice"),
    (["bench", "--integrator", "leapfrog"], "invalid choice"),
])
def test_bench_bad_arguments(tmp_path, capsys, argv, word):
    assert main(argv + ["--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and word in err
    assert not (tmp_path / "x.json").exists()


def test_timed_rounds_interleaves_the_programs_in_blocks(monkeypatch):
    """The gradient's ratio to a rollout compares calls made in the same round, each program's
    timed calls after one untimed call of its own (not right after the other program)."""
    from jaxquad.studies.bench import _timed_rounds

    calls = []
    times = _timed_rounds({"a": lambda: calls.append("a") or 0,
                           "b": lambda: calls.append("b") or 0}, repeats=3, block=2)
    # one warm-up round, then three rounds of one untimed and two timed calls each
    assert calls == ["a", "b"] + (["a"] * 3 + ["b"] * 3) * 3
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3}
    assert all(t >= 0 for v in times.values() for t in v)

    # a round's time is the median of its block: a slow first timed call does not count
    import jaxquad.studies.bench as bench

    clock = iter([0.0, 5.0, 5.0, 6.0, 6.0, 7.0])  # perf_counter pairs: 5, 1, 1 s
    monkeypatch.setattr(bench.time, "perf_counter", lambda: next(clock))
    assert _timed_rounds({"a": lambda: 0}, repeats=1, block=3) == {"a": [1.0]}


def test_gradient_cost_reports_every_mode_against_the_rollout():
    """`jaxquad bench`'s gradient figures, on a tiny problem: every mode (forward, reverse,
    reverse in checkpointed chunks) compiled and timed in the same rounds, its ratio the median
    of per-round ratios to the rollout; an unknown mode is refused."""
    from jaxquad.studies import bench

    r = bench.gradient_cost(batch=4, duration=0.12, repeats=2)  # 24 steps: 2 chunks of 12
    assert (r["batch"], r["rounds"], r["calls_per_round"]) == (4, 2, bench.BLOCK)
    assert r["chunk_steps"] == bench.CHUNK_STEPS == 12
    for mode in bench.MODES:
        assert r[f"{mode}_s"] > 0 and r[f"{mode}_compile_s"] > 0
        # a gradient evaluates the objective and more: slower than the rollout
        assert r[f"{mode}_ratio"] > 1.0, r
    with pytest.raises(ValueError, match="unknown gradient modes"):
        bench.gradient_cost(batch=4, duration=0.01, modes=("reverse", "sideways"))
