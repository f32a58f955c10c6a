"""`gevrm demo --quick` end to end: every artefact exists and parses; a rerun reuses the stages."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from gevrm_cli.cli.app import run


def test_demo_budgets_and_the_paper_sweeps_on_the_noise_arm() -> None:
    from gevrm_cli.demo import DemoConfig, plan
    from gevrm_cli.errors import GevrmError

    names = {s.name: s for s in plan(DemoConfig())}
    assert {
        "collect",
        "train-policy",
        "train-policy-state",
        "eval-state",
        "eval-oracle-goals",
        "eval-gevrm",
    } <= set(names)
    assert names["collect"].argv[names["collect"].argv.index("--mode") + 1] == "chains"
    long = {s.name: s for s in plan(DemoConfig(budget="long", tables=True))}
    assert "eval-oracle-goals-d" in long and "eval-gevrm-d" in long
    assert long["collect"].argv[long["collect"].argv.index("--scenes") + 1] == "A,B,C"
    for name in ("eval-steps-20", "eval-chunk-2"):
        argv = long[name].argv
        assert argv[argv.index("--perturb") + 1] == "noise"  # Tables 6 and 7 are measured under noise
    assert long["eval-gevrm"].argv[long["eval-gevrm"].argv.index("--perturb") + 1] == "all"
    with pytest.raises(GevrmError, match="budget"):
        DemoConfig(budget="huge")


def test_demo_evals_run_eval_recipes_with_a_policy_block(tmp_path: Path) -> None:
    """Every gevrm eval stage is `gevrm eval --recipe R` (no agent YAML as --checkpoint); R's `policy:`
    block names the planner only for planner goals and is rewritten only when its text changes."""
    import os

    from gevrm_cli.config import load_config
    from gevrm_cli.demo import DemoConfig, plan
    from gevrm_cli.demo.plan import STATE_AGENT, write_eval_recipe, write_table_recipes
    from gevrm_cli.evaluation.config import EvalConfig, policy_block
    from gevrm_cli.policies.gevrm.factory import load_agent_config

    run_dir = tmp_path.resolve()
    write_eval_recipe(run_dir)
    write_eval_recipe(run_dir, "oracle-goals", goals="oracle")
    write_eval_recipe(run_dir, "state", "policy_state", **STATE_AGENT)
    write_table_recipes(run_dir)
    evals = [s for s in plan(DemoConfig(out=run_dir, budget="long", tables=True)) if s.argv[0] == "eval"]
    assert len(evals) > 10
    for stage in evals:
        if "--policy" in stage.argv:
            assert stage.name == "eval-expert" and stage.argv[stage.argv.index("--policy") + 1] == "expert"
            continue
        assert "--checkpoint" not in stage.argv, stage.argv
        recipe = stage.argv[stage.argv.index("--recipe") + 1]
        assert stage.inputs == (recipe,)  # its bytes are in the stage's cache key
        cfg = load_config(EvalConfig, run_dir / recipe, normalize=policy_block, device="cpu")
        agent = load_agent_config(cfg.checkpoint, overrides=cfg.policy_options)  # valid as eval reads it
        assert cfg.policy == "gevrm" and ("planner" in cfg.policy_options) == (agent.goals == "planner")
    oracle = load_config(EvalConfig, run_dir / "eval-oracle-goals.yaml", normalize=policy_block, device="cpu")
    assert oracle.policy_options["goals"] == "oracle" and "planner" not in oracle.policy_options
    assert oracle.checkpoint == str(run_dir / "policy" / "checkpoints" / "last")  # trained on real frames
    steps = load_config(EvalConfig, run_dir / "eval-steps-10.yaml", normalize=policy_block, device="cpu")
    assert steps.policy_options["planner_steps"] == 10
    # planner goals go to the policy trained with half its goals through the demo's VAE
    assert steps.checkpoint == str(run_dir / "policy_gevrm" / "checkpoints" / "last")

    path = run_dir / "eval-gevrm.yaml"
    os.utime(path, ns=(1, 1))
    write_eval_recipe(run_dir)  # same text: the file (and so the stage's cache key) is untouched
    assert path.stat().st_mtime_ns == 1
    write_eval_recipe(run_dir, replan_every=10)
    assert path.stat().st_mtime_ns != 1 and "replan_every: 10" in path.read_text()


@pytest.mark.slow
def test_quick_demo_artifacts_and_reuse(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert run(["demo", "--quick", "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["quick"] is True and rep["meaningful"] is False
    names = [s["name"] for s in rep["stages"]]
    assert names[:4] == ["collect", "collect-heldout", "ingest", "ingest-heldout"] and "eval-gevrm" in names
    assert all(s["status"] == "done" for s in rep["stages"])
    assert {"ssim", "psnr"} <= set(rep["goal_metrics"])
    gq = rep["goal_quality"]  # VAE reconstruction vs planner prediction, training vs held-out scene
    assert {
        "vae-train",
        "planner-train",
        "vae-heldout",
        "planner-heldout",
        "copy-train",
        "copy-heldout",
    } <= set(gq)
    assert all(0.0 <= gq[k]["ssim"]["mean"] <= 1.0 for k in gq)
    assert {"expert", "gevrm", "state", "oracle-goals"} <= set(rep["eval"])
    for ev in rep["eval"].values():
        assert "clean" in ev["arms"] and 0.0 <= ev["arms"]["clean"]["avg_len"] <= 5.0

    saved = json.loads((out / "report.json").read_text())
    assert saved["stages"] == rep["stages"]
    md = (out / "report.md").read_text()
    assert (
        "Smoke run" in md
        and "Goal quality by source" in md
        and "gevrm collect --scenes A --mode chains" in md
        and "| GEVRM" not in md.splitlines()[0]
    )

    from tests.viz.viz_helpers import rrd_entities

    ents = rrd_entities(out / "goals.rrd")
    assert any("generated" in e for e in ents) and any("reference" in e or "ground" in e for e in ents), (
        sorted(ents)
    )

    videos = sorted((out / "videos").glob("*.mp4"))
    assert videos
    cap = cv2.VideoCapture(str(videos[0]))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.ndim == 3

    # second run: nothing is redone
    assert run(["demo", "--quick", "--out", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert [s["status"] for s in again["stages"]] == ["reused"] * len(names)


def test_the_demo_plans_with_the_two_stage_vae_and_a_planner_on_encoded_latents() -> None:
    """GEVRM's row comes from the study's best pipeline (README "What caps GEVRM's goals"): 2D VAE on
    frames, temporal VAE on clips from it, the clips encoded once, the planner on those latents."""
    import yaml

    from gevrm_cli.config import read_recipe
    from gevrm_cli.demo import DemoConfig, plan
    from gevrm_cli.demo.plan import PLANNER_RECIPE, default_recipes

    s = {st.name: st for st in plan(DemoConfig())}

    def opt(name: str, flag: str) -> str:
        return s[name].argv[s[name].argv.index(flag) + 1]

    assert Path(opt("train-vae-frames", "--recipe")).name == "vae_frames.yaml"
    assert (
        Path(opt("train-vae", "--recipe")).name == "vae_clips.yaml"
        and opt("train-vae", "--init") == "vae_frames"
    )
    assert s["train-vae"].after == ("train-vae-frames",) and s["encode"].after == ("train-vae",)
    assert s["encode"].argv[:2] == ["encode", "vae"] and opt("encode", "--out") == "latents.h5"
    sets = dict(a.removeprefix("clips.").split("=", 1) for a in s["encode"].argv if a.startswith("clips."))
    clips = read_recipe(default_recipes() / PLANNER_RECIPE)["clips"]
    assert {k: yaml.safe_load(v) for k, v in sets.items()} == clips  # --set reads values as YAML
    assert sets["hold_past_window"] == "true" and sets["frame_interval"] == "4"
    assert (
        "dataset.goal_recon.vae=vae" in s["train-policy-gevrm"].argv
        and "train-vae" in s["train-policy-gevrm"].after
    )
    assert not any(a.startswith("dataset.goal_recon") for a in s["train-policy"].argv)
    assert set(s["eval-gevrm"].after) == {"train-policy-gevrm", "train-planner"}
    assert Path(opt("train-planner", "--recipe")).name == PLANNER_RECIPE
    assert opt("train-planner", "--data") == "latents.h5" and s["train-planner"].after == ("encode",)
    assert (opt("train-vae-frames", "--steps"), opt("train-vae", "--steps"), opt("train-planner", "--steps")) == (
        "1000", "300", "3000")  # fmt: skip
    long = {st.name: st for st in plan(DemoConfig(budget="long"))}
    assert long["train-planner"].argv[long["train-planner"].argv.index("--steps") + 1] == "6000"
    assert "train.lr=0.0015" in long["train-vae-frames"].argv and "--set" not in s["train-vae-frames"].argv
