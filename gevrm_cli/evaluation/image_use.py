"""Which arms cannot change what an image-blind policy does, so ``--perturb profile`` need not run them.

The image perturbations (shift, rotation, color, occlusion, noise, ``module:fn``) change only the
pixels the policy is shown, and the builtin env's scene perturbations (camera, lighting, desk, blocks,
distractors) change only what is rendered (distractors have no collision shape, block hues leave the
physics alone; `sim.scene_perturb`). A policy that reads no image (the scripted expert, the random
policy, the privileged-state baselines, or a ``module:Class`` / ``ws://`` policy whose ``describe()``
says ``image_conditioned: False``) acts on such an arm exactly as on the clean one, chain by chain: the
same start states and seeds give the same records. A profile of such a policy therefore runs only the
axes it can feel (robot-init, instruction, object-swap) and reports the visual axes as equal to clean
by construction; an explicit ``--perturb rotation`` still runs what it names.
"""

from __future__ import annotations

from typing import Any

from gevrm_cli.evaluation.arms import parse_arm, scene_kinds
from gevrm_cli.evaluation.language import input_use
from gevrm_cli.perturb import PERTURBATIONS

NOT_RUN = "the policy reads no images, so they equal clean by construction"


def _image_rule(policy: dict[str, Any], name: str, cls: str) -> tuple[bool, str] | None:
    if name == "expert" or cls.endswith("ScriptedExpert"):
        return False, "the scripted expert reads the simulator"
    if name == "random" or cls.endswith("RandomPolicy"):
        return False, "the random policy ignores its input"
    if policy.get("kind") in ("state", "state_diffusion"):
        return False, f"kind {policy['kind']}: a privileged-state baseline"
    if name == "gevrm" or policy.get("kind"):
        return True, "its encoders read the static camera"
    return None


def image_use(policy: dict[str, Any] | None) -> dict[str, Any]:
    """Whether the policy (its identity, as in results.json) reads camera images: True, False or None
    (unknown: a ``ws://`` or ``module:Class`` policy whose ``describe()`` does not say)."""
    return input_use(policy, "image_conditioned", _image_rule)


def visual_only(arm: str) -> bool:
    """True when every perturbation of ``arm`` changes only images (never for clean)."""
    comps = parse_arm(arm).components
    visual = (*PERTURBATIONS, *scene_kinds())
    return bool(comps) and all(c in visual or ":" in c for c in comps)  # module:fn perturbs pixels


def blind_arms(arms: list[str], policy: dict[str, Any] | None) -> list[str]:
    """The arms of ``arms`` that cannot change what ``policy`` does (empty unless it reads no images)."""
    if image_use(policy)["image_conditioned"] is not False:
        return []
    return [a for a in arms if visual_only(a)]
