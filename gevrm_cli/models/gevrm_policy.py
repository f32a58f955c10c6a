"""GEVRM's closed loop (paper §4.3, Algorithm 1): the planner sets goals, the goal-guided policy tracks them.

Every ``replan_every`` (L_test = 20) control steps the behavior planner generates a clip of future
frames from the last ``condition_frames`` static-camera observations and the instruction; between
re-plans, local step l uses generated frame l as the goal ``x_{l,goal}``, and the policy samples an
action chunk from ``(z_t, ẑ_l)``. The first ``action_chunk`` (1–4) actions of each chunk are
executed open loop (paper Table 7), so the policy is queried every ``action_chunk`` steps.

``goals="oracle"`` replaces the planner by a recorded expert rollout of the same subtask from the
same start state (taken in ``bind(env, task)``): the frames the scripted expert saw become the goals,
which bounds what the policy alone can do. An oracle "plan" starts at the policy's *progress* along
that rollout (the recorded frame nearest to the current image), not at the policy's clock.

Which frame of a plan is the goal is ``goal_select`` (recorded in results):
``next`` is Algorithm 1 literally (local step l tracks generated frame l, one step ahead);
``offset:k`` tracks the frame k steps ahead of now; ``hold`` holds the frame ``replan_every`` steps
after the plan's start for the whole interval (SuSIE's subgoal); ``final`` is the plan's last frame
(with oracle goals: the subtask's final frame). The policy should be trained on the same goal
distribution (``dataset.goal`` of its recipe: ``last`` for final, ``uniform`` 1..k otherwise).
``ensemble`` averages the overlapping predictions of the chunks queried at each step with ACT's
exponential weights (temporal ensembling, Zhao et al. 2023) instead of executing chunks open loop. Perturbations are applied by the evaluation runner to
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

from gevrm_cli.models.policy_base import GoalConditionedPolicy, preprocess_images, robot_delta, task_one_hot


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
    goal_frames: int = 51
    """Frames the planner generates in total, condition frames included (paper: 51, 15 latents)."""
    planner_steps: int | None = None
    """Planner sampling steps (None: the planner checkpoint's default; paper 50)."""
    cfg_scale: float | None = None
    """Planner text guidance scale (None: the planner's default)."""
    planner_size: int | None = None
    """Resize observations to this square size for the planner (None: the planner's training size, if known)."""
    plan_stride: int | None = None
    """Control steps between consecutive planner frames (None: the planner's training clips'
    ``frame_interval``, else 1).
    Condition frames are taken this far apart and goal offsets (counted in control steps, as the policy
    was trained) are converted to generated-frame indices with it."""
    goal_offset: int = 0
    """Local step l tracks generated frame l + goal_offset (Algorithm 1: 0), for goal_select=next."""
    goal_select: str = "next"
    """Which frame of a plan is the goal: next | hold | final | offset:k (module docstring)."""
    ensemble: float | None = None
    """Temporal ensembling weight m (ACT: 0.01; weights exp(-m·i), i = 0 the oldest prediction);
    None executes ``action_chunk`` actions of each chunk open loop. Needs action_chunk = 1."""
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
        select, k = parse_goal_select(self.goal_select)
        if self.ensemble is not None and (self.ensemble < 0 or self.action_chunk != 1):
            raise ValueError(f"ensemble={self.ensemble}: needs ensemble >= 0 and action_chunk=1")
        # Algorithm 1 must never run past its plan: every local step of the re-plan interval needs its
        # own generated frame (else the goal is clamped at, or behind, the present).
        future = self.goal_frames - self.condition_frames
        need = {"next": self.replan_every + self.goal_offset, "offset": self.replan_every - 1 + k}.get(
            select, self.replan_every if select == "hold" else 1
        )
        if self.plan_stride is not None and self.plan_stride < 1:
            raise ValueError(f"plan_stride={self.plan_stride}: must be >= 1")
        stride = self.plan_stride or 1
        if self.goals == "planner" and future * stride < need:
            raise ValueError(
                f"goal_frames={self.goal_frames} - condition_frames={self.condition_frames} = {future} "
                f"generated frames (x plan_stride {stride} steps), but goal_select={self.goal_select} "
                f"with replan_every={self.replan_every} needs {need} steps: raise goal_frames or lower replan_every"
            )

    def goal_steps_ahead(self, since_plan: int) -> int | None:
        """Control steps after the plan's start whose frame is the goal at local step ``since_plan``
        (None: the plan's last frame)."""
        select, k = parse_goal_select(self.goal_select)
        return {
            "next": since_plan + 1 + self.goal_offset,
            "offset": since_plan + k,
            "hold": self.replan_every,
            "final": None,
        }[select]

    def goal_index(self, since_plan: int, n_future: int, stride: int = 1) -> int:
        """Index into the plan's future frames of the goal at local step ``since_plan`` (clamped)."""
        ahead = self.goal_steps_ahead(since_plan)
        if ahead is None:
            return n_future - 1
        j = -(-ahead // stride) - 1  # the first generated frame at or after that step
        return max(0, min(j, n_future - 1))


def parse_goal_select(text: str) -> tuple[str, int]:
    """``next`` | ``hold`` | ``final`` | ``offset:k`` → (kind, k)."""
    if text in ("next", "hold", "final"):
        return text, 0
    kind, _, k = text.partition(":")
    if kind == "offset" and k.isdigit() and int(k) >= 1:
        return "offset", int(k)
    raise ValueError(f"goal_select={text!r}: expected next, hold, final or offset:k with k >= 1")


def _static(obs: dict[str, Any]) -> np.ndarray:
    try:
        img = obs["rgb_obs"]["rgb_static"]
    except (KeyError, TypeError):
        raise ValueError("obs has no rgb_obs.rgb_static (the policy uses the static camera only)") from None
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(f"rgb_static must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
    return img


def _small(img: np.ndarray) -> np.ndarray:
    """A 16x16 float copy of a frame, for the oracle's nearest-frame progress search."""
    import cv2

    return cv2.resize(img, (16, 16), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def _task_for(instruction: str) -> np.ndarray:
    """The privileged task input: the one-hot of the CALVIN task the instruction names."""
    from gevrm_cli.sim.lang import task_for_instruction

    return task_one_hot(task_for_instruction(instruction) or "")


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
        self._history: deque[np.ndarray] = deque(
            maxlen=(self.config.condition_frames - 1) * self._stride() + 1
        )
        self._queue: deque[np.ndarray] = deque()
        self._goals: torch.Tensor | None = None  # (M, 3, S, S) float goals of the current plan
        self._since_plan = 0
        self._t = 0
        self._oracle = None
        self._oracle_small: np.ndarray | None = None
        self._progress = 0
        self._pending: deque[np.ndarray] = deque()  # ensemble: chunks still covering future steps
        self._prev_robot: np.ndarray | None = None
        self.goal_frame: np.ndarray | None = None
        self.n_plans = 0
        self.n_queries = 0
        self.n_clamped = 0

    def bind(self, env: Any, task: str) -> None:
        """goals=oracle: record the scripted expert solving ``task`` from the current state, then restore it."""
        if self.config.goals != "oracle" or not self.model.uses_images:
            return  # the state baseline needs no goal images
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
        self._oracle_small = np.stack([_small(f) for f in frames])

    def describe(self) -> dict[str, Any]:
        c = self.config
        return {
            "name": "gevrm",
            "kind": self.model.config.kind,
            "goals": c.goals,
            "planner": c.planner,
            "replan_every": c.replan_every,
            "goal_select": c.goal_select,
            "goal_frames": c.goal_frames,
            "condition_frames": c.condition_frames,
            "condition_unit": "pixel frames",
            "temperature": c.temperature,
            "ensemble": c.ensemble,
            "lowdim": list(self.model.config.lowdim),
            "action_chunk": c.action_chunk,
            "sampling_steps": c.sampling_steps,
            "privileged": c.goals == "oracle",
        }

    # ---------------------------------------------------------------- the loop
    def fork(self) -> GevrmPolicy:
        """Another closed loop on the same networks (its own history, goals, queue and sampler)."""
        return GevrmPolicy(self.model, self.config, planner=self.planner)

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        """One control step of Algorithm 1 → a (7,) action (gripper ±1 when the model binarises it)."""
        img = _static(obs)
        lowdim = self._lowdim(obs, instruction)
        if self._advance(img, instruction):
            self._queue.extend(self._query(img, lowdim))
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
        lows = [m._lowdim(o, ins) for m, o, ins in zip(members, obs, instructions)]
        need = [i for i, m in enumerate(members) if m._advance(imgs[i], instructions[i])]
        if need:
            chunks = cls._query_rows(
                [members[i] for i in need], [imgs[i] for i in need], [lows[i] for i in need]
            )
            for i, chunk in zip(need, chunks):
                members[i]._queue.extend(chunk)
        return np.stack([m._pop() for m in members])

    def _advance(self, img: np.ndarray, instruction: str) -> bool:
        """Book-keeping before the action of this step; True when the policy must be queried."""
        if not self._history:
            for _ in range(self._history.maxlen or 1):  # pad the history with the first frame
                self._history.append(img)
        else:
            self._history.append(img)
        if self._queue:
            return False
        if self.model.uses_images and (self._goals is None or self._since_plan >= self.config.replan_every):
            self._goals = self._plan(instruction, img)
            self._since_plan = 0
        return True

    def _pop(self) -> np.ndarray:
        self._since_plan += 1
        self._t += 1
        return self._queue.popleft()

    def _lowdim(self, obs: dict[str, Any], instruction: str) -> torch.Tensor | None:
        """The model's lowdim inputs from the observation, in training order (train.policy.PolicyDataset)."""
        keys = self.model.config.lowdim
        if not keys:
            return None
        robot = np.asarray(obs["robot_obs"], dtype=np.float64)
        prev = robot if self._prev_robot is None else self._prev_robot
        self._prev_robot = robot.copy()
        parts = []
        for key in keys:
            if key == "robot_obs":
                parts.append(robot)
            elif key == "scene_obs":
                parts.append(np.asarray(obs["scene_obs"], dtype=np.float64))
            elif key == "robot_delta":
                parts.append(robot_delta(robot, prev))
            elif key == "task":
                parts.append(_task_for(instruction))
        return torch.from_numpy(np.concatenate(parts).astype(np.float32))[None].to(self.device)

    def _plan(self, instruction: str, img: np.ndarray) -> torch.Tensor:
        """Goals {x_{m,goal}} ~ P_φ(· | x_t, g) as (M, 3, S, S) floats in [0, 1]."""
        c = self.config
        n_future = c.goal_frames - c.condition_frames
        self.n_plans += 1
        if c.goals == "oracle":
            if self._oracle is None or self._oracle_small is None:
                raise RuntimeError("goals=oracle needs bind(env, task) before the first step")
            # progress: the nearest recorded frame at or after the last one (monotone, so a policy
            # that hovers does not jump back along the demonstration)
            d = ((self._oracle_small[self._progress :] - _small(img)) ** 2).mean(axis=(1, 2, 3))
            self._progress += int(np.argmin(d))
            last = len(self._oracle) - 1
            if parse_goal_select(c.goal_select)[0] == "final":
                idx = [last] * n_future
            else:
                idx = [min(self._progress + 1 + m, last) for m in range(n_future)]
            future = np.stack([self._oracle[i] for i in idx])  # (M, H, W, 3)
            frames = torch.from_numpy(future)
        else:
            hist = list(self._history)[:: self._stride()]  # condition frames as far apart as in training
            cond = torch.from_numpy(np.stack(hist))[None]  # (1, Tc, H, W, 3)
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

    def _stride(self) -> int:
        if self.config.goals != "planner":
            return 1
        if self.config.plan_stride is not None:
            return self.config.plan_stride
        return int(getattr(getattr(self.planner, "train_clips", None), "frame_interval", 1) or 1)

    def _planner_generator(self) -> torch.Generator | None:
        dev = getattr(self.planner, "device", torch.device("cpu"))
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=self._gen, device=self._gen.device))
        return torch.Generator(device=dev).manual_seed(seed)

    def _goal_for_query(self) -> torch.Tensor:
        """This query's goal (3, S, S) from the current plan; records it and whether it was clamped."""
        c = self.config
        if self._goals is None:
            raise RuntimeError("_query before _plan")
        n_future, stride = len(self._goals), self._stride() if c.goals == "planner" else 1
        j = c.goal_index(self._since_plan, n_future, stride)
        ahead = c.goal_steps_ahead(self._since_plan)
        self.n_clamped += int(ahead is not None and -(-ahead // stride) > n_future)
        goal = self._goals[j]
        self.goal_frame = (goal.permute(1, 2, 0).clamp(0, 1) * 255).round().byte().cpu().numpy()
        return goal

    @torch.no_grad()
    def _query(self, img: np.ndarray, lowdim: torch.Tensor | None = None) -> list[np.ndarray]:
        """Sample a chunk for (x_t, x_{l,goal}); return the first ``action_chunk`` actions in order."""
        c = self.config
        x = goal = None
        if self.model.uses_images:
            goal = self._goal_for_query()[None]
            x = preprocess_images(torch.from_numpy(img)[None], self.model.config.image_size).to(self.device)
        chunk = self.model.sample(
            x, goal, steps=c.sampling_steps, temperature=c.temperature, generator=self._gen, lowdim=lowdim
        )[0]  # (H, A), un-normalised, gripper not yet binarised
        self.n_queries += 1
        if c.ensemble is None:
            out = self.model.postprocess(chunk[None])[0].cpu().double().numpy()
            return [out[i].copy() for i in range(c.action_chunk)]
        # ACT temporal ensembling: chunk q predicted steps t_q .. t_q + H - 1; at step t average the
        # predictions for t, the oldest weighted most (w_i = exp(-m i)).
        self._pending.append(chunk.cpu().double().numpy())
        while len(self._pending) > self.model.config.horizon:
            self._pending.popleft()
        n = len(self._pending)
        preds = np.stack([ch[n - 1 - i] for i, ch in enumerate(self._pending)])  # oldest first
        w = np.exp(-c.ensemble * np.arange(n))
        avg = (w[:, None] * preds).sum(0) / w.sum()
        out = self.model.postprocess(torch.from_numpy(avg)[None, None])[0, 0].double().numpy()
        return [out.copy()]

    @staticmethod
    @torch.no_grad()
    def _query_rows(
        members: list[GevrmPolicy], imgs: list[np.ndarray], lows: list[torch.Tensor | None]
    ) -> list[list[np.ndarray]]:
        """:meth:`_query` for several members in one forward (row i: member i's goal and generator)."""
        first, c = members[0], members[0].config
        if c.ensemble is not None:  # each member averages its own chunk history: no shared forward
            return [m._query(img, low) for m, img, low in zip(members, imgs, lows)]
        model = first.model
        x = goal = None
        if model.uses_images:
            goal = torch.stack([m._goal_for_query() for m in members])
            x = preprocess_images(torch.from_numpy(np.stack(imgs)), model.config.image_size).to(first.device)
        lowdim = torch.cat(lows) if lows and lows[0] is not None else None  # type: ignore[arg-type]
        gens = [m._gen for m in members]
        chunk = model.sample(
            x, goal, steps=c.sampling_steps, temperature=c.temperature, generator=gens, lowdim=lowdim
        )
        out = model.postprocess(chunk).cpu().double().numpy()  # (B, H, A)
        for m in members:
            m.n_queries += 1
        return [[out[b, i].copy() for i in range(c.action_chunk)] for b in range(len(members))]


__all__ = ["GevrmPolicy", "GevrmPolicyConfig", "GoalPlanner", "parse_goal_select"]
