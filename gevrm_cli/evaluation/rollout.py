"""One CALVIN chain, closed loop: reset once, five subtasks of up to 360 steps, stop at the first failure.

This is the inner loop of ``calvin_agent/evaluation/evaluate_policy.py`` (docs/calvin.md §2.1) with three
additions: perturbations of the pixels the policy sees (never the instruction, the state vectors or what
the oracle judges, docs/evaluation.md §2.1), an optional side-by-side video, and exceptions recorded as a
failed chain instead of ending the evaluation. The start-state and instruction axes (``edit`` and
``plan``) change where a chain starts and what it is told, never what the oracle judges.

    env = make_env(cfg)                                  # evaluation.envs
    result = run_chain(env, policy, chain=0, condition=cond, tasks=seq, arm="rotation",
                       perturber=Perturber("rotation", seed=123), policy_seed=7)
"""

from __future__ import annotations

import copy
import logging
import os
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gevrm_cli.errors import GevrmError
from gevrm_cli.evaluation.envs import EvalEnv
from gevrm_cli.evaluation.sequences import EP_LEN, VALIDATION_INSTRUCTIONS

if TYPE_CHECKING:
    from gevrm_cli.evaluation.policy_loader import Policy

log = logging.getLogger(__name__)


@dataclass
class ChainResult:
    """One (arm, chain) of an evaluation: plain data, one JSONL line."""

    arm: str
    chain: int
    tasks: list[str]
    initial_state: dict[str, Any]
    completed: int  # 0..5 subtasks solved in a row (CALVIN's per-chain result)
    steps: list[int] = field(default_factory=list)  # steps used per attempted subtask
    error: str | None = None
    policy_seed: int = 0
    perturb_seed: int | None = None
    perturb_params: list[Any] = field(default_factory=list)  # drawn at the first step of each subtask
    elapsed_s: float = 0.0
    start_hash: str | None = None  # `start_state_hash` of the first observation: equal across paired arms
    start_parts: dict[str, str] | None = None  # the same per part, for arms that change one part on purpose
    # robot_obs / scene_obs of the first observation: where an arm moved the arm or the blocks on purpose,
    # the contact solver leaves the other part ~1e-6 off, which its hash cannot tell from a real change
    start_state: dict[str, list[float]] | None = None
    subtasks: list[dict[str, Any]] = field(default_factory=list)  # instruction/object-swap arms: per subtask

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        if not out["subtasks"]:  # records of the other arms keep their fields
            del out["subtasks"]
        return out


def _plain(v: Any) -> Any:
    """JSON-safe copy of perturbation parameters (numpy scalars/arrays become Python values)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def start_state_hash(obs: dict[str, Any]) -> str:
    """sha256 (16 hex) of an observation's images (by camera name), ``robot_obs`` and ``scene_obs`` bytes."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(obs.get("rgb_obs", {})):
        img = np.ascontiguousarray(obs["rgb_obs"][name])
        h.update(f"{name}{img.shape}{img.dtype}".encode())
        h.update(img.tobytes())
    for key in ("robot_obs", "scene_obs"):
        if key in obs:
            h.update(key.encode())
            h.update(np.ascontiguousarray(obs[key], dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def start_state_parts(obs: dict[str, Any]) -> dict[str, str]:
    """`start_state_hash` of each part alone: ``images``, ``robot_obs`` and ``scene_obs``."""
    images = {"rgb_obs": obs.get("rgb_obs", {})}
    parts = {"images": start_state_hash(images)}
    for key in ("robot_obs", "scene_obs"):
        if key in obs:
            parts[key] = start_state_hash({"rgb_obs": {}, key: obs[key]})
    return parts


def instruction_for(task: str) -> str:
    """CALVIN's rule: element [0] of the validation annotations (docs/calvin.md §2.6); else the task name."""
    return VALIDATION_INSTRUCTIONS.get(task, task)


def check_action(action: Any) -> np.ndarray:
    """A fresh float64 (7,) array with the gripper at ±1 (docs/calvin.md §3.3, §3.9: in-place scaling)."""
    a = np.array(action, dtype=np.float64).reshape(-1)
    if a.shape != (7,):
        raise ValueError(f"policy returned an action of shape {np.shape(action)}, expected (7,)")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"policy returned a non-finite action {a.tolist()}")
    a[6] = 1.0 if a[6] > 0 else -1.0
    return a


def policy_view(obs: dict[str, Any], perturber: Any, cameras: tuple[str, ...]) -> dict[str, Any]:
    """The observation handed to the policy: perturbed pixels, untouched (copied) state vectors.

    Only ``rgb_obs[cam]`` for ``cam`` in ``cameras`` goes through the perturber; ``robot_obs`` and
    ``scene_obs`` are copies, so neither a perturbation nor a policy can change what the oracle sees.
    """
    rgb = {}
    for name, img in obs.get("rgb_obs", {}).items():
        rgb[name] = perturber(img.copy()) if perturber is not None and name in cameras else img.copy()
    view = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in obs.items() if k != "rgb_obs"}
    view["rgb_obs"] = rgb
    return view


class _Video:
    """Streams ``perturbed | clean`` frames of the static camera into an mp4 (written atomically)."""

    def __init__(self, path: Path, fps: int = 30) -> None:
        self.path, self.fps = path, fps
        self.tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
        self.writer: Any = None

    def add(self, seen: np.ndarray, clean: np.ndarray, label: str) -> None:
        import cv2

        frame = np.concatenate([seen, clean], axis=1)  # (H, 2W, 3)
        frame = np.ascontiguousarray(frame[:, :, ::-1])  # RGB -> BGR for OpenCV
        if frame.shape[0] >= 96:
            cv2.putText(
                frame, label, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA
            )
        if self.writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fourcc = cv2.VideoWriter_fourcc(*"mp4v")
            self.writer = cv2.VideoWriter(str(self.tmp), fourcc, self.fps, (frame.shape[1], frame.shape[0]))
        self.writer.write(frame)

    def close(self, keep: bool = True) -> None:
        if self.writer is None:
            return
        self.writer.release()
        if keep:
            os.replace(self.tmp, self.path)
        elif self.tmp.exists():
            self.tmp.unlink()


