"""GEVRM's closed loop (paper §4.3, Algorithm 1): the planner sets goals, the goal-guided policy tracks them.

Every ``replan_every`` (L_test = 20) control steps the behavior planner generates a clip of future
frames from the last ``condition_frames`` static-camera observations and the instruction; between
re-plans, local step l uses generated frame l as the goal ``x_{l,goal}``, and the policy samples an
action chunk from ``(z_t, ẑ_l)``. The first ``action_chunk`` (1–4) actions of each chunk are
executed open loop (paper Table 7), so the policy is queried every ``action_chunk`` steps.

``goals="oracle"`` replaces the planner by a recorded expert rollout of the same subtask from the
same start state (taken in ``bind(env, task)``): the frames the scripted expert saw become the goals,
which bounds what the policy alone can do. Perturbations are applied by the evaluation runner to
the observation before :meth:`GevrmPolicy.step` sees it, so planner and policy see the same pixels.

This is the wrapper the evaluator runs (``reset()``, ``step(obs, instruction)``, ``bind``, ``seed``);
loading checkpoints is done by ``gevrm_cli.train.policy.load_gevrm_policy``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
import torch

from gevrm_cli.models.policy_base import GoalConditionedPolicy, preprocess_images


class GoalPlanner(Protocol):
    """What the closed loop needs from the behavior planner (``models.planner.Planner``)."""

    def generate(
        self,
        cond_frames: torch.Tensor,
        instructions: list[str],
        num_frames: int,
        steps: int | None = None,
        cfg_scale: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor: ...


@dataclass
class GevrmPolicyConfig:
    """Test-time settings of GEVRM (appendix "GEVRM test hyperparameters")."""

    checkpoint: str = ""
    """Policy checkpoint (a `gevrm train policy` checkpoint or run folder)."""
    planner: str | None = None
    """Planner checkpoint (needed for goals=planner)."""
    goals: Literal["planner", "oracle"] = "planner"
    """planner: generated goals (GEVRM); oracle: frames of a recorded expert rollout (upper bound)."""
    replan_every: int = 20
    """L_test: control steps between goal generations (fixed_interval_number 20)."""
    condition_frames: int = 5
    """History frames given to the planner (condition_frame_length 5)."""
    goal_frames: int = 17
    """Frames the planner generates in total, condition frames included (paper: 51)."""
    planner_steps: int | None = None
    """Planner sampling steps (None: the planner checkpoint's default; paper 50)."""
    cfg_scale: float | None = None
    """Planner text guidance scale (None: the planner's default)."""
    planner_size: int | None = None
    """Resize observations to this square size for the planner (None: the planner's training size, if known)."""
    goal_offset: int = 0
    """Local step l tracks generated frame l + goal_offset (Algorithm 1: 0)."""
    sampling_steps: int | None = None
    """Reverse diffusion steps of the policy (None: all K = 20 training steps)."""
    temperature: float = 1.0
    """Noise scale inside the policy sampler (Eq. 6: 1; SuSIE's CALVIN eval: 0)."""
    action_chunk: int = 1
    """Actions executed open loop per policy query (1–4, at most the model's horizon)."""
    oracle_max_steps: int = 360
    """Longest expert rollout recorded for goals=oracle (CALVIN EP_LEN)."""
    seed: int = 0
    """Seed of the planner and policy samplers (reset per chain by seed())."""
    device: str = "cpu"
    """torch device of both networks."""

    def __post_init__(self) -> None:
        if self.replan_every < 1 or self.action_chunk < 1 or self.oracle_max_steps < 1:
            raise ValueError("replan_every, action_chunk and oracle_max_steps must be >= 1")
        if self.condition_frames < 1 or self.goal_frames <= self.condition_frames:
            raise ValueError(
                f"goal_frames={self.goal_frames}, condition_frames={self.condition_frames}: "
                "need 1 <= condition_frames < goal_frames"
            )
        if self.goal_offset < 0 or self.temperature < 0:
            raise ValueError("goal_offset and temperature must be >= 0")


def _static(obs: dict[str, Any]) -> np.ndarray:
    try:
        img = obs["rgb_obs"]["rgb_static"]
    except (KeyError, TypeError):
        raise ValueError("obs has no rgb_obs.rgb_static (the policy uses the static camera only)") from None
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(f"rgb_static must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
    return img


class GevrmPolicy:
    """Algorithm 1 around a trained goal-guided policy (and a planner for goals=planner)."""

    def __init__(
        self, model: GoalConditionedPolicy, config: GevrmPolicyConfig, planner: GoalPlanner | None = None
    ) -> None:
        if config.goals == "planner" and planner is None:
            raise ValueError("goals=planner needs a planner (or use goals=oracle)")
        if config.action_chunk > model.config.horizon:
            raise ValueError(
                f"action_chunk={config.action_chunk}: the policy predicts chunks of {model.config.horizon} actions"
            )
        self.model = model.eval()
        self.planner = planner
        self.config = config
        self.device = torch.device(config.device)
        self.model.to(self.device)
        self._oracle: list[np.ndarray] | None = None
        self.seed(config.seed)
        self.reset()

    # ---------------------------------------------------------------- evaluator hooks
    def seed(self, seed: int) -> None:
        """Make the samplers a pure function of (seed, chain), whatever worker runs the chain."""
        self._gen = torch.Generator(device=self.device).manual_seed(int(seed))

    def reset(self) -> None:
        """Start of a subtask: forget history, goals and queued actions (the oracle rollout too)."""
        self._history: deque[np.ndarray] = deque(maxlen=self.config.condition_frames)
        self._queue: deque[np.ndarray] = deque()
        self._goals: torch.Tensor | None = None  # (M, 3, S, S) float goals of the current plan
        self._since_plan = 0
        self._t = 0
        self._oracle = None
        self.n_plans = 0
        self.n_queries = 0

    def bind(self, env: Any, task: str) -> None:
        """goals=oracle: record the scripted expert solving ``task`` from the current state, then restore it."""
        if self.config.goals != "oracle":
            return
        from gevrm_cli.sim.expert import ScriptedExpert

        start = env.get_obs()
        robot, scene = np.array(start["robot_obs"], copy=True), np.array(start["scene_obs"], copy=True)
        expert = ScriptedExpert(env)
        expert.reset(task)
        frames, obs = [_static(start).copy()], start
        for _ in range(self.config.oracle_max_steps):
            obs = env.step(expert.act(obs))[0]
            frames.append(_static(obs).copy())
            if expert.done:
                break
        env.reset(robot_obs=robot, scene_obs=scene)
        self._oracle = frames

    def describe(self) -> dict[str, Any]:
        c = self.config
        return {
            "name": "gevrm",
            "kind": self.model.config.kind,
            "goals": c.goals,
            "planner": c.planner,
            "replan_every": c.replan_every,
            "action_chunk": c.action_chunk,
            "sampling_steps": c.sampling_steps,
            "privileged": c.goals == "oracle",
        }

    def fork(self) -> GevrmPolicy:
        """Another closed loop on the same networks (its own history, goals, queue and sampler)."""
        return GevrmPolicy(self.model, self.config, planner=self.planner)

    # ---------------------------------------------------------------- the loop
    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        """One control step of Algorithm 1 → a (7,) action (gripper ±1 when the model binarises it)."""
        img = _static(obs)
        if self._advance(img, instruction):
            self._queue.extend(self._query(img))
        return self._pop()

    @classmethod
    def step_batch(
        cls, members: list[GevrmPolicy], obs: list[dict[str, Any]], instructions: list[str]
    ) -> np.ndarray:
        """One control step of each member (forks sharing one model) → (B, 7), with one batched policy
        forward for the members whose queue is empty. Planning stays per member (every replan_every steps).
        Each row draws its noise from its member's own generator, so a row equals that member's
        :meth:`step` up to float rounding of the batched matmuls."""
        model = members[0].model
        if any(m.model is not model or m.config != members[0].config for m in members):
            raise ValueError("step_batch needs forks of one GevrmPolicy (same model and config)")
        imgs = [_static(o) for o in obs]  # validate every row before any member's state moves
        need = [i for i, m in enumerate(members) if m._advance(imgs[i], instructions[i])]
        if need:
            chunks = cls._query_rows([members[i] for i in need], [imgs[i] for i in need])
            for i, chunk in zip(need, chunks):
                members[i]._queue.extend(chunk)
        return np.stack([m._pop() for m in members])

    def _advance(self, img: np.ndarray, instruction: str) -> bool:
        """Book-keeping before the action of this step; True when the policy must be queried."""
        if not self._history:
            for _ in range(self.config.condition_frames):  # pad the history with the first frame
                self._history.append(img)
        else:
            self._history.append(img)
        if self._queue:
            return False
        if self._goals is None or self._since_plan >= self.config.replan_every:
            self._goals = self._plan(instruction)
            self._since_plan = 0
        return True

    def _pop(self) -> np.ndarray:
        self._since_plan += 1
        self._t += 1
        return self._queue.popleft()

    def _plan(self, instruction: str) -> torch.Tensor:
        """Goals {x_{m,goal}} ~ P_φ(· | x_t, g) as (M, 3, S, S) floats in [0, 1]."""
        c = self.config
        n_future = c.goal_frames - c.condition_frames
        self.n_plans += 1
        if c.goals == "oracle":
            if self._oracle is None:
                raise RuntimeError("goals=oracle needs bind(env, task) before the first step")
            idx = [min(self._t + 1 + m, len(self._oracle) - 1) for m in range(n_future)]
            future = np.stack([self._oracle[i] for i in idx])  # (M, H, W, 3)
            frames = torch.from_numpy(future)
        else:
            cond = torch.from_numpy(np.stack(list(self._history)))[None]  # (1, Tc, H, W, 3)
            size = c.planner_size or getattr(getattr(self.planner, "train_clips", None), "size", None)
            if size is not None and tuple(cond.shape[2:4]) != (size, size):
                x = preprocess_images(cond[0], int(size))  # (Tc, 3, S, S); CALVIN frames are square
                cond = (x.permute(0, 2, 3, 1) * 255).round().to(torch.uint8)[None]
            gen = self._planner_generator()
            clip = self.planner.generate(  # type: ignore[union-attr]
                cond,
                [instruction],
                c.goal_frames,
                steps=c.planner_steps,
                cfg_scale=c.cfg_scale,
                generator=gen,
            )
            frames = torch.as_tensor(clip)[0, c.condition_frames :]  # (M, H, W, 3): generated future only
        return preprocess_images(frames, self.model.config.image_size).to(self.device)

    def _planner_generator(self) -> torch.Generator | None:
        dev = getattr(self.planner, "device", torch.device("cpu"))
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=self._gen, device=self._gen.device))
        return torch.Generator(device=dev).manual_seed(seed)

    @torch.no_grad()
    def _query(self, img: np.ndarray) -> list[np.ndarray]:
        """Sample a chunk for (x_t, x_{l,goal}); return the first ``action_chunk`` actions in order."""
        if self._goals is None:
            raise RuntimeError("_query before _plan")
        c = self.config
        goal = self._goals[min(self._since_plan + c.goal_offset, len(self._goals) - 1)][None]
        x = preprocess_images(torch.from_numpy(img)[None], self.model.config.image_size).to(self.device)
        chunk = self.model.sample(
            x, goal, steps=c.sampling_steps, temperature=c.temperature, generator=self._gen
        )
        chunk = self.model.postprocess(chunk)[0].cpu().double().numpy()  # (H, A)
        self.n_queries += 1
        return [chunk[i].copy() for i in range(c.action_chunk)]

    @staticmethod
    @torch.no_grad()
    def _query_rows(members: list[GevrmPolicy], imgs: list[np.ndarray]) -> list[list[np.ndarray]]:
        """:meth:`_query` for several members in one forward (row i: member i's goal and generator)."""
        first, c = members[0], members[0].config
        goal = torch.stack(
            [m._goals[min(m._since_plan + c.goal_offset, len(m._goals) - 1)] for m in members]  # type: ignore[index]
        )
        size = first.model.config.image_size
        x = preprocess_images(torch.from_numpy(np.stack(imgs)), size).to(first.device)
        gens = [m._gen for m in members]
        chunk = first.model.sample(x, goal, steps=c.sampling_steps, temperature=c.temperature, generator=gens)
        chunk = first.model.postprocess(chunk).cpu().double().numpy()  # (B, H, A)
        for m in members:
            m.n_queries += 1
        return [[chunk[b, i].copy() for i in range(c.action_chunk)] for b in range(len(members))]


__all__ = ["GevrmPolicy", "GevrmPolicyConfig", "GoalPlanner"]
