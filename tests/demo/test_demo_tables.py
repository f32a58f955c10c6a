"""The paper's Table 6/7 sweeps run on the noise-perturbed arm (as the paper measures them)."""

from __future__ import annotations

from pathlib import Path

from gevrm_cli.demo import TABLE6_STEPS, TABLE7_CHUNKS, DemoConfig, default_recipes, table_stages


def test_sweeps_evaluate_under_noise_and_ablations_under_every_perturbation(tmp_path: Path) -> None:
    stages = {s.name: s.argv for s in table_stages(DemoConfig(out=tmp_path, tables=True), default_recipes())}
    sweeps = [f"eval-steps-{n}" for n in TABLE6_STEPS] + [f"eval-chunk-{k}" for k in TABLE7_CHUNKS]
    for name in sweeps:
        argv = stages[name]
        assert argv[argv.index("--perturb") + 1] == "noise", name
    for name in ("eval-no-sa", "eval-mlp"):  # the MLP row of Table 7 reads its noise arm from here
        assert stages[name][stages[name].index("--perturb") + 1] == "all"


def test_an_early_fusion_recipe_gets_a_two_encoder_sa_pair(tmp_path: Path) -> None:
    """Early fusion has no ẑ to align: the SA comparison trains two late-fusion twins instead."""
    import shutil

    r = tmp_path / "recipes"
    shutil.copytree(default_recipes(), r)
    text = (r / "policy.yaml").read_text().replace("model:\n", "model:\n  goal_fusion: early\n", 1)
    (r / "policy.yaml").write_text(text.replace("sa_lambda: 1.0", "sa_lambda: 0.0"))
    stages = {s.name: s.argv for s in table_stages(DemoConfig(out=tmp_path, tables=True), r)}
    sa, nosa = stages["train-policy-sa"], stages["train-policy-nosa"]
    assert "model.goal_fusion=late" in sa and "model.sa_lambda=1" in sa
    assert "model.goal_fusion=late" in nosa and "model.sa_lambda=0" in nosa
    assert "eval-sa" in stages and "eval-no-sa" in stages
    for argv in (sa, nosa):  # twins of the planner-goal policy: trained on goals through the VAE, as it is
        assert "dataset.goal_recon.vae=vae" in argv
    default = {s.name for s in table_stages(DemoConfig(out=tmp_path, tables=True), default_recipes())}
    if "goal_fusion: early" not in (default_recipes() / "policy.yaml").read_text():
        assert "train-policy-sa" not in default and "train-policy-nosa" in default


def test_robustness_runs_the_perturbation_table_without_the_mlp_and_the_sweeps(tmp_path: Path) -> None:
    """--robustness: GEVRM, the oracle-goal policy and the SA twins under all five perturbations; the
    MLP policy and the Table 6/7 sweeps only with --tables (which implies --robustness)."""
    from gevrm_cli.demo import plan

    def perturb(stages: dict[str, list[str]], name: str) -> str:
        return stages[name][stages[name].index("--perturb") + 1]

    plain = {s.name: s.argv for s in plan(DemoConfig(out=tmp_path))}
    assert perturb(plain, "eval-gevrm") == "none" and perturb(plain, "eval-oracle-goals") == "none"
    assert not any(n.startswith(("train-policy-sa", "train-policy-nosa", "eval-no-sa")) for n in plain)

    rob = {s.name: s.argv for s in plan(DemoConfig(out=tmp_path, robustness=True))}
    twins = [n.removeprefix("train-") for n in rob if n.startswith(("train-policy-sa", "train-policy-nosa"))]
    assert twins and "eval-no-sa" in rob
    for name in ("eval-gevrm", "eval-oracle-goals", "eval-no-sa"):
        assert perturb(rob, name) == "all", name
    assert "train-policy-mlp" not in rob and not any(
        n.startswith(("eval-steps-", "eval-chunk-")) for n in rob
    )

    from gevrm_cli.demo.plan import write_table_recipes

    write_table_recipes(tmp_path, tables=False)  # only the recipes of the planned evals
    written = {p.name for p in tmp_path.glob("eval-*.yaml")}
    assert {"eval-no-sa.yaml", "eval-oracle-goals.yaml"} <= written and "eval-mlp.yaml" not in written
    assert not any(n.startswith(("eval-steps-", "eval-chunk-")) for n in written)

    cfg = DemoConfig(out=tmp_path, tables=True)
    full = {s.name for s in plan(cfg)}
    assert (
        cfg.robustness and set(rob) < full and {"train-policy-mlp", "eval-steps-10", "eval-chunk-4"} <= full
    )


def test_the_open_loop_sweep_executes_chunks_without_ensembling(tmp_path: Path) -> None:
    """Ensembling needs one action per query (GevrmPolicyConfig refuses it with action_chunk > 1): the
    demo's arms ensemble, the Table 7 rows execute each chunk's first k actions as predicted."""
    import yaml

    from gevrm_cli.demo.plan import write_eval_recipe, write_table_recipes

    write_eval_recipe(tmp_path)
    write_table_recipes(tmp_path)
    gevrm = yaml.safe_load((tmp_path / "eval-gevrm.yaml").read_text())["policy"]
    assert gevrm["ensemble"] == 0.1 and gevrm["action_chunk"] == 1
    for k in (1, 4):
        chunk = yaml.safe_load((tmp_path / f"eval-chunk-{k}.yaml").read_text())["policy"]
        assert chunk["action_chunk"] == k and "ensemble" not in chunk


