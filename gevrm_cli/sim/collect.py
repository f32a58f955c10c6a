"""Roll out the scripted experts as long-horizon play and write a CALVIN split folder.

Each episode starts from a random CALVIN initial condition (docs/calvin.md §2.2/§2.4) or a random block
layout (`TabletopEnv.random_scene_obs`) in one scene and chains ``tasks_per_episode`` feasible tasks
(`sim.play`), recording every 30 Hz step. The output is CALVIN's on-disk format (docs/calvin.md §1.1-1.7),
so `gevrm ingest calvin` and CALVIN's own loaders read it:

    OUT/training/episode_0000000.npz ...   one file per frame: rgb_static, rgb_gripper, actions,
                                            rel_actions, robot_obs, scene_obs (float64 like real files)
    OUT/training/ep_start_end_ids.npy       (n_episodes, 2) inclusive frame ids
    OUT/training/ep_lens.npy                (n_episodes,)
    OUT/training/scene_info.npy             pickled {"calvin_scene_A": [first, last], ...}
    OUT/training/statistics.yaml            robot_obs/scene_obs mean/std, act_min/max_bound
    OUT/training/lang_annotations/auto_lang_ann.npy   {"language": {"ann", "task"}, "info": {"episodes", "indx"}}
    OUT/training/collect.json               how it was made (config, per-task counts, versions)

``actions[t]`` is the TCP pose reached at t+1 plus the gripper command (as CALVIN's renderer made it),
``rel_actions[t] = to_relative_action(actions[t], robot_obs[t])``. Language windows span each solved
subtask, from its first frame to the frame where the oracle fired (end exclusive). No ``emb`` is
written (no sentence encoder is available offline). Episodes are staged under ``OUT/.staging`` and
renumbered into contiguous frame ids at the end, scenes in the order given; ``resume`` skips staged
episodes that completed.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.instructions import TRAIN_INSTRUCTIONS
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.sim import scene as sc
from gevrm_cli.task_table import TASK_NAMES
from gevrm_cli.utils import atomic_path, run_metadata, write_json

log = logging.getLogger(__name__)

MAX_REL_POS, MAX_REL_ORN = 0.02, 0.05


@dataclass
class CollectConfig:
    """Configuration of `collect_play`."""

    out: Path
    """Output folder; the split is written to OUT/<split>."""
    scenes: tuple[str, ...] = ("A", "B", "C")
    """Scenes to collect in (one contiguous frame-id range each, in this order)."""
    episodes: int = 10
    """Episodes per scene."""
    tasks_per_episode: int = 6
    """Subtasks chained in one play episode."""
    max_steps_per_task: int = 360
    """Step budget per subtask (CALVIN's EP_LEN)."""
    static_size: int = 200
    """Static camera resolution (CALVIN: 200)."""
    gripper_size: int = 84
    """Wrist camera resolution (CALVIN: 84)."""
    renderer: str = "tiny"
    """tiny (CPU) or egl."""
    split: str = "training"
    """Name of the split folder under OUT."""
    seed: int = 0
    """Seeds initial states, task choices and instructions; episode k of scene s is reproducible alone."""
    workers: int = 0
    """Worker processes (0 = in this process)."""
    resume: bool = False
    """Keep completed staged episodes of an interrupted run."""
    overwrite: bool = False
    """Replace an existing split folder."""
    mode: str = "play"
    """play: long-horizon play from random CALVIN or free block layouts (CALVIN's training data);
    chains: every episode starts from one of CALVIN's 192 evaluation start states, seeded exactly as
    `gevrm eval` seeds it, and chains up to ``tasks_per_episode`` feasible subtasks, stopping at the
    first failure -- demonstrations that match what evaluation asks for (first subtasks from start
    states), which short CPU runs need: play covers each task ~1.3 times per 8 episodes."""

    action_noise: float = 0.0
    """DART-style noise injection: Gaussian noise of this std (in normalised relative-action units,
    1 = 2 cm / 0.05 rad) is added to the arm part of each executed expert action, so the data visits
    states slightly off the expert's path; the expert's clean action is what gets recorded. 0: off."""
    labels: str = "realised"
    """realised: ``actions`` is the TCP pose reached at t+1 (the arm's actual motion); command: the
    pose the expert commanded (CALVIN's convention: ``rel_actions`` is the commanded relative action)."""

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.scenes = tuple(s.upper() for s in self.scenes)
        for s in self.scenes:
            if s not in sc.SCENES:
                raise ConfigError("scenes", s, f"expected some of {', '.join(sc.SCENES)}")
        if len(set(self.scenes)) != len(self.scenes):
            raise ConfigError("scenes", ",".join(self.scenes), "a scene is listed twice")
        for name in ("episodes", "tasks_per_episode", "max_steps_per_task", "static_size", "gripper_size"):
            if getattr(self, name) < 1:
                raise ConfigError(name, getattr(self, name), "must be >= 1")
        if self.workers < 0:
            raise ConfigError("workers", self.workers, "must be >= 0")
        if self.renderer not in ("tiny", "egl"):
            raise ConfigError("renderer", self.renderer, "expected tiny or egl")
        if self.resume and self.overwrite:
            raise ConfigError("resume", True, "cannot be combined with overwrite")
        if self.mode not in ("play", "chains"):
            raise ConfigError("mode", self.mode, "expected play or chains")
        if not 0.0 <= self.action_noise <= 1.0:
            raise ConfigError("action_noise", self.action_noise, "expected a std in [0, 1]")
        if self.labels not in ("realised", "command"):
            raise ConfigError("labels", self.labels, "expected realised or command")


@dataclass
class CollectResult:
    """What `collect_play` wrote."""

    split_dir: str
    episodes: int
    frames: int
    windows: int
    task_counts: dict[str, int]
    task_attempts: dict[str, int]
    scene_info: dict[str, list[int]]
    resumed_episodes: int = 0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def to_relative_action(actions: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
    """calvin_env's ``to_relative_action`` (docs/calvin.md §1.2): absolute target → normalised delta."""
    rel_pos = np.clip(actions[:3] - robot_obs[:3], -MAX_REL_POS, MAX_REL_POS) / MAX_REL_POS
    d_orn = (actions[3:6] - robot_obs[3:6] + np.pi) % (2 * np.pi) - np.pi
    rel_orn = np.clip(d_orn, -MAX_REL_ORN, MAX_REL_ORN) / MAX_REL_ORN
    return np.concatenate([rel_pos, rel_orn, actions[6:7]])


def frame_actions(
    robot_obs: np.ndarray, next_pose: np.ndarray, command: np.ndarray, labels: str = "realised"
) -> tuple[np.ndarray, np.ndarray]:
    """``(actions, rel_actions)`` of one frame: the absolute target (realised next pose or the
    commanded one) with the binarised gripper command, and its relative form."""
    g = float(command[6] > 0) * 2 - 1
    if labels == "command":
        target = np.concatenate(
            [robot_obs[:3] + command[:3] * MAX_REL_POS, robot_obs[3:6] + command[3:6] * MAX_REL_ORN]
        )
        target[3:6] = (target[3:6] + np.pi) % (2 * np.pi) - np.pi
    else:
        target = np.asarray(next_pose, dtype=np.float64)
    actions = np.concatenate([target, [g]]).astype(np.float64)
    return actions, to_relative_action(actions, robot_obs).astype(np.float64)


def _noise_fn(cfg: CollectConfig, scene: str, k: int):
    """The executed action for DART-style collection (None when ``action_noise`` is 0). Its own
    stream, so start states and task choices are those of the same episode without noise."""
    if cfg.action_noise <= 0:
        return None
    noise_rng = np.random.default_rng([cfg.seed, sc.SCENES.index(scene), k, 1])

    def noisy(action: np.ndarray) -> np.ndarray:
        out = np.array(action, dtype=np.float64, copy=True)
        out[:6] = np.clip(out[:6] + noise_rng.normal(0.0, cfg.action_noise, 6), -1.0, 1.0)
        return out

    return noisy


# ---------------------------------------------------------------------------- one episode

_ENVS: dict[tuple, Any] = {}


def _env_for(cfg: CollectConfig, scene: str):
    from gevrm_cli.sim.env import TabletopEnv

    key = (scene, cfg.static_size, cfg.gripper_size, cfg.renderer)
    if key not in _ENVS:
        _ENVS[key] = TabletopEnv(scene, cfg.static_size, cfg.gripper_size, cfg.renderer, seed=cfg.seed)
    return _ENVS[key]


def _stage_dir(cfg: CollectConfig, scene: str, k: int) -> Path:
    return cfg.out / ".staging" / f"{scene}_{k:05d}"


def rollout_episode(cfg: CollectConfig, scene: str, k: int) -> dict[str, Any]:
    """Roll out and stage episode ``k`` of ``scene``; returns its summary (also saved as done.json)."""
    from gevrm_cli.sim.expert import ScriptedExpert, expert_subtask
    from gevrm_cli.sim.play import feasible_tasks
    from gevrm_cli.sim.scene import calvin_initial_states

    stage = _stage_dir(cfg, scene, k)
    done = stage / "done.json"
    if done.is_file():
        return json.loads(done.read_text())
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    rng = np.random.default_rng([cfg.seed, sc.SCENES.index(scene), k])
    env = _env_for(cfg, scene)
    if cfg.mode == "chains":  # an evaluation start state, with CALVIN's own block slots and yaws
        states = calvin_initial_states()
        robot_obs, scene_obs = sc.state_for_initial_condition(
            scene, states[int(rng.integers(len(states)))], None
        )
    elif rng.random() < 0.5:  # CALVIN's evaluation start states (two table slots)...
        states = calvin_initial_states()
        robot_obs, scene_obs = sc.state_for_initial_condition(
            scene, states[int(rng.integers(len(states)))], rng
        )
    else:  # ...or blocks anywhere on the desk and shelves, for more varied play
        env.rng = np.random.default_rng(rng.integers(2**63))
        robot_obs, scene_obs = sc.DEFAULT_ROBOT_OBS.copy(), env.random_scene_obs()
    obs = env.reset(robot_obs, scene_obs)
    expert = ScriptedExpert(env)
    noise = _noise_fn(cfg, scene, k)
    frames: list[dict[str, np.ndarray]] = []
    windows: list[dict[str, Any]] = []
    attempts: list[str] = []
    last_task = None

    def record(obs_t: dict, action: np.ndarray) -> dict:
        return {
            "rgb_static": obs_t["rgb_obs"]["rgb_static"],
            "rgb_gripper": obs_t["rgb_obs"]["rgb_gripper"],
            "robot_obs": obs_t["robot_obs"].astype(np.float64),
            "scene_obs": obs_t["scene_obs"].astype(np.float64),
            "command": np.asarray(action, dtype=np.float64).copy(),
        }

    for _ in range(cfg.tasks_per_episode):
        options = [t for t in feasible_tasks(env) if t != last_task] or feasible_tasks(env)
        if not options:
            break
        task = options[int(rng.integers(len(options)))]
        attempts.append(task)
        last_task = task
        start_frame, solved_at = len(frames), None
        for o, a, nxt, solved in expert_subtask(env, expert, task, obs, cfg.max_steps_per_task, 90, noise):
            row = record(o, a)
            row["next_pose"] = nxt["robot_obs"][:6].copy()
            frames.append(row)
            if solved:
                solved_at = len(frames)
            obs = nxt
        if solved_at is None:
            break  # a failed subtask can leave the arm wedged: end the play episode here
        ann = TRAIN_INSTRUCTIONS[task][int(rng.integers(len(TRAIN_INSTRUCTIONS[task])))]
        windows.append({"start": start_frame, "end": solved_at, "task": task, "ann": ann})
    for t, row in enumerate(frames):
        actions, rel = frame_actions(row["robot_obs"], row["next_pose"], row["command"], cfg.labels)
        np.savez_compressed(
            stage / f"frame_{t:05d}.npz",
            rgb_static=row["rgb_static"],
            rgb_gripper=row["rgb_gripper"],
            actions=actions,
            rel_actions=rel,
            robot_obs=row["robot_obs"],
            scene_obs=row["scene_obs"],
        )
    summary = {"scene": scene, "episode": k, "frames": len(frames), "windows": windows, "attempts": attempts}
    with atomic_path(done) as tmp:
        tmp.write_text(json.dumps(summary))
    return summary


def _worker(args: tuple[CollectConfig, str, int]) -> dict[str, Any]:
    cfg, scene, k = args
    return rollout_episode(cfg, scene, k)


# ---------------------------------------------------------------------------- the whole split


def collect_play(cfg: CollectConfig, progress: Progress | None = None) -> CollectResult:
    """Collect ``cfg.episodes`` play episodes per scene and write the CALVIN split ``OUT/<split>``."""
    progress = ensure(progress)
    split = cfg.out / cfg.split
    if split.exists():
        if cfg.overwrite:
            shutil.rmtree(split)
        elif not cfg.resume or not (cfg.out / ".staging").is_dir():
            raise DatasetFormatError(split, "output exists (use --overwrite to replace it)")
    staging = cfg.out / ".staging"
    if staging.exists() and not cfg.resume:
        shutil.rmtree(staging)
    jobs = [(cfg, s, k) for s in cfg.scenes for k in range(cfg.episodes)]
    resumed = sum((_stage_dir(cfg, s, k) / "done.json").is_file() for _, s, k in jobs)
    progress.start(len(jobs), "collecting play episodes")
    summaries: dict[tuple[str, int], dict] = {}
    n_frames = 0
    if cfg.workers == 0:
        results = map(_worker, jobs)
        pool = None
    else:
        pool = mp.get_context("spawn").Pool(cfg.workers)
        results = pool.imap_unordered(_worker, jobs)
    try:
        for res in results:
            summaries[(res["scene"], res["episode"])] = res
            n_frames += res["frames"]
            progress.advance(1, frames=n_frames)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return _finalize(cfg, [summaries[(s, k)] for _, s, k in jobs], resumed)


def _finalize(cfg: CollectConfig, episodes: list[dict], resumed: int) -> CollectResult:
    split = cfg.out / cfg.split
    tmp_split = cfg.out / f".{cfg.split}.partial"
    if tmp_split.exists():
        shutil.rmtree(tmp_split)
    (tmp_split / "lang_annotations").mkdir(parents=True)
    fid = 0
    seg, scene_info = [], {}
    ann, task, indx = [], [], []
    counts = dict.fromkeys(TASK_NAMES, 0)
    attempts = dict.fromkeys(TASK_NAMES, 0)
    low: dict[str, list[np.ndarray]] = {"robot_obs": [], "scene_obs": [], "actions": []}
    for ep in episodes:
        if ep["frames"] == 0:
            continue
        stage = _stage_dir(cfg, ep["scene"], ep["episode"])
        start = fid
        for t in range(ep["frames"]):
            src = stage / f"frame_{t:05d}.npz"
            with np.load(src) as z:
                for key in low:
                    low[key].append(z[key])
            os.replace(src, tmp_split / f"episode_{fid:07d}.npz")
            fid += 1
        seg.append((start, fid - 1))
        name = f"calvin_scene_{ep['scene']}"
        scene_info.setdefault(name, [start, fid - 1])[1] = fid - 1
        for w in ep["windows"]:
            ann.append(w["ann"])
            task.append(w["task"])
            indx.append((start + w["start"], start + w["end"]))
            counts[w["task"]] += 1
        for a in ep["attempts"]:
            attempts[a] += 1
    if fid == 0:
        raise DatasetFormatError(cfg.out, "no frames were collected")
    seg_arr = np.array(seg, dtype=np.int64)
    np.save(tmp_split / "ep_start_end_ids.npy", seg_arr)
    np.save(tmp_split / "ep_lens.npy", seg_arr[:, 1] - seg_arr[:, 0] + 1)
    np.save(tmp_split / "scene_info.npy", scene_info, allow_pickle=True)
    lang = {"language": {"ann": ann, "task": task}, "info": {"episodes": [], "indx": indx}}
    np.save(tmp_split / "lang_annotations" / "auto_lang_ann.npy", lang, allow_pickle=True)
    (tmp_split / "statistics.yaml").write_text(yaml.safe_dump(_statistics(low), sort_keys=False))
    result = CollectResult(
        split_dir=str(split),
        episodes=len(seg),
        frames=fid,
        windows=len(ann),
        task_counts=counts,
        task_attempts=attempts,
        scene_info=scene_info,
        resumed_episodes=resumed,
    )
    cfg_dict = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    write_json(
        tmp_split / "collect.json", {"config": cfg_dict, "result": result.as_dict(), "meta": run_metadata()}
    )
    if split.exists():
        shutil.rmtree(split)
    os.replace(tmp_split, split)
    shutil.rmtree(cfg.out / ".staging", ignore_errors=True)
    return result


def _statistics(low: dict[str, list[np.ndarray]]) -> dict[str, Any]:
    """statistics.yaml in CALVIN's layout (docs/calvin.md §1.6)."""
    target = "calvin_models.calvin_agent.utils.transforms.NormalizeVector"
    out: dict[str, Any] = {}
    for key in ("robot_obs", "scene_obs"):
        x = np.stack(low[key])
        out[key] = [{"_target_": target, "mean": x.mean(0).tolist(), "std": x.std(0).tolist()}]
    acts = np.stack(low["actions"])
    out["act_min_bound"] = acts.min(0).tolist()
    out["act_max_bound"] = acts.max(0).tolist()
    return out
