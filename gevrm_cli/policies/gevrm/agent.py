"""GEVRM's closed loop (paper §4.3, Algorithm 1): a goal source sets goals, the goal-guided policy tracks them.

Every ``replan_every`` (L_test = 20) control steps the goal source makes a plan: a clip of future
frames. With :class:`PlannerGoals` (GEVRM) the behavior planner generates it from the last
``condition_frames`` static-camera observations and the instruction. Between re-plans, local step l
uses frame l of the plan as the goal ``x_{l,goal}``, and the policy samples an action chunk from
``(z_t, ẑ_l)``. The first ``action_chunk`` (1–4) actions of each chunk are executed open loop (paper
Table 7), so the policy is queried every ``action_chunk`` steps.

``goals="oracle"`` replaces the planner by a recorded expert rollout of the same subtask from the
same start state (``evaluation.oracle_goals.OracleGoals``: it drives the simulator's scripted expert,
so it lives with evaluation): the frames the scripted expert saw become the goals, which bounds what
the policy alone can do.

Which frame of a plan is the goal is ``goal_select`` (recorded in results):
``next`` is Algorithm 1 literally (local step l tracks generated frame l, one step ahead);
``offset:k`` tracks the frame k steps ahead of now; ``hold`` holds the frame ``replan_every`` steps
after the plan's start for the whole interval (SuSIE's subgoal); ``final`` is the plan's last frame
(with oracle goals: the last frame of the subtask's training window, the frame before the step that
solves it). The policy should be trained on the same goal
distribution (``dataset.goal`` of its recipe: ``last`` for final, ``uniform`` 1..k otherwise).
``ensemble`` averages the overlapping predictions of the chunks queried at each step with ACT's
exponential weights (temporal ensembling, Zhao et al. 2023) instead of executing chunks open loop.
Perturbations are applied by the evaluation runner to the observation before
:meth:`GevrmPolicy.step` sees it, so planner and policy see the same pixels.

This is the wrapper the evaluator runs (``reset()``, ``step(obs, instruction)``, ``bind``, ``seed``);
``factory.load_agent`` builds it from a checkpoint or a gevrm YAML.
"""

# size: Algorithm 1 one env at a time and batched over lockstep envs (step_batch: one planner call,
# one policy forward) advance the same per-loop state, so the two stay in one class.
from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
import torch

from gevrm_cli.errors import MissingObservationError
from gevrm_cli.instructions import TASK_INPUTS
from gevrm_cli.policies.gevrm.algorithm1 import parse_goal_select
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig
from gevrm_cli.policies.gevrm.networks import GoalConditionedPolicy, lowdim_vector, preprocess_images


class GoalPlanner(Protocol):
    """What the closed loop needs from the behavior planner (``models.planner.Planner``).

    ``generator`` is one generator, or one per clip (batched planning across lockstep envs: row i then
    samples what a one-clip call with generator i samples)."""

    def generate(
        self,
        cond_frames: torch.Tensor,
        instructions: list[str],
        num_frames: int,
        steps: int | None = None,
        cfg_scale: float | None = None,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        frames: Sequence[int] | None = None,
    ) -> torch.Tensor: ...


class GoalSource(Protocol):
    """Where the frames of a plan come from: :class:`PlannerGoals`, or evaluation's ``OracleGoals``.

    Optional: ``plan_batch(histories, instructions, generators) -> list`` makes the plans of several
    closed loops sharing this source in one call (``GevrmPolicy.step_batch``); without it each plans alone.
    """

    kind: str
    """The ``goals`` setting it implements (planner | oracle)."""

    @property
    def stride(self) -> int:
        """Control steps between consecutive frames of a plan (and of the planner's condition frames)."""
        ...

    def reset(self) -> None:
        """Start of a subtask: forget what belongs to the last one."""

    def bind(self, env: Any, task: str) -> None:
        """Before each subtask, with the env at its start state (the oracle records its rollout here)."""

    def plan(
        self, history: Sequence[np.ndarray], instruction: str, generator: torch.Generator
    ) -> torch.Tensor:
        """The plan's future frames (M, H, W, 3) uint8, from the observation history (oldest first, the
        current frame last); ``generator`` is the agent's, so sampling is a pure function of the seed."""
        ...

    def fork(self) -> GoalSource:
        """A source with its own per-subtask state for another closed loop (``GevrmPolicy.fork``)."""
        ...


