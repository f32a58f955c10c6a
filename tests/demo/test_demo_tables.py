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
