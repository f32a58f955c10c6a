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
