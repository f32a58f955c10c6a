"""Closed-loop evaluation on the CALVIN protocol (`gevrm eval`), clean and under image perturbations.

* `sequences`: CALVIN's 1000 chains of 5 instructions and initial conditions, reproduced exactly.
* `policies`: the policy interface and the built-in policies (expert, random; module:Class plug-ins).
* `rollout`: one chain (reset once, 5 subtasks of 360 steps, stop at the first failure).
* `runner`: `run_eval(EvalConfig) -> EvalResult` over arms, workers, torchrun ranks and --resume.
* `report`: CALVIN's aggregation with Wilson intervals, paired deltas and the paper's tables.
* `calvin_env_adapter`: the real calvin_env, in process or over a pickle-free pipe protocol.
"""
