"""Closed-loop evaluation on the CALVIN protocol (`gevrm eval`), clean and under image perturbations.

* `sequences`: CALVIN's 1000 chains of 5 instructions and initial conditions, reproduced exactly.
* `policies`: the policy interface and the built-in policies (expert, random; module:Class plug-ins).
* `envs`: the `EvalEnv` interface and its adapters: `envs.builtin` (gevrm's pybullet mimic), `envs.calvin`
  (the real calvin_env, in process or via `envs.calvin_server` over a pickle-free pipe protocol).
* `rollout`: one chain (reset once, 5 subtasks of 360 steps, stop at the first failure).
* `config`: `EvalConfig`, what an evaluation runs.
* `worker`: one (arm, chain) unit and the `Worker` that runs units in one process.
* `store`: the records (chains*.jsonl), what --resume reuses, and the config key they are matched by.
* `runner`: `run_eval(EvalConfig) -> EvalResult`: orchestration over arms, workers and torchrun ranks.
* `report`: CALVIN's aggregation with Wilson intervals, paired deltas and the paper's tables.
* `arms`, `robustness`: which perturbations an arm applies at which severity; the severity table, mCE, figure.
* `start_perturb`, `language`, `chain_axes`, `probes`: the robot-init, object-swap and instruction axes,
  their per-chain setup, and what they show beyond success (did the policy listen, did it remember).
"""
