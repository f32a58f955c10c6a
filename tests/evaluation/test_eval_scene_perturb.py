"""Scene-level perturbations of the builtin env: documented magnitudes, seeded per chain, restored, refused elsewhere."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation.arms import component_seed
from gevrm_cli.evaluation.runner import EvalConfig, run_eval
from gevrm_cli.sim import scene_perturb as sp
from gevrm_cli.sim.env import STATIC_EYE, STATIC_TARGET, TabletopEnv

RECORDING = "evaluation.evalfakes:RecordingPolicy"


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv(static_size=48, gripper_size=24)
    e.reset()
    yield e
    e.close()


def _eye_and_target(view: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    m = np.array(view).reshape(4, 4).T  # pybullet: column-major world -> camera
    r, t = m[:3, :3], m[:3, 3]
    eye = -r.T @ t
    return eye, eye - r[2] * np.linalg.norm(np.array(STATIC_EYE) - np.array(STATIC_TARGET))


def test_each_kind_changes_the_image_and_restore_brings_back_the_built_scene(env):
    base_s, base_g = env.render_static(), env.render_gripper()
    for kind in sp.SCENE_PERTURBATIONS:
        for level in (1, 5):
            sp.perturb(env, (kind,), {kind: 3}, level, env.get_scene_obs())
            img = env.render_static()
            assert not np.array_equal(img, base_s), (kind, level)
            sp.restore(env)
    np.testing.assert_array_equal(env.render_static(), base_s)
    np.testing.assert_array_equal(env.render_gripper(), base_g)


def test_camera_level_5_orbits_by_the_documented_angle(env):
    rec = sp.perturb(env, ("camera",), {"camera": 11}, 5, None)["params"]["camera"]
    assert abs(rec["orbit_deg"]) == 12.0 and abs(rec["tilt_deg"]) == 6.0 and abs(rec["roll_deg"]) == 6.0
    assert math.hypot(*rec["target_shift"][:2]) == pytest.approx(0.06)
    eye, _ = _eye_and_target(env._view)
    target = np.array(STATIC_TARGET) + np.array(rec["target_shift"])
    before, after = np.array(STATIC_EYE) - np.array(STATIC_TARGET), eye - target
    az = math.degrees(math.atan2(after[1], after[0]) - math.atan2(before[1], before[0]))
    assert az == pytest.approx(rec["orbit_deg"], abs=0.05)
    assert np.linalg.norm(after) == pytest.approx(
        np.linalg.norm(before), rel=1e-5
    )  # an orbit keeps the distance
    sp.restore(env)


def test_levels_scale_and_distractors_avoid_the_blocks(env):
    scene_obs = env.get_scene_obs()
    for level, count in zip(range(1, 6), (1, 2, 3, 4, 6)):
        objs = sp.sample("distractors", np.random.default_rng(level), level, scene_obs)["objects"]
        assert len(objs) == count
        for o in objs:
            for i in range(3):
                assert np.hypot(*(np.array(o["xy"]) - scene_obs[6 + 6 * i : 8 + 6 * i])) > 0.07
    turns = [sp.sample("lighting", np.random.default_rng(0), k)["direction"] for k in (1, 5)]
    d0 = np.array(sp.DEFAULT_LIGHT["lightDirection"]) / np.linalg.norm(sp.DEFAULT_LIGHT["lightDirection"])
    assert [math.degrees(math.acos(np.clip(np.dot(d0, t), -1, 1))) for t in turns] == pytest.approx(
        [10.0, 70.0]
    )
    swap = sp.sample("blocks", np.random.default_rng(0), 5)["colours"]
    from gevrm_cli.sim.scene import BLOCK_RGBA

    assert sorted(map(tuple, swap.values())) == sorted(BLOCK_RGBA.values())
    assert all(tuple(swap[b]) != BLOCK_RGBA[b] for b in swap)  # every block wears another's colour
    assert sp.level_of("paper") == 3


def _run(out: Path, **kw) -> tuple[list[dict], list[np.ndarray]]:
    from evaluation.evalfakes import RecordingPolicy

    cfg = EvalConfig(policy=RECORDING, chains=2, ep_len=2, static_size=32, gripper_size=0, out=out, **kw)
    run_eval(cfg)
    recs = [json.loads(line) for line in (out / "chains.jsonl").read_text().splitlines()]
    return recs, [o["rgb_obs"]["rgb_static"] for o, _ in RecordingPolicy.seen]


def test_same_seed_same_scene_other_chain_other_scene_and_clean_untouched(tmp_path: Path):
    a, a_img = _run(tmp_path / "a", perturb="camera+desk,distractors", severity="4")
    b, b_img = _run(tmp_path / "b", perturb="camera+desk,distractors", severity="4")
    assert [r["scene_perturb"] for r in a if r["arm"] != "clean"] == [
        r["scene_perturb"] for r in b if r["arm"] != "clean"
    ]
    for x, y in zip(a_img, b_img):
        np.testing.assert_array_equal(x, y)
    by = {(r["arm"], r["chain"]): r for r in a}
    s0, s1 = by[("camera+desk@4", 0)]["scene_perturb"], by[("camera+desk@4", 1)]["scene_perturb"]
    assert s0["kinds"] == ["camera", "desk"] and s0["level"] == 4
    assert s0["seeds"] == {"camera": component_seed(0, 0, "camera"), "desk": component_seed(0, 0, "desk")}
    assert s0["params"]["camera"] != s1["params"]["camera"]  # resampled per chain
    assert abs(s0["params"]["camera"]["orbit_deg"]) == 9.0 and s0["params"]["desk"]["tint"] == 0.6
    assert len(by[("distractors@4", 1)]["scene_perturb"]["params"]["distractors"]["objects"]) == 4
    assert "scene_perturb" not in by[("clean", 0)]
    # clean steps run after scene arms in the same env: they must see the built scene
    n = 2  # steps per chain
    arms = ["clean", "camera+desk@4", "distractors@4"]
    clean_chain1 = a_img[len(arms) * n : len(arms) * n + n]
    _, c_img = _run(tmp_path / "c", perturb="none")
    np.testing.assert_array_equal(clean_chain1[0], c_img[n])
    assert not np.array_equal(a_img[n], a_img[0])  # the scene arm saw a different world


def test_scene_perturbations_are_refused_outside_the_builtin_env(tmp_path: Path):
    with pytest.raises(ConfigError, match="need --env builtin") as e:
        EvalConfig(env="calvin", calvin_root=tmp_path, perturb="rotation,camera+lighting")
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="need --env builtin"):
        EvalConfig(env="evaluation.evalfakes:make_env", perturb="scene")
    assert EvalConfig(perturb="scene", severity="2").arms() == [
        "clean", "camera@2", "lighting@2", "desk@2", "blocks@2", "distractors@2"
    ]  # fmt: skip
