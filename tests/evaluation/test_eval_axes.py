"""The robot-init, instruction and object-swap axes and --perturb profile: levels as documented, seeded
per chain, paired starts, per-subtask records, any policy (module:Class, ws://), one-line refusals."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from evaluation.evalfakes import FakeEnv, RecordingPolicy
from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation import language, robustness
from gevrm_cli.evaluation import start_perturb as sp
from gevrm_cli.evaluation.arms import PROFILE_GROUPS, component_seed, scene_kinds
from gevrm_cli.evaluation.image_use import image_use, visual_only
from gevrm_cli.evaluation.policy_loader import RandomPolicy
from gevrm_cli.evaluation.runner import EvalConfig, run_eval
from gevrm_cli.evaluation.sequences import calvin_scene_state, check_sequence, eval_chains
from gevrm_cli.instructions import TRAIN_INSTRUCTIONS, VAL_INSTRUCTIONS
from gevrm_cli.sim.scene import DEFAULT_ROBOT_OBS

RECORDING = "evaluation.evalfakes:RecordingPolicy"
COLOUR_ENV = "evaluation.test_eval_axes:ColourEnv"
FAKE_ENV = "evaluation.evalfakes:make_env"


def _records(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "chains.jsonl").read_text().splitlines()]


def _builtin(out: Path, **kw: Any) -> EvalConfig:
    base = dict(policy="random", chains=2, ep_len=3, static_size=24, gripper_size=0, out=out)
    return EvalConfig(**{**base, **kw})


class ColourEnv(FakeEnv):
    """FakeEnv with CALVIN's start states and ``edit``; its oracle never counts a task on the red block."""

    def reset_to(self, condition: dict[str, Any], edit: Any = None) -> dict[str, Any]:
        robot, scene = calvin_scene_state(condition)
        self.robot, self.scene = edit(robot, scene) if edit is not None else (robot, scene)
        return super().reset_to(condition)

    def _obs(self) -> dict[str, Any]:
        obs = super()._obs()
        obs["robot_obs"], obs["scene_obs"] = self.robot.copy(), self.scene.copy()
        return obs

    def solved(self, task: str) -> bool:
        return super().solved(task) and "_red_" not in task


# ----------------------------------------------------------------------------------------- robot-init


def test_robot_init_moves_the_tcp_by_the_documented_offset_at_the_same_orientation() -> None:
    from gevrm_cli.sim.env import TabletopEnv

    draw = sp.sample_robot_init(np.random.default_rng(5))
    assert draw == sp.sample_robot_init(np.random.default_rng(5))  # seeded
    assert sp.ELEVATION_DEG[0] <= np.degrees(np.arcsin(draw["direction"][2])) <= sp.ELEVATION_DEG[1]
    q0 = DEFAULT_ROBOT_OBS[7:14]
    start = sp.panda_tcp(q0)
    with TabletopEnv(static_size=0, gripper_size=0) as env:
        # the FK is the builtin (and CALVIN's) arm: the fixed evaluation pose's TCP
        np.testing.assert_allclose(start[:3, 3], env.reset()["robot_obs"][:3], atol=1e-6)
        for level, (dist, noise) in enumerate(sp.ROBOT_INIT_LEVELS, start=1):
            q = sp.ik_offset(q0, dist * np.array(draw["direction"]))
            m = sp.panda_tcp(q)
            assert np.linalg.norm(m[:3, 3] - start[:3, 3]) == pytest.approx(dist, abs=1e-5)
            np.testing.assert_allclose(m[:3, :3], start[:3, :3], atol=1e-5)  # orientation kept
            robot_obs, rec = sp.perturb_robot_obs(DEFAULT_ROBOT_OBS, draw, level)
            assert (rec["tcp_offset_m"], rec["joint_noise_rad"]) == (dist, noise)
            np.testing.assert_allclose(np.abs(robot_obs[7:14] - q), noise, atol=1e-9)  # ± noise per joint
            obs = env.reset(robot_obs=robot_obs)
            np.testing.assert_allclose(obs["robot_obs"][:3], robot_obs[:3], atol=1e-4)  # it starts there
    assert sp.level_of("paper") == 3


