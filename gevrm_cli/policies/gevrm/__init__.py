"""GEVRM's goal-guided policy and closed loop (paper §4.2–4.3).

* ``configuration``: ``PolicyModelConfig`` (the network, saved in checkpoints) and ``GevrmPolicyConfig``
  (the closed loop: an eval recipe's ``policy:`` block, or the deprecated ``--checkpoint X.yaml`` file).
* ``modeling``: encoders + state alignment + normaliser (``GoalConditionedPolicy``), the MLP head.
* ``diffusion``: the DDPM action head (``DiffusionPolicy``).
* ``agent``: Algorithm 1 (``GevrmPolicy``) around a ``GoalSource`` (``PlannerGoals`` here; oracle goals
  in ``evaluation.oracle_goals``).
* ``factory``: build and load networks, the planner and the agent.
"""