def run_chain(
    env: EvalEnv,
    policy: Policy,
    chain: int,
    condition: dict[str, Any],
    tasks: tuple[str, ...] | list[str],
    arm: str = "clean",
    perturber: Any = None,
    perturb_seed: int | None = None,
    policy_seed: int = 0,
    ep_len: int = EP_LEN,
    cameras: tuple[str, ...] = ("rgb_static",),
    video_path: Path | None = None,
    observer: Any = None,
    edit: Any = None,
    plan: list[dict[str, Any]] | None = None,
) -> ChainResult:
    """Run one chain; never raises for a policy or env failure (recorded in ``ChainResult.error``).

    ``observer`` (e.g. ``viz.rollout.RolloutLogger``) sees every step: ``start_chain(chain, tasks,
    arm=)``, ``log_step(step, seen_rgb, clean_rgb, goal_frame, action)``, ``log_subtask(task, ok)``,
    ``end_chain()``; it never changes what the policy sees. ``edit(robot_obs, scene_obs)`` changes the
    start state (``env.reset_to(condition, edit=edit)``); ``plan`` (`chain_axes.subtask_plan`) gives each
    subtask's instruction and other tasks whose oracle is watched too (recorded in ``subtasks``).
    """
    t0 = time.perf_counter()
    res = ChainResult(
        arm=arm,
        chain=chain,
        tasks=list(tasks),
        initial_state=dict(condition),
        completed=0,
        policy_seed=policy_seed,
        perturb_seed=perturb_seed,
    )
    video = _Video(video_path) if video_path is not None else None
    try:
        seed_fn = getattr(policy, "seed", None)
        if callable(seed_fn):
            seed_fn(policy_seed)
        # once per chain: subtasks continue from the previous end state
        obs = env.reset_to(condition) if edit is None else env.reset_to(condition, edit=edit)
        res.start_hash = start_state_hash(obs)
        res.start_parts = start_state_parts(obs)
        res.start_state = {
            k: np.asarray(obs[k], dtype=np.float64).round(9).tolist()
            for k in ("robot_obs", "scene_obs")
            if k in obs
        }
        plans = plan or [{} for _ in tasks]  # an arm that changes no instruction: CALVIN's prompts
        prompts = [p.get("instruction", instruction_for(t)) for p, t in zip(plans, tasks)]
        if observer is not None:
            observer.start_chain(chain, prompts, arm=arm)
        if perturber is not None:
            perturber.reset("episode")
        for k, task in enumerate(tasks):
            lang = prompts[k]
            check = plan[k].get("check", {}) if plan else {}
            entry = {key: v for key, v in plan[k].items() if key != "check"} if plan else None
            if entry is not None:
                res.subtasks.append(entry)
                entry.update({f"{label}_step": None for label in check})
            policy.reset()
            env.start_subtask()
            bind = getattr(policy, "bind", None)
            if callable(bind):
                bind(env.raw, task)
            if perturber is not None:
                # redraws per subtask unless resample="episode" (noise redraws every step anyway)
                perturber.reset("subtask")
                view = getattr(policy, "view_goals", None)
                if callable(view) and "rgb_static" in cameras:
                    # a copy: perturbing the goal frames must not use up the observations' random draws
                    view(copy.deepcopy(perturber))
            ok = False
            for step in range(ep_len):
                seen = policy_view(obs, perturber, cameras)
                if step == 0 and perturber is not None:
                    res.perturb_params.append(_plain(getattr(perturber, "params", None)))
                if video is not None and "rgb_static" in obs["rgb_obs"]:
                    video.add(
                        seen["rgb_obs"]["rgb_static"], obs["rgb_obs"]["rgb_static"], f"{k + 1}/5 {task}"
                    )
                action = check_action(policy.step(seen, lang))
                if observer is not None:
                    observer.log_step(
                        step, seen["rgb_obs"], obs["rgb_obs"], getattr(policy, "goal_frame", None), action
                    )
                obs = env.step(action)
                for label, other in check.items():  # the other oracles: first step each one holds
                    if entry is not None and entry[f"{label}_step"] is None and env.solved(other):
                        entry[f"{label}_step"] = step + 1
                if env.solved(task):
                    ok = True
                    res.steps.append(step + 1)
                    break
            if entry is not None:
                entry["solved"] = ok
                entry.update({f"{label}_solved": entry[f"{label}_step"] is not None for label in check})
            if observer is not None:
                observer.log_subtask(task, ok)
            if not ok:
                res.steps.append(ep_len)
                break
            res.completed += 1
    except GevrmError:
        raise  # a user-fixable setup problem (e.g. the expert on calvin_env) is one clear error, not N failures
    except Exception as e:  # a crashing policy or env is a failed chain, not a failed evaluation
        res.error = f"{type(e).__name__}: {e}"
        log.warning("chain %d (%s) failed with %s\n%s", chain, arm, res.error, traceback.format_exc())
    finally:
        if video is not None:
            video.close(keep=True)
        if observer is not None:
            observer.end_chain()
    res.elapsed_s = round(time.perf_counter() - t0, 3)
    return res