def test_robot_init_arms_are_seeded_paired_and_recorded(tmp_path: Path) -> None:
    cfg = dict(policy=RECORDING, perturb="robot-init", severity="1,5")
    a = run_eval(_builtin(tmp_path / "a", **cfg))
    seen_a = [o["robot_obs"] for o, _ in RecordingPolicy.seen]
    b = run_eval(_builtin(tmp_path / "b", **cfg))
    seen_b = [o["robot_obs"] for o, _ in RecordingPolicy.seen]
    ra, rb = _records(tmp_path / "a"), _records(tmp_path / "b")
    assert [(r["start_hash"], r.get("start_perturb")) for r in ra] == [
        (r["start_hash"], r.get("start_perturb")) for r in rb
    ]
    np.testing.assert_array_equal(np.array(seen_a), np.array(seen_b))
    assert a.report["calvin_results"] == b.report["calvin_results"]
    by = {(r["arm"], r["chain"]): r for r in ra}
    for c in (0, 1):
        clean, one, five = by[("clean", c)], by[("robot-init@1", c)], by[("robot-init@5", c)]
        for r in (one, five):  # the scene starts as in the clean arm, the arm elsewhere
            assert r["start_parts"]["scene_obs"] == clean["start_parts"]["scene_obs"]
            assert r["start_parts"]["robot_obs"] != clean["start_parts"]["robot_obs"]
            assert r["start_perturbed"] == ["images", "robot_obs"]
        p1, p5 = one["start_perturb"]["robot-init"], five["start_perturb"]["robot-init"]
        assert p1["direction"] == p5["direction"] and p1["signs"] == p5["signs"]  # one stream, all levels
        assert (p1["tcp_offset_m"], p5["tcp_offset_m"]) == (0.01, 0.08)
        assert one["start_perturb"]["seeds"] == {"robot-init": component_seed(0, c, "robot-init")}
        assert np.linalg.norm(p5["tcp_moved_m"]) > np.linalg.norm(p1["tcp_moved_m"])
    first = [o["robot_obs"] for o, _ in RecordingPolicy.seen][3]  # chain 0, robot-init@1, step 0 (ep_len 3)
    np.testing.assert_allclose(
        first[7:14], by[("robot-init@1", 0)]["start_perturb"]["robot-init"]["joints"], atol=2e-3
    )
    assert "start_state_mismatch" not in a.report
    meta = a.report["meta"]
    assert meta["arm_specs"]["robot-init@5"] == {"components": ["robot-init"], "severity": 5}
    assert list(meta["axes"]["robot-init"]["levels_tcp_offset_m_joint_noise_rad"][4]) == [0.08, 0.05]


def test_start_axes_reach_calvin_env_out_of_process(tmp_path: Path) -> None:
    import stat

    from evaluation.test_eval_calvin_adapter import FAKE_SERVER

    server = tmp_path / "fake_server.py"
    server.write_text(FAKE_SERVER)
    python = tmp_path / "calvin_python"
    python.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{server}"\n')
    python.chmod(python.stat().st_mode | stat.S_IEXEC)
    (tmp_path / "conf").mkdir()
    cfg = EvalConfig(policy=RECORDING, env="calvin", calvin_root=tmp_path, calvin_python=python, chains=4,
                     ep_len=2, perturb="robot-init+object-swap", severity="4", out=tmp_path / "e")  # fmt: skip
    run_eval(cfg)
    seen = RecordingPolicy.seen
    recs = {(r["arm"], r["chain"]): r for r in _records(tmp_path / "e")}
    for c, (cond, _) in enumerate(eval_chains(4)):
        robot, scene = calvin_scene_state(cond)
        rec = recs[("robot-init+object-swap@4", c)]["start_perturb"]
        first = seen[(2 * c + 1) * 2][0]  # arms clean, perturbed; 2 steps each; the server adds t = 0
        np.testing.assert_allclose(first["robot_obs"][7:14], rec["robot-init"]["joints"])
        sigma = rec["object-swap"]["sigma"]
        want = sp.swap_scene_obs(scene, sigma) if sigma else scene
        np.testing.assert_array_equal(first["scene_obs"], want)
        np.testing.assert_array_equal(seen[2 * c * 2][0]["robot_obs"][7:14], robot[7:14])  # clean: CALVIN's


