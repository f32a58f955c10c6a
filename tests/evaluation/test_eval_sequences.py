"""CALVIN's chain list and initial-condition mapping, against the vectors of calvin.md §2.2 and §2.4."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from gevrm_cli.evaluation import sequences as S


def test_frozen_chain_list_matches_calvin_hash_and_vectors() -> None:
    chains = S.get_sequences(1000)
    assert len(chains) == 1000
    assert S.sequences_sha256(chains) == S.SEQUENCES_SHA256
    s0, q0 = chains[0]
    assert s0 == {"led": 1, "lightbulb": 1, "slider": "left", "drawer": "open", "red_block": "slider_left",
                  "blue_block": "table", "pink_block": "slider_right", "grasped": 0}  # fmt: skip
    assert q0 == ("rotate_blue_block_right", "move_slider_right", "lift_red_block_slider", "place_in_slider",
                  "turn_off_lightbulb")  # fmt: skip
    assert chains[1][1] == (
        "turn_off_led",
        "push_into_drawer",
        "lift_blue_block_drawer",
        "place_in_slider",
        "close_drawer",
    )
    assert chains[999][1] == (
        "move_slider_right",
        "turn_on_lightbulb",
        "push_pink_block_left",
        "open_drawer",
        "push_into_drawer",
    )
    counts = Counter(t for _, seq in chains for t in seq)
    assert (
        counts["place_in_slider"] == 398
        and counts["open_drawer"] == 379
        and counts["lift_pink_block_drawer"] == 17
    )
    # callers get fresh dicts: mutating one never changes the next call
    chains[0][0]["led"] = 7
    assert S.get_sequences(1000)[0][0]["led"] == 1


def test_sampler_regenerates_the_frozen_list_for_sampled_states() -> None:
    """The sampler itself (not just the shipped file): per-state sampling and the seed-0 shuffle."""
    states = S.initial_states()
    assert len(states) == 192
    counts = S.state_counts(1000)
    assert counts[:40] == [6] * 40 and counts[40:] == [5] * 152
    # Where each unshuffled entry lands: the same legacy shuffle applied to indices.
    perm = list(range(1000))
    np.random.RandomState(0).shuffle(perm)
    frozen = S.get_sequences(1000)
    starts = np.cumsum([0, *counts])
    by_unshuffled = {perm[k]: frozen[k] for k in range(1000)}
    for i in (0, 1, 39, 40, 117, 191):
        seqs = S._sequences_for_state(states[i], counts[i], i)
        for j, seq in enumerate(seqs):
            state, fseq = by_unshuffled[starts[i] + j]
            assert state == states[i] and fseq == seq


def test_check_sequence_rules() -> None:
    st = dict(S.initial_states()[0])  # led 0, bulb 0, slider right, drawer closed, red table, blue table...
    st.update(red_block="table", blue_block="table", pink_block="table")
    # stack_block needs exactly one other block on the table: two → two branches match → rejected
    assert not S.check_sequence(st, ("lift_red_block_table", "stack_block"))
    st.update(pink_block="slider_left")
    assert S.check_sequence(st, ("lift_red_block_table", "stack_block", "unstack_block"))
    assert not S.check_sequence(st, ("open_drawer", "close_drawer"))  # same category twice
    assert not S.check_sequence(st, ("close_drawer",))  # drawer is closed


def test_eval_chains_is_a_prefix_of_the_protocol() -> None:
    assert S.eval_chains(10) == S.get_sequences(1000)[:10]
    with pytest.raises(ValueError, match="chains"):
        S.eval_chains(0)


def test_fnv1_and_calvin_initial_state_vectors() -> None:
    assert S.fnv1_32(b"test") == 3698262380
    assert S.fnv1_32("test") == 3910690890
    chains = S.get_sequences(1000)
    assert S.calvin_seed(chains[0][0]) == 2138410836
    assert S.calvin_seed(chains[1][0]) == 2685153213
    robot, scene = S.calvin_scene_state(chains[0][0])
    np.testing.assert_allclose(scene[[11, 17, 23]], [1.885941, 1.488143, 1.468399], atol=1e-6)
    np.testing.assert_allclose(scene[12:14], [0.229995, -0.119995], atol=1e-6)  # the slots were swapped
    assert robot[14] == 1.0 and scene[0] == 0.28 and scene[1] == 0.22 and scene[3] == 0.088
    st2 = {"led": 0, "lightbulb": 1, "slider": "right", "drawer": "closed", "red_block": "table",
           "blue_block": "slider_right", "pink_block": "slider_left", "grasped": 0}  # fmt: skip
    assert S.calvin_seed(st2) == 4009425464
    _, scene2 = S.calvin_scene_state(st2)
    np.testing.assert_allclose(scene2[[11, 17, 23]], [1.491214, 1.610703, 1.545227], atol=1e-6)
    np.testing.assert_allclose(scene2[6:8], [0.05, -0.12], atol=1e-6)


def test_instructions_cover_every_task() -> None:
    assert set(S.VALIDATION_INSTRUCTIONS) == set(S.TASK_NAMES) and len(S.TASK_NAMES) == 34
    assert S.VALIDATION_INSTRUCTIONS["lift_red_block_drawer"] == "Take the red block from the drawer"
