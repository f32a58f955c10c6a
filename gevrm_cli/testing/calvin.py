"""Small format-faithful sample datasets made in code (for tests, bench/ scripts and bug reports).

``make_calvin_split`` writes a CALVIN split folder exactly as the real ones are laid out
(docs/calvin.md §1): per-frame ``episode_XXXXXXX.npz`` with float64 low-dim arrays, inclusive
``ep_start_end_ids.npy``, pickled ``scene_info.npy`` and ``auto_lang_ann.npy`` dicts, and
``statistics.yaml``. Images are smooth synthetic renders so compression behaves like sim data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml


def synthetic_frames(n: int, h: int, w: int, rng: np.random.Generator, phase: float = 0.0) -> np.ndarray:
    """(n, h, w, 3) uint8: a textured table with a moving block, like a simulator render (static
    texture from ``rng``, no per-frame sensor noise)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([xx / w * 120 + 60, yy / h * 80 + 80, np.full_like(xx, 140)], -1)
    base += rng.integers(0, 8, (h, w, 1)).astype(np.float32)  # table texture
    out = np.empty((n, h, w, 3), np.uint8)
    for t in range(n):
        img = base.copy()
        cx = int((0.2 + 0.6 * (0.5 + 0.5 * np.sin(phase + t * 0.15))) * w)
        cy = int((0.3 + 0.4 * (0.5 + 0.5 * np.cos(phase + t * 0.1))) * h)
        r = max(2, h // 10)
        img[max(0, cy - r) : cy + r, max(0, cx - r) : cx + r] = (200, 40, 40)
        out[t] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def to_relative_action(actions: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
    """calvin_env.utils.utils.to_relative_action (max_pos 0.02, max_orn 0.05)."""
    rel_pos = np.clip(actions[..., :3] - robot_obs[..., :3], -0.02, 0.02) / 0.02
    d_orn = (actions[..., 3:6] - robot_obs[..., 3:6] + np.pi) % (2 * np.pi) - np.pi
    rel_orn = np.clip(d_orn, -0.05, 0.05) / 0.05
    return np.concatenate([rel_pos, rel_orn, actions[..., 6:7]], -1)


def make_calvin_split(
    root: str | Path,
    segments: tuple[tuple[int, int], ...] = ((100, 159), (300, 371)),
    scene: str = "calvin_scene_D",
    static_size: int = 64,
    gripper_size: int = 32,
    n_lang_per_segment: int = 2,
    with_emb: bool = True,
    seed: int = 0,
) -> Path:
    """Write a tiny CALVIN split folder; returns its path."""
    root = Path(root)
    (root / "lang_annotations").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    all_robot, all_scene = [], []
    indx, ann, task = [], [], []
    tasks = ["open_drawer", "push_red_block_left", "turn_on_lightbulb", "move_slider_left"]
    for s_i, (a, b) in enumerate(segments):
        n = b - a + 1
        static = synthetic_frames(n, static_size, static_size, rng, phase=s_i)
        grip = synthetic_frames(n, gripper_size, gripper_size, rng, phase=s_i + 1)
        t = np.arange(n + 1)[:, None]
        pos = np.concatenate([0.1 * np.sin(t * 0.05), 0.1 * np.cos(t * 0.05), 0.5 + 0.01 * t / n], 1)
        orn = np.concatenate([np.full_like(pos[:, :1], np.pi - 0.01), 0.02 * np.sin(t * 0.1), 0.1 * t / n], 1)
        grip_cmd = np.where((t // 20) % 2 == 0, 1.0, -1.0)
        joints = rng.normal(0, 0.3, (n + 1, 7))
        robot = np.concatenate([pos, orn, (grip_cmd > 0) * 0.08, joints, grip_cmd], 1)
        scene_obs = np.concatenate(
            [
                rng.uniform(0, 0.2, (n + 1, 4)),
                rng.integers(0, 2, (n + 1, 2)),
                rng.normal(0, 0.1, (n + 1, 18)),
            ],
            1,
        )
        for i in range(n):
            actions = np.concatenate([robot[i + 1, :6], grip_cmd[i + 1]])  # actions[t] = pose at t+1
            np.savez_compressed(
                root / f"episode_{a + i:07d}.npz",
                rgb_static=static[i],
                rgb_gripper=grip[i],
                actions=actions.astype(np.float64),
                rel_actions=to_relative_action(actions, robot[i]).astype(np.float64),
                robot_obs=robot[i].astype(np.float64),
                scene_obs=scene_obs[i].astype(np.float64),
                depth_static=rng.uniform(0.5, 2, (static_size, static_size)).astype(np.float32),
                depth_gripper=rng.uniform(0.05, 0.5, (gripper_size, gripper_size)).astype(np.float32),
            )
        all_robot.append(robot[:n])
        all_scene.append(scene_obs[:n])
        for j in range(n_lang_per_segment):
            length = min(n, 33 + j * 7)
            s = a + int(rng.integers(0, n - length + 1))
            indx.append((s, s + length))  # end exclusive, as the annotator writes it
            tk = tasks[(s_i * n_lang_per_segment + j) % len(tasks)]
            task.append(tk)
            ann.append(tk.replace("_", " ") + (" please" if j % 2 else ""))
    seg = np.array(segments, dtype=np.int64)
    np.save(root / "ep_start_end_ids.npy", seg)
    np.save(root / "ep_lens.npy", seg[:, 1] - seg[:, 0] + 1)
    np.save(root / "scene_info.npy", {scene: [int(seg.min()), int(seg.max())]}, allow_pickle=True)
    lang: dict = {"language": {"ann": ann, "task": task}, "info": {"episodes": [], "indx": indx}}
    if with_emb:
        lang["language"]["emb"] = rng.normal(size=(len(ann), 1, 384)).astype(np.float32)
    np.save(root / "lang_annotations" / "auto_lang_ann.npy", lang, allow_pickle=True)
    robot_all, scene_all = np.concatenate(all_robot), np.concatenate(all_scene)
    st = {
        "robot_obs": [
            {
                "_target_": "calvin_models.calvin_agent.utils.transforms.NormalizeVector",
                "mean": robot_all.mean(0).tolist(),
                "std": robot_all.std(0).tolist(),
            }
        ],
        "scene_obs": [
            {
                "_target_": "calvin_models.calvin_agent.utils.transforms.NormalizeVector",
                "mean": scene_all.mean(0).tolist(),
                "std": scene_all.std(0).tolist(),
            }
        ],
        "act_min_bound": robot_all[:, :7].min(0).tolist(),
        "act_max_bound": robot_all[:, :7].max(0).tolist(),
    }
    (root / "statistics.yaml").write_text(yaml.safe_dump(st))
    return root


if __name__ == "__main__":  # python -m gevrm_cli.testing.calvin OUT_DIR: a sample CALVIN split
    import sys

    print(
        make_calvin_split(
            sys.argv[1] if len(sys.argv) > 1 else "runs/sample/training", static_size=200, gripper_size=84
        )
    )