def test_a_plugin_env_without_edit_is_refused_in_one_line(tmp_path: Path) -> None:
    cfg = EvalConfig(policy="random", env=FAKE_ENV, chains=1, ep_len=2, perturb="robot-init", out=tmp_path)
    with pytest.raises(ConfigError, match="takes no edit=") as e:
        run_eval(cfg)
    assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------------------- instruction


def test_instruction_levels_say_what_the_table_says() -> None:
    chains = eval_chains(30)
    for c, (cond, tasks) in enumerate(chains):
        by_level = {lv: language.chain_instructions(cond, tasks, lv, seed=c) for lv in range(1, 6)}
        assert by_level == {lv: language.chain_instructions(cond, tasks, lv, seed=c) for lv in range(1, 6)}
        state = dict(cond)
        for k, task in enumerate(tasks):
            one, two, three, four, five = (by_level[lv][k] for lv in range(1, 6))
            assert one["instruction"] == VAL_INSTRUCTIONS[task] and one["given_task"] == task
            assert two["instruction"] != VAL_INSTRUCTIONS[task].lower()
            assert three["instruction"] not in (*TRAIN_INSTRUCTIONS[task], VAL_INSTRUCTIONS[task])
            assert four["instruction"].startswith(three["instruction"])  # the same rephrasing + a clause
            assert four["instruction"][len(three["instruction"]) :] in language.CLAUSES
            if five["given_task"] != task:  # feasible where the chain is
                assert check_sequence(state, [five["given_task"]])
                assert five["instruction"] == VAL_INSTRUCTIONS[five["given_task"]]
            state = language.apply_effect(state, task)
    assert not set(language.SYNONYMS) & {"red", "blue", "pink", "left", "right", "on", "off"}  # meaning kept