class PlannerGoals:
    """GEVRM's goals: clips the behavior planner generates from the last condition frames and the instruction."""

    kind = "planner"

    def __init__(self, planner: GoalPlanner, config: GevrmPolicyConfig) -> None:
        self.planner = planner
        self.config = config

    @property
    def stride(self) -> int:
        return self.config.plan_stride or 1

    def reset(self) -> None:
        pass  # a plan depends only on the history, which the agent keeps

    def bind(self, env: Any, task: str) -> None:
        pass

    def fork(self) -> PlannerGoals:
        return self  # no per-subtask state: forks share the planner

    def plan(
        self, history: Sequence[np.ndarray], instruction: str, generator: torch.Generator
    ) -> torch.Tensor:
        return self._generate([self._condition(history)], [instruction], self._generator(generator))[0]

    def plan_batch(
        self,
        histories: Sequence[Sequence[np.ndarray]],
        instructions: Sequence[str],
        generators: Sequence[torch.Generator],
    ) -> list[torch.Tensor]:
        """:meth:`plan` of several closed loops in one planner call (row i: history, instruction and
        agent generator i). Each row's planner seed is drawn from its own generator as :meth:`plan` draws
        it, so row i equals that loop's one-row plan up to float rounding of the batched networks."""
        gens = [self._generator(g) for g in generators]
        return self._generate([self._condition(h) for h in histories], list(instructions), gens)

    def _condition(self, history: Sequence[np.ndarray]) -> torch.Tensor:
        """(1, Tc, S, S, 3) uint8 condition frames of one history, at the planner's training size."""
        hist = list(history)[:: self.stride]  # condition frames as far apart as in training
        cond = torch.from_numpy(np.stack(hist))[None]  # (1, Tc, H, W, 3)
        size = self.config.planner_size
        if size is not None and tuple(cond.shape[2:4]) != (size, size):
            x = preprocess_images(cond[0], int(size))  # (Tc, 3, S, S); CALVIN frames are square
            cond = (x.permute(0, 2, 3, 1) * 255).round().to(torch.uint8)[None]
        return cond

    def _generate(
        self,
        conds: list[torch.Tensor],
        instructions: list[str],
        generator: torch.Generator | list[torch.Generator],
    ) -> list[torch.Tensor]:
        c = self.config
        # goal_select=final reads only the plan's last frame: decode that one (a 1-frame plan), and with
        # goal_residual the current frame's decoding before it
        final = parse_goal_select(c.goal_select)[0] == "final"
        now = c.condition_frames - 1
        frames = (([now] if c.goal_residual else []) + [c.goal_frames - 1]) if final else None
        clip = torch.as_tensor(
            self.planner.generate(
                torch.cat(conds),
                instructions,
                c.goal_frames,
                steps=c.planner_steps,
                cfg_scale=c.cfg_scale,
                generator=generator,
                frames=frames,
            )
        )
        decoded_now = clip[:, 0] if final else clip[:, now]
        # (B, M, H, W, 3): the generated future only (M = 1 with goal_select=final)
        future = clip[:, -1:] if final else clip[:, c.condition_frames :]
        if c.goal_residual:
            current = torch.cat(conds)[:, -1]  # (B, H, W, 3) uint8, the real current frame
            change = future.int() - decoded_now.int()[:, None]
            future = (current.int()[:, None] + change).clamp(0, 255).to(torch.uint8)
        return [future[b] for b in range(future.shape[0])]

    def _generator(self, agent_gen: torch.Generator) -> torch.Generator:
        """A generator on the planner's device, seeded from the agent's (one draw per plan)."""
        dev = getattr(self.planner, "device", torch.device("cpu"))
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=agent_gen, device=agent_gen.device))
        return torch.Generator(device=dev).manual_seed(seed)


