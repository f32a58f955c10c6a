"""The demo's stage engine: honest cache keys (command, input bytes, upstream outputs), stages run
concurrently within the CPU budget and after their upstream stages, --resume only for the same work."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from gevrm_cli.demo.pipeline import Stage, StageFailedError, run_stages

# A stage: writes argv[2] (its output) with argv[3] (content) plus the recipe's bytes, after sleeping
# argv[1] s; appends "start/end name time flags" to events.log in the run folder.
PROG = """
import sys, time
from pathlib import Path
sleep, out, content, recipe = float(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4]
flags = [a for a in sys.argv[5:] if a.startswith("--")]
ev = Path("events.log")
with ev.open("a") as f:
    f.write(f"start {out.name} {time.monotonic()} {' '.join(flags)}\\n")
time.sleep(sleep)
if content == "FAIL":
    print("boom", file=sys.stderr)
    sys.exit(3)
out.write_text(content + (Path(recipe).read_text() if recipe != "-" else ""))
with ev.open("a") as f:
    f.write(f"end {out.name} {time.monotonic()}\\n")
"""
LAUNCH = [sys.executable, "-c", PROG]


def st(name: str, content: str = "x", after: tuple[str, ...] = (), recipe: str = "-", sleep: float = 0.0,
       cpus: int = 1, resumable: bool = False) -> Stage:  # fmt: skip
    return Stage(name, [str(sleep), name, content, recipe], [name], after=after,
                 inputs=(recipe,) if recipe != "-" else (), cpus=cpus, resumable=resumable)  # fmt: skip


def events(run: Path) -> list[list[str]]:
    return [line.split() for line in (run / "events.log").read_text().splitlines()]


def statuses(res: object) -> dict[str, str]:
    return {s.name: s.status for s in res.stages}  # type: ignore[attr-defined]


def test_edited_recipe_reruns_the_stage_and_everything_downstream(tmp_path: Path) -> None:
    run, recipe = tmp_path / "run", tmp_path / "policy.yaml"
    recipe.write_text("lr: 1\n")
    plan = [st("data"), st("train", after=("data",), recipe=str(recipe)), st("eval", after=("train",)),
            st("other", after=("data",))]  # fmt: skip
    first = run_stages(run, plan, launcher=LAUNCH)
    assert set(statuses(first).values()) == {"done"}
    again = run_stages(run, plan, launcher=LAUNCH)
    assert set(statuses(again).values()) == {"reused"}

    recipe.write_text("lr: 2\n")  # the command line is unchanged: only the bytes differ
    third = run_stages(run, plan, launcher=LAUNCH)
    assert statuses(third) == {"data": "reused", "train": "done", "eval": "done", "other": "reused"}
    why = {s.name: s.reason for s in third.stages}
    assert why["train"] == "changed input: policy.yaml" and why["eval"] == "upstream rerun: train"
    assert (run / "train").read_text() == "xlr: 2\n"


def test_upstream_rerun_with_identical_outputs_keeps_downstream(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run_stages(run, [st("a"), st("b", after=("a",))], launcher=LAUNCH)
    # a's command changes but it writes the same bytes: b's inputs are the same, b is reused
    res = run_stages(run, [st("a", sleep=0.01), st("b", after=("a",))], launcher=LAUNCH)
    assert statuses(res) == {"a": "done", "b": "reused"}
    # a now writes other bytes: b reruns
    res = run_stages(run, [st("a", "y"), st("b", after=("a",))], launcher=LAUNCH)
    assert statuses(res) == {"a": "done", "b": "done"}


def test_stages_run_concurrently_within_the_cpu_budget_and_after_upstream(tmp_path: Path) -> None:
    run = tmp_path / "run"
    plan = [st("a", sleep=1.0), st("b", sleep=1.0), st("c", after=("a", "b")), st("wide", cpus=2, sleep=0.2)]
    res = run_stages(run, plan, launcher=LAUNCH, cpus=2)
    assert [s.name for s in res.stages] == ["a", "b", "c", "wide"]  # reported in plan order
    t = {(e[0], e[1]): float(e[2]) for e in events(run)}
    assert t["start", "b"] < t["end", "a"] and t["start", "a"] < t["end", "b"]  # a and b overlapped
    assert t["start", "c"] >= max(t["end", "a"], t["end", "b"])  # c waited for both
    for x in ("a", "b", "c"):  # the 2-core stage never shared the cores
        assert not (t["start", x] < t["end", "wide"] and t["start", "wide"] < t["end", x])

    seq = tmp_path / "seq"
    run_stages(seq, [st("a", sleep=0.3), st("b")], launcher=LAUNCH, cpus=1)
    ts = {(e[0], e[1]): float(e[2]) for e in events(seq)}
    assert ts["start", "b"] >= ts["end", "a"]  # one core: strictly in order


def test_resume_only_when_the_interrupted_stage_would_compute_the_same(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with pytest.raises(StageFailedError, match=r"stage 'e' failed \(exit 3\)"):
        run_stages(run, [st("e", "FAIL", resumable=True)], launcher=LAUNCH)
    assert not (run / "stages" / "e.json").exists()
    run_stages(run, [st("e", "FAIL2", resumable=True)], launcher=LAUNCH)  # other command: start afresh
    run_stages(run, [st("e", "FAIL2", resumable=True)], launcher=LAUNCH)  # same (finished): reused
    flags = [e[3:] for e in events(run) if e[0] == "start"]
    assert flags == [["--overwrite"], ["--overwrite"]]
    (run / "stages" / "e.json").unlink()  # finished but unrecorded, as after a kill: same key, resumed
    run_stages(run, [st("e", "FAIL2", resumable=True)], launcher=LAUNCH)
    assert [e[3:] for e in events(run) if e[0] == "start"][-1] == ["--resume"]
    rec = json.loads((run / "stages" / "e.json").read_text())
    assert rec["parts"]["command"].startswith("gevrm ") and len(rec["key"]) == 64


def test_a_failure_stops_the_other_running_stages(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with pytest.raises(StageFailedError, match="'bad'"):
        run_stages(run, [st("slow", sleep=30.0), st("bad", "FAIL", sleep=0.2)], launcher=LAUNCH, cpus=2)
    assert not (run / "slow").exists() and not (run / "stages" / "slow.json").exists()


def test_an_upstream_missing_from_the_plan_is_refused(tmp_path: Path) -> None:
    from gevrm_cli.errors import GevrmError

    with pytest.raises(GevrmError, match=r"'b': upstream \['a'\] not planned before it"):
        run_stages(tmp_path, [st("b", after=("a",)), st("a")], launcher=LAUNCH)