def test_instruction_arms_prompt_the_policy_and_record_each_subtask(tmp_path: Path) -> None:
    cfg = dict(policy=RECORDING, env=FAKE_ENV, chains=3, ep_len=40, static_size=16, perturb="instruction")
    r = run_eval(EvalConfig(severity="1,3,5", out=tmp_path / "a", **cfg))
    prompts = [lang for _, lang in RecordingPolicy.seen]
    run_eval(EvalConfig(severity="1,3,5", out=tmp_path / "b", **cfg))
    assert prompts == [lang for _, lang in RecordingPolicy.seen]  # seeded
    recs = _records(tmp_path / "a")

    def timeless(rs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [{k: v for k, v in x.items() if k != "elapsed_s"} for x in rs]

    assert timeless(_records(tmp_path / "b")) == timeless(recs)
    i = 0
    for rec in recs:  # every step of a subtask was prompted with the recorded instruction
        want = [VAL_INSTRUCTIONS[t] for t in rec["tasks"]] if rec["arm"] == "clean" else None
        for k, n in enumerate(rec["steps"]):
            said = want[k] if want else rec["subtasks"][k]["instruction"]
            assert prompts[i : i + n] == [said] * n
            i += n
        if rec["arm"] != "clean":
            assert rec["perturb"]["seeds"] == {"instruction": component_seed(0, rec["chain"], "instruction")}
            assert {s["level"] for s in rec["subtasks"]} == {int(rec["arm"][-1])}
    assert (
        r.report["arms"]["instruction@1"]["avg_len"] == r.report["arms"]["clean"]["avg_len"]
    )  # level 1 = clean
    five = [s for x in recs if x["arm"] == "instruction@5" for s in x["subtasks"]]
    assert all(
        s["given_task_solved"] for s in five if s["given_task"] != s["task"]
    )  # FakeEnv solves any task
    assert r.report["language"]["language_conditioned"] is None  # a module:Class that does not say
    assert r.report["probes"]["instruction@5"]["followed"]["n"] == len(
        [s for s in five if s["given_task"] != s["task"]]
    )
    assert r.report["meta"]["axes"]["instruction"]["levels"] == list(language.KINDS)


def test_a_policy_that_takes_no_language_is_not_reported_as_robust(tmp_path: Path) -> None:
    cfg = dict(env=FAKE_ENV, chains=2, ep_len=4, static_size=16, perturb="instruction,rotation", severity="5")
    r = run_eval(EvalConfig(policy="random", out=tmp_path / "r", **cfg))
    rob = r.report["robustness"]
    assert r.report["language"] == {
        "language_conditioned": False,
        "why": "the random policy ignores its input",
    }
    assert rob["table"]["instruction"]["5"]["excluded"] == "not language-conditioned"
    assert rob["mean_relative_drop"] == rob["table"]["rotation"]["5"]["relative_drop"]  # instruction left out
    summary = robustness.summarize(r.report, reference=r.report)
    assert set(summary["corruption_error"]) == {"rotation"}
    assert "not **not language-conditioned**" not in (tmp_path / "r" / "results.md").read_text()
    assert "is **not language-conditioned**" in (tmp_path / "r" / "results.md").read_text()
    assert language.language_use({"name": "gevrm", "goals": "oracle"})["language_conditioned"] is False
    assert language.language_use({"name": "gevrm", "goals": "planner"})["language_conditioned"] is True
    assert language.language_use({"name": "x", "language_conditioned": True})["language_conditioned"] is True


def test_instruction_and_start_axes_run_the_same_through_a_served_policy(tmp_path: Path) -> None:
    pytest.importorskip("openpi_client")
    from gevrm_cli.evaluation.policy_loader import load_policy
    from gevrm_cli.evaluation.server import PolicyServer

    kw = dict(chains=1, perturb="instruction,robot-init,object-swap", severity="5")
    with PolicyServer(lambda: load_policy("random"), port=0) as server:
        served = run_eval(_builtin(tmp_path / "ws", policy=server.url, **kw))
    local = run_eval(_builtin(tmp_path / "local", **kw))
    assert served.report["arms"] == local.report["arms"]

    def keep(p: Path) -> list:
        return [
            (r["arm"], r["steps"], r["start_hash"], r.get("subtasks"), r.get("start_perturb"))
            for r in _records(p)
        ]

    assert keep(tmp_path / "ws") == keep(tmp_path / "local")
    assert served.report["language"]["language_conditioned"] is False  # the served random policy


# ----------------------------------------------------------------------------------------- object-swap


def test_object_swap_keeps_the_chain_feasible_and_moves_the_named_blocks() -> None:
    for c, (cond, tasks) in enumerate(eval_chains(40)):
        plan = sp.plan_swap(cond, tasks, np.random.default_rng(c))
        assert plan == sp.plan_swap(cond, tasks, np.random.default_rng(c))
        if plan["sigma"] is None:
            continue
        sigma = plan["sigma"]
        assert sorted(sigma.values()) == sorted(sp.COLOURS) and any(k != v for k, v in sigma.items())
        assert check_sequence(plan["condition"], list(tasks))
        if plan["moves_every_named_block"]:
            assert all(sigma[x] != x for x in plan["named"])
        _, scene = calvin_scene_state(cond)
        moved = sp.swap_scene_obs(scene, sigma)
        for i, col in enumerate(sp.COLOURS):
            j = sp.COLOURS.index(sigma[col])
            np.testing.assert_array_equal(moved[6 + 6 * i : 12 + 6 * i], scene[6 + 6 * j : 12 + 6 * j])
        np.testing.assert_array_equal(moved[:6], scene[:6])
    swap = {"red": "blue", "blue": "red", "pink": "pink"}
    assert (
        sp.memorised_task("lift_red_block_table", swap) == "lift_blue_block_table"
    )  # blue lies where red was
    assert (
        sp.memorised_task("lift_pink_block_table", swap) is None
        and sp.memorised_task("open_drawer", swap) is None
    )


def _probe_chain() -> int:
    """A chain whose first task names a block that object-swap moves (seed 0)."""
    for c, (cond, tasks) in enumerate(eval_chains(200)):
        plan = sp.plan_swap(cond, tasks, np.random.default_rng(component_seed(0, c, "object-swap")))
        if sp.memorised_task(tasks[0], plan["sigma"]) and "_red_" in f"_{tasks[0]}_":
            return c
    raise AssertionError("no such chain")


def test_object_swap_separates_the_instructed_task_from_the_memorised_motion(tmp_path: Path) -> None:
    c = _probe_chain()
    cfg = EvalConfig(policy=RECORDING, env=COLOUR_ENV, chain_ids=str(c), ep_len=60, static_size=16,
                     perturb="object-swap", paired=True, out=tmp_path / "e")  # fmt: skip
    r = run_eval(cfg)
    recs = {x["arm"]: x for x in _records(tmp_path / "e")}
    first = recs["object-swap"]["subtasks"][0]
    assert first["memorised_task"] and "_red_" not in first["memorised_task"]
    assert first["solved"] is False and first["memorised_task_solved"] is True  # it did the memorised motion
    swap = r.report["probes"]["object-swap"]["swap"]
    assert swap["chains_swapped"] == 1 and swap["probe_subtasks"] == 1
    assert (swap["instructed"]["k"], swap["memorised"]["k"]) == (0, 1)
    assert recs["object-swap"]["start_perturbed"] == ["images", "scene_obs"]
    assert recs["object-swap"]["start_parts"]["robot_obs"] == recs["clean"]["start_parts"]["robot_obs"]
    assert list(r.report["arms"]) == ["clean", "object-swap"]  # one level, whatever --severity says
    assert "did the memorised motion" in (tmp_path / "e" / "results.md").read_text()


def test_the_expert_solves_the_swapped_block_not_the_memorised_one(tmp_path: Path) -> None:
    c = _probe_chain()
    cfg = _builtin(
        tmp_path / "x", policy="expert", chain_ids=str(c), ep_len=360, static_size=0, perturb="object-swap"
    )
    r = run_eval(cfg)
    first = _records(tmp_path / "x")[0]["subtasks"][0]
    assert first["solved"] is True and first["memorised_task_solved"] is False
    assert r.report["probes"]["object-swap"]["swap"]["instructed"]["k"] >= 1


# ----------------------------------------------------------------------------------------- profile


class SeeingRandomPolicy(RandomPolicy):
    """The random policy, declared image-conditioned: a profile runs every axis for it."""

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "image_conditioned": True}