def _camera_image(obs: dict[str, Any], camera: str, missing: str) -> np.ndarray:
    """``obs["rgb_obs"][camera]`` as uint8 (H, W, 3); ``missing`` says why the policy needs it."""
    try:
        img = obs["rgb_obs"][camera]
    except (KeyError, TypeError):
        raise MissingObservationError(f"obs has no rgb_obs.{camera}{missing}") from None
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(f"{camera} must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
    return img


def static_image(obs: dict[str, Any]) -> np.ndarray:
    """The static camera's uint8 (H, W, 3) frame of an observation (the only camera GEVRM uses)."""
    return _camera_image(obs, "rgb_static", " (the policy's camera)")


def wrist_image(obs: dict[str, Any]) -> np.ndarray:
    """The gripper (wrist) camera's uint8 (h, w, 3) frame, for a policy trained with ``wrist_camera``."""
    why = ": this policy reads the wrist camera (model.wrist_camera); render it (gevrm eval --gripper-size N, N > 0)"
    return _camera_image(obs, "rgb_gripper", why)


class GevrmPolicy:
    """Algorithm 1 around a trained goal-guided policy and a goal source.

    ``goals`` may be None only for a policy without images (the privileged-state baseline).
    ``task_vector(instruction)`` gives the ``task`` lowdim input (evaluation passes
    ``instructions.instruction_one_hot``); needed only when the model has that input.
    """

    def __init__(
        self,
        model: GoalConditionedPolicy,
        config: GevrmPolicyConfig,
        goals: GoalSource | None = None,
        task_vector: Callable[[str], np.ndarray] | None = None,
    ) -> None:
        if model.uses_images and goals is None:
            raise ValueError(
                f"goals={config.goals}: this policy tracks goal images and needs a goal source "
                "(PlannerGoals with a planner, or evaluation's OracleGoals for goals=oracle)"
            )
        if goals is not None and goals.kind != config.goals:
            raise ValueError(f"goals={config.goals}, but the goal source gives {goals.kind} goals")
        needs_task = TASK_INPUTS & set(model.config.lowdim)
        if needs_task and task_vector is None:
            key = sorted(needs_task)[0]
            raise ValueError(f"the model's lowdim input `{key}` needs task_vector (instruction -> one-hot)")
        if config.action_chunk > model.config.horizon:
            raise ValueError(
                f"action_chunk={config.action_chunk}: the policy predicts chunks of {model.config.horizon} actions"
            )
        self.model = model.eval()
        self.goals = goals
        self.task_vector = task_vector
        self.config = config
        self.device = torch.device(config.device)
        self.model.to(self.device)
        self.seed(config.seed)
        self.reset()

    @property
    def planner(self) -> GoalPlanner | None:
        """The behavior planner behind the goals, if any (results record its conditioning)."""
        return getattr(self.goals, "planner", None)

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
        self._pending: deque[np.ndarray] = deque()  # ensemble: chunks still covering future steps
        self._prev_robot: np.ndarray | None = None
        self.goal_frame: np.ndarray | None = None
        self.n_plans = 0
        self.n_queries = 0
        self.n_clamped = 0
        if self.goals is not None:
            self.goals.reset()

    def bind(self, env: Any, task: str) -> None:
        """Before each subtask: the goal source sees the env at the start state (goals=oracle records
        the scripted expert's rollout there)."""
        if self.goals is not None and self.model.uses_images:  # the state baseline needs no goal images
            self.goals.bind(env, task)

    def view_goals(self, perturb: Callable[[np.ndarray], np.ndarray]) -> None:
        """After ``bind``, once the subtask's image perturbation is drawn: a goal source with a ``view``
        (goals=oracle with ``oracle_perturbed``) shows its frames through ``perturb``."""
        view = getattr(self.goals, "view", None)
        if callable(view) and self.model.uses_images:
            view(perturb)

    def describe(self) -> dict[str, Any]:
        c = self.config
        return {
            "name": "gevrm",
            "kind": self.model.config.kind,
            "image_conditioned": self.model.uses_images,
            "goals": c.goals,
            "planner": c.planner,
            "replan_every": c.replan_every,
            "goal_select": c.goal_select,
            "goal_residual": c.goal_residual,
            "goal_frames": c.goal_frames,
            "condition_frames": c.condition_frames,
            "condition_unit": "pixel frames",
            "temperature": c.temperature,
            "ensemble": c.ensemble,
            "lowdim": list(self.model.config.lowdim),
            "wrist_camera": bool(getattr(self.model.config, "wrist_camera", False)),
            "action_chunk": c.action_chunk,
            "sampling_steps": c.sampling_steps,
            "precision": "bf16" if getattr(self.model, "inference_dtype", None) is torch.bfloat16 else "fp32",
            "privileged": c.goals == "oracle",
        }

    # ---------------------------------------------------------------- the loop
    def fork(self) -> GevrmPolicy:
        """Another closed loop on the same networks (its own history, goals, queue and sampler)."""
        goals = self.goals.fork() if self.goals is not None else None
        # type(self): lockstep batches only members of one class, so a subclass's forks stay that class
        return type(self)(self.model, self.config, goals, task_vector=self.task_vector)

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        """One control step of Algorithm 1 → a (7,) action (gripper ±1 when the model binarises it)."""
        img = static_image(obs)
        lowdim = self._lowdim(obs, instruction)
        wrist = self._wrist(obs)
        if self._advance(img, instruction):
            self._queue.extend(self._query(img, lowdim, wrist))
        return self._pop()

    @classmethod
    def step_batch(
        cls, members: list[GevrmPolicy], obs: list[dict[str, Any]], instructions: list[str]
    ) -> np.ndarray:
        """One control step of each member (forks sharing one model) → (B, 7): one planner call for the
        members due to re-plan (when they share a goal source with ``plan_batch``, as planner forks do),
        then one batched policy forward for the members whose queue is empty. Each row draws its noise
        from its member's own generator, in the order :meth:`step` draws it, so a row equals that
        member's :meth:`step` up to float rounding of the batched networks."""
        model = members[0].model
        if any(m.model is not model or m.config != members[0].config for m in members):
            raise ValueError("step_batch needs forks of one GevrmPolicy (same model and config)")
        imgs = [static_image(o) for o in obs]  # validate every row before any member's state moves
        lows = [m._lowdim(o, ins) for m, o, ins in zip(members, obs, instructions)]
        wrists = [members[0]._wrist(o) for o in obs]
        need = [i for i, m in enumerate(members) if m._observe(imgs[i])]
        due = [i for i in need if members[i]._plan_due()]
        if due:
            cls._plan_rows([members[i] for i in due], [instructions[i] for i in due])
        if need:
            chunks = cls._query_rows(
                [members[i] for i in need],
                [imgs[i] for i in need],
                [lows[i] for i in need],
                [wrists[i] for i in need],
            )
            for i, chunk in zip(need, chunks):
                members[i]._queue.extend(chunk)
        return np.stack([m._pop() for m in members])

    def _advance(self, img: np.ndarray, instruction: str) -> bool:
        """Book-keeping before the action of this step (re-planning when due); True when the policy
        must be queried."""
        if not self._observe(img):
            return False
        if self._plan_due():
            self._set_plan(self._plan(instruction, img))
        return True

    def _observe(self, img: np.ndarray) -> bool:
        """Append ``img`` to the history; True when the queue is empty (the policy must be queried)."""
        if not self._history:
            for _ in range(self._history.maxlen or 1):  # pad the history with the first frame
                self._history.append(img)
        else:
            self._history.append(img)
        return not self._queue

    def _plan_due(self) -> bool:
        """Whether this query needs a new plan first (no plan yet, or replan_every steps since the last)."""
        return self.model.uses_images and (
            self._goals is None or self._since_plan >= self.config.replan_every
        )

    def _set_plan(self, goals: torch.Tensor) -> None:
        self._goals = goals
        self._since_plan = 0

    def _pop(self) -> np.ndarray:
        self._since_plan += 1
        self._t += 1
        return self._queue.popleft()

    def _wrist(self, obs: dict[str, Any]) -> np.ndarray | None:
        """The wrist camera's frame when the model reads it (validated on every step, used on queries)."""
        return wrist_image(obs) if getattr(self.model.config, "wrist_camera", False) else None

    def _wrist_kwargs(self, imgs: list[np.ndarray | None]) -> dict[str, torch.Tensor]:
        """``sample``'s wrist argument, passed only to a model that reads it (so a model wrapper
        written for the static camera alone keeps working)."""
        if not getattr(self.model.config, "wrist_camera", False):
            return {}
        x = torch.from_numpy(np.stack(imgs))  # type: ignore[arg-type]
        return {"wrist": preprocess_images(x, self.model.config.wrist_size).to(self.device)}

    def _lowdim(self, obs: dict[str, Any], instruction: str) -> torch.Tensor | None:
        """The model's lowdim inputs from the observation, in training order (train.policy.PolicyDataset)."""
        keys = self.model.config.lowdim
        if not keys:
            return None
        robot = np.asarray(obs["robot_obs"], dtype=np.float64)
        prev, self._prev_robot = self._prev_robot, robot.copy()  # None on a subtask's first step
        vec = lowdim_vector(
            keys,
            robot,
            prev,
            np.asarray(obs["scene_obs"], dtype=np.float64)
            if {"scene_obs", "block_offsets", "target_offset"} & set(keys)
            else None,
            self.task_vector(instruction) if TASK_INPUTS & set(keys) else None,  # type: ignore[misc]
        )
        return torch.from_numpy(vec)[None].to(self.device)

    def _plan(self, instruction: str, img: np.ndarray) -> torch.Tensor:
        """Goals {x_{m,goal}} of a new plan as (M, 3, S, S) floats in [0, 1] (``img`` is history[-1])."""
        self.n_plans += 1
        frames = self.goals.plan(self._history, instruction, self._gen)  # type: ignore[union-attr]
        return self._goal_images(frames)

    def _goal_images(self, frames: torch.Tensor) -> torch.Tensor:
        return preprocess_images(torch.as_tensor(frames), self.model.config.image_size).to(self.device)

    @staticmethod
    def _plan_rows(members: list[GevrmPolicy], instructions: list[str]) -> None:
        """New plans for ``members`` (all due): one ``plan_batch`` call when they share a goal source
        that has one, else one :meth:`_plan` each."""
        source = members[0].goals
        batch = getattr(source, "plan_batch", None)
        if len(members) == 1 or not callable(batch) or any(m.goals is not source for m in members):
            for m, ins in zip(members, instructions):
                m._set_plan(m._plan(ins, m._history[-1]))
            return
        plans = batch([m._history for m in members], instructions, [m._gen for m in members])
        for m, frames in zip(members, plans):
            m.n_plans += 1
            m._set_plan(m._goal_images(frames))

    def _stride(self) -> int:
        return self.goals.stride if self.goals is not None else 1

    def _goal_for_query(self) -> torch.Tensor:
        """This query's goal (3, S, S) from the current plan; records it and whether it was clamped."""
        c = self.config
        if self._goals is None:
            raise RuntimeError("_query before _plan")
        n_future, stride = len(self._goals), self._stride()
        j = c.goal_index(self._since_plan, n_future, stride)
        ahead = c.goal_steps_ahead(self._since_plan)
        self.n_clamped += int(ahead is not None and -(-ahead // stride) > n_future)
        goal = self._goals[j]
        self.goal_frame = (goal.permute(1, 2, 0).clamp(0, 1) * 255).round().byte().cpu().numpy()
        return goal

    @torch.no_grad()
    def _query(
        self, img: np.ndarray, lowdim: torch.Tensor | None = None, wrist: np.ndarray | None = None
    ) -> list[np.ndarray]:
        """Sample a chunk for (x_t, x_{l,goal}); return the first ``action_chunk`` actions in order."""
        c = self.config
        x = goal = None
        if self.model.uses_images:
            goal = self._goal_for_query()[None]
            x = preprocess_images(torch.from_numpy(img)[None], self.model.config.image_size).to(self.device)
        chunk = self.model.sample(
            x,
            goal,
            steps=c.sampling_steps,
            temperature=c.temperature,
            generator=self._gen,
            lowdim=lowdim,
            **self._wrist_kwargs([wrist]),
        )[0]  # (H, A), un-normalised, gripper not yet binarised
        self.n_queries += 1
        if c.ensemble is None:
            out = self.model.postprocess(chunk[None])[0].cpu().double().numpy()
            return [out[i].copy() for i in range(c.action_chunk)]
        return self._ensembled(chunk)

    def _ensembled(self, chunk: torch.Tensor) -> list[np.ndarray]:
        """ACT temporal ensembling: chunk q predicted steps t_q .. t_q + H - 1; at step t average the
        predictions for t, the oldest weighted most (w_i = exp(-m i)). ``chunk``: (H, A) un-normalised."""
        c = self.config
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
        members: list[GevrmPolicy],
        imgs: list[np.ndarray],
        lows: list[torch.Tensor | None],
        wrists: list[np.ndarray | None] | None = None,
    ) -> list[list[np.ndarray]]:
        """:meth:`_query` for several members in one forward (row i: member i's goal and generator)."""
        first, c = members[0], members[0].config
        model = first.model
        x = goal = None
        if model.uses_images:
            goal = torch.stack([m._goal_for_query() for m in members])
            x = preprocess_images(torch.from_numpy(np.stack(imgs)), model.config.image_size).to(first.device)
        lowdim = torch.cat(lows) if lows and lows[0] is not None else None  # type: ignore[arg-type]
        gens = [m._gen for m in members]
        chunk = model.sample(
            x,
            goal,
            steps=c.sampling_steps,
            temperature=c.temperature,
            generator=gens,
            lowdim=lowdim,
            **first._wrist_kwargs(wrists or [None] * len(members)),
        )
        for m in members:
            m.n_queries += 1
        if c.ensemble is not None:  # one forward; each member averages its own chunk history
            return [m._ensembled(chunk[b]) for b, m in enumerate(members)]
        out = model.postprocess(chunk).cpu().double().numpy()  # (B, H, A)
        return [[out[b, i].copy() for i in range(c.action_chunk)] for b in range(len(members))]


__all__ = ["GevrmPolicy", "GoalPlanner", "GoalSource", "PlannerGoals", "static_image", "wrist_image"]
