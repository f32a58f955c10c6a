"""GEVRM's goal-guided policy and closed loop (paper §4.2–4.3).

* ``configuration``: ``PolicyModelConfig`` (the network, saved in checkpoints) and ``GevrmPolicyConfig``
  (the closed loop: an eval recipe's ``policy:`` block, or the deprecated ``--checkpoint X.yaml`` file).
* ``modeling``: GEVRM's policy, the DDPM action head (``DiffusionPolicy``).
* ``networks``: what every head shares: encoders + state alignment + normaliser
  (``GoalConditionedPolicy``), the lowdim inputs, and the MLP head (``MLPPolicy``).
* ``agent``: Algorithm 1 (``GevrmPolicy``) around a ``GoalSource`` (``PlannerGoals`` here; oracle goals
  in ``evaluation.oracle_goals``).
* ``factory``: build and load networks, the planner and the agent.
"""