def test_profile_runs_every_axis_at_1_3_5_into_one_table_and_figure(tmp_path: Path) -> None:
    import cv2

    seeing = "evaluation.test_eval_axes:SeeingRandomPolicy"
    r = run_eval(_builtin(tmp_path / "p", chains=1, ep_len=2, perturb="profile", policy=seeing))
    axes = [a for _, g in PROFILE_GROUPS for a in g]
    want = ["clean"] + [
        a if a == "object-swap" else f"{a}@{lv}"
        for a in axes
        for lv in ([0] if a == "object-swap" else (1, 3, 5))
    ]
    assert list(r.report["arms"]) == want
    prof = r.report["robustness"]["profile"]
    assert [row["axis"] for row in prof["rows"]] == axes and prof["levels"] == [1, 3, 5]
    assert [row["dimension"] for row in prof["rows"]][:4] == ["objects"] * 3 + ["camera"]
    assert (
        next(x for x in prof["rows"] if x["axis"] == "instruction")["excluded"] == "not language-conditioned"
    )
    md = (tmp_path / "p" / "results.md").read_text()
    assert "Robustness profile" in md and "| robot | robot-init |" in md
    img = cv2.imread(str(tmp_path / "p" / "robustness.png"))
    assert img is not None and img.shape[:2] == (420, 960)
    # a reference run gives the mCE of every axis but the language-blind one
    summary = robustness.summarize(r.report, reference=r.report)
    assert set(summary["corruption_error"]) == set(axes) - {"instruction"}
    # other envs: the scene axes (builtin only) drop out of the profile
    arms = EvalConfig(env="calvin", calvin_root=tmp_path, perturb="profile").arms()
    assert not any(a.split("@")[0] in scene_kinds() for a in arms) and "robot-init@5" in arms
    assert EvalConfig(perturb="profile", severity="2").arms()[:2] == ["clean", "object-swap"]