def test_the_report_prints_each_perturbation_s_paired_delta_with_its_interval() -> None:
    """report.md's perturbation section shows `gevrm eval`'s paired Δ avg. length and 95 % interval per
    arm, not only each arm's own avg. length."""
    from gevrm_cli.demo.report import report_markdown

    def arm(avg: float) -> dict:
        return {"n": 50, "avg_len": avg, "avg_len_ci95": [avg - 0.1, avg + 0.1], "chain_sr": {"1": avg}}

    gevrm = {
        "arms": {"clean": arm(0.22), "shift": arm(0.10), "noise": arm(0.06)},
        "delta_vs_clean": {
            "shift": {"n_pairs": 50, "avg_len_delta": -0.12, "avg_len_delta_ci95": [-0.2406, 0.0006]},
            "noise": {"n_pairs": 50, "avg_len_delta": -0.16, "avg_len_delta_ci95": [-0.2626, -0.0574]},
        },
        "perturbed_average": {"avg_len": 0.08},
    }
    rep = {"quick": False, "run_dir": "/r", "seconds": 60.0, "goal_metrics": {}, "goal_quality": {},
           "config": {"eval_scene": "A", "train_scenes": "A"}, "eval": {"gevrm": gevrm}, "stages": [],
           "artifacts": {"rrd": "goals.rrd", "videos": [], "logs": "logs"}}  # fmt: skip
    md = report_markdown(rep)
    assert "| GEVRM | 0.22 | 0.10 | 0.06 | 0.08 |" in md
    assert "| GEVRM | -0.12 (-0.24, +0.00) | -0.16 (-0.26, -0.06) |" in md


def test_the_long_budget_guides_its_planner_arms_at_4_and_leaves_the_others_alone(tmp_path: Path) -> None:
    """DemoConfig.planner_cfg_scale reaches every planner-goal eval recipe (GEVRM, the twins, the
    sweeps), never the oracle-goal or state arms (GevrmPolicyConfig refuses it there); unset, the
    recipes leave the planner's own guidance."""
    import yaml

    from gevrm_cli.demo import planner_settings, write_eval_recipe, write_table_recipes
    from gevrm_cli.demo.plan import STATE_AGENT
    from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig

    def block(d: Path, name: str) -> dict:
        return yaml.safe_load((d / f"eval-{name}.yaml").read_text())["policy"]

    long = DemoConfig(out=tmp_path, budget="long")
    assert planner_settings(long) == {"cfg_scale": 4.0} and planner_settings(DemoConfig(out=tmp_path)) == {}
    for d, ps in ((tmp_path / "long", planner_settings(long)), (tmp_path / "default", {})):
        d.mkdir()
        write_eval_recipe(d, planner_settings=ps)
        write_eval_recipe(d, "oracle-goals", planner_settings=ps, goals="oracle")
        write_eval_recipe(d, "state", "policy_state", ps, **STATE_AGENT)
        write_table_recipes(d, planner_settings=ps)
        for name in ("gevrm", "no-sa", "steps-10", "chunk-2"):
            assert block(d, name).get("cfg_scale") == ps.get("cfg_scale"), (d, name)
        assert block(d, "steps-10")["planner_steps"] == 10
        for name in ("oracle-goals", "state"):
            b = block(d, name)
            assert "cfg_scale" not in b
            GevrmPolicyConfig(**{k: v for k, v in b.items() if k not in ("name",)})


def test_a_rerun_s_report_tells_its_own_time_from_the_stages_it_reused() -> None:
    """report.md's header gives this invocation's minutes and, when stages were reused, what all the
    stages took when they ran; a fresh run shows only its own time."""
    from gevrm_cli.demo.report import report_markdown

    def stage(name: str, seconds: float, status: str) -> dict:
        return {"name": name, "command": f"gevrm {name}", "seconds": seconds, "status": status,
                "log": f"logs/{name}.log", "returncode": 0, "reason": ""}  # fmt: skip

    rep = {"quick": False, "run_dir": "/r", "seconds": 120.0, "goal_metrics": {}, "goal_quality": {},
           "config": {"eval_scene": "A", "train_scenes": "A"}, "eval": {},
           "stages": [stage("collect", 600.0, "reused"), stage("train-policy", 1800.0, "reused"),
                      stage("eval-gevrm", 120.0, "done")],
           "artifacts": {"rrd": "goals.rrd", "videos": [], "logs": "logs"}}  # fmt: skip
    md = report_markdown(rep)
    assert "this invocation 2.0 min (2 of 3 stages reused); the stages' own times add up to 42.0 min" in md
    rep["stages"] = [stage("eval-gevrm", 120.0, "done")]
    md = report_markdown(rep)
    assert "— this invocation 2.0 min." in md and "add up to" not in md