def test_profile_of_an_image_blind_policy_runs_only_the_axes_it_can_feel(tmp_path: Path) -> None:
    r = run_eval(_builtin(tmp_path / "b", chains=1, ep_len=2, perturb="profile"))  # random: reads no image
    felt = ["object-swap"] + [f"{a}@{lv}" for a in ("robot-init", "instruction") for lv in (1, 3, 5)]
    assert list(r.report["arms"]) == ["clean", *felt]
    skipped = r.report["skipped_arms"]
    assert len(skipped) == 30 and "rotation@5" in skipped and "distractors@1" in skipped
    rows = {x["axis"]: x for x in r.report["robustness"]["profile"]["rows"]}
    assert rows["camera"]["not_run"] and rows["noise"]["excluded"] == "reads no images"
    assert not rows["robot-init"].get("not_run") and set(rows["robot-init"]["avg_len"]) == {"1", "3", "5"}
    md = (tmp_path / "b" / "results.md").read_text()
    assert (
        "| camera | shift | 0.00 (0.00) | = clean (not run)" in md
        and "Not run (the policy reads no images" in md
    )
    # what decides: the policy's describe(), else the known policies' identities
    assert image_use({"name": "gevrm", "kind": "state"})["image_conditioned"] is False
    assert image_use({"name": "gevrm", "kind": "diffusion"})["image_conditioned"] is True
    assert image_use({"name": "x", "image_conditioned": False})["image_conditioned"] is False
    assert image_use({"name": "ws://h:1"})["image_conditioned"] is None
    assert visual_only("rotation+camera@3") and not visual_only("rotation+robot-init@3")
    assert not visual_only("clean") and visual_only("mymod:fn@2")


def test_viz_profile_puts_runs_side_by_side(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from gevrm_cli.cli.app import run

    run_eval(_builtin(tmp_path / "b", chains=2, ep_len=2, perturb="profile"))  # image-blind
    seeing = "evaluation.test_eval_axes:SeeingRandomPolicy"
    run_eval(_builtin(tmp_path / "s", chains=2, ep_len=2, perturb="profile", severity="1,3", policy=seeing))
    out = tmp_path / "cmp"
    argv = ["viz", "profile", str(tmp_path / "b"), str(tmp_path / "s" / "results.json"), "--out", str(out)]
    assert run([*argv, "--label", "blind", "--label", "seeing"]) == 0
    md = (out / "profile.md").read_text()
    assert "| dimension | axis | blind | seeing |" in md and "n = 2, 0–66" in md
    assert "| camera | rotation | = clean | 0 / 0 / – |" in md  # seeing ran levels 1, 3 of 1, 3, 5
    assert "| language | instruction | 0 / 0 / 0 (not language-conditioned) |" in md
    side = json.loads((out / "profile.json").read_text())
    assert [c["name"] for c in side["columns"]] == ["blind", "seeing"] and side["levels"] == [1, 3, 5]
    assert side["rows"][0]["axis"] == "object-swap"
    # a run that is not a profile, a missing file, a label per run: one line each, exit 2
    run_eval(_builtin(tmp_path / "c", chains=1, ep_len=2))
    capsys.readouterr()
    assert run(["viz", "profile", str(tmp_path / "c"), "--out", str(out)]) == 2
    assert "not a --perturb profile run" in capsys.readouterr().err
    assert run(["viz", "profile", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "not found (gevrm viz profile needs" in capsys.readouterr().err
    assert run([*argv, "--label", "one"]) == 2
