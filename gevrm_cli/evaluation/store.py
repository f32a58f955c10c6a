"""An evaluation's records on disk: one JSON line per finished (arm, chain), and what ``--resume`` reuses.

``chains.jsonl`` (``chains.rank{r}.jsonl`` under torchrun) gets each record appended and fsynced as its
unit finishes, so a kill loses at most the line being written. A record is reused only when its
``config_key`` equals the current run's: a hash of every setting that changes what a chain does
(`RESULT_FIELDS`), the sha256 of the weights the checkpoint runs, the sources of user perturbation
functions, and the list the chain indices point into. ``eval_config.json`` keeps the settings of the
run in ``out``, so a resume that differs names the differing field instead of silently rerunning.

    store = ChainStore(cfg.out, rank=0, world=1)
    store.prepare(cfg)                     # refuses to mix runs; repairs a torn last line
    done = store.load(config_key(cfg))     # {(arm, chain): record}
    store.append(record)
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.config import to_dict
from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation import arms as arms_mod
from gevrm_cli.evaluation.config import EvalConfig
from gevrm_cli.evaluation.sequences import NUM_SEQUENCES
from gevrm_cli.utils import atomic_path, write_json

# Fields that change what a chain does; a --resume must match them (chains/workers/out/video may change).
RESULT_FIELDS = (
    "policy", "checkpoint", "seed", "resample", "cameras", "env", "scene", "renderer", "static_size",
    "gripper_size", "button_bug", "ep_len", "calvin_root", "calvin_env_repo", "device", "action_chunk",
)  # fmt: skip
CALVIN_CHAINS = f"get_sequences({NUM_SEQUENCES})"


def chain_source(settings: dict[str, Any]) -> str:
    """The list a run's chain indices point into (``settings``: an EvalConfig as a dict): CALVIN's
    1000 for up to 1000 chains or ``--chain-ids``, else ``get_sequences(N)``, another list
    (`sequences.eval_chains`)."""
    chains = int(settings.get("chains", NUM_SEQUENCES))
    if settings.get("chain_ids") is not None or chains <= NUM_SEQUENCES:
        return CALVIN_CHAINS
    return f"get_sequences({chains})"


def weights_sha256(cfg: EvalConfig) -> dict[str, str] | None:
    """{role: sha256} of the weights the checkpoint runs (policy, planner): resume is keyed on them."""
    from gevrm_cli.evaluation.policy_loader import checkpoint_weights

    w = checkpoint_weights(cfg.checkpoint, cfg.policy_options)
    return {role: v["sha256"] for role, v in w.items()} if w else None


def config_key(cfg: EvalConfig) -> str:
    """16 hex digits naming what a chain's record depends on (module docstring); equal keys, equal records."""
    d = to_dict(cfg)
    keyed = {k: d[k] for k in RESULT_FIELDS} | arms_mod.key_extras(cfg.arms())  # extras: user fn sources
    keyed["weights"] = weights_sha256(cfg)  # a retrained policy at the same path is another run
    if cfg.policy_options:  # only then: runs without policy settings keep the keys they had
        keyed["policy_options"] = d["policy_options"]
    source = chain_source(d)
    if source != CALVIN_CHAINS:  # only then: the keys of runs on CALVIN's 1000 stay what they were
        keyed["chain_source"] = source
    return hashlib.sha256(json.dumps(keyed, sort_keys=True).encode()).hexdigest()[:16]


def read_jsonl(path: Path) -> tuple[list[dict[str, Any]], bool]:
    """Records of a JSONL file and whether it ended cleanly (a kill can leave half a line)."""
    records, clean = [], True
    if not path.exists():
        return records, clean
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            clean = False
    return records, clean


START_ATOL = 1e-4
"""Tolerance (m, rad, joint units) on the unchanged state part of an arm that changes the other part on
purpose: a different block layout or arm pose moves the rest by ~1e-6 through the contact solver."""


def _same_part(key: str, a: dict[str, Any], b: dict[str, Any]) -> bool:
    if a["start_parts"].get(key) == b["start_parts"].get(key):
        return True
    va, vb = ((r.get("start_state") or {}).get(key) for r in (a, b))
    return (
        va is not None
        and vb is not None
        and len(va) == len(vb)
        and bool(np.allclose(va, vb, rtol=0.0, atol=START_ATOL))
    )


def start_state_mismatches(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Chains whose arms saw different first observations (records without a hash are not compared,
    nor arms that perturb the scene itself: their first frame differs on purpose). An arm that changes
    a part of the start on purpose (``start_perturbed``: robot-init, object-swap) is compared on the
    other parts (``start_parts``), against the arms that change nothing: bit for bit, or for robot_obs
    and scene_obs within `START_ATOL` (``start_state``)."""
    by_chain: dict[int, dict[str, str]] = {}
    parts: dict[int, list[tuple[dict[str, Any], set[str]]]] = {}
    for r in recs:
        if not r.get("start_hash") or r.get("scene_perturb"):
            continue
        changed = set(r.get("start_perturbed") or ())
        if not changed:
            by_chain.setdefault(int(r["chain"]), {})[r["arm"]] = r["start_hash"]
        if r.get("start_parts"):
            parts.setdefault(int(r["chain"]), []).append((r, changed))
    out = []
    for c in sorted(set(by_chain) | set(parts)):
        hashes = dict(by_chain.get(c, {}))
        bad = len(set(hashes.values())) > 1
        plain = [r for r, changed in parts.get(c, []) if not changed]
        for r, changed in parts.get(c, []):
            if not changed or not plain:
                continue
            same = [k for k in r["start_parts"] if k not in changed]
            hashes[r["arm"]] = ",".join(f"{k}:{r['start_parts'][k]}" for k in same)
            bad |= not all(_same_part(k, r, plain[0]) for k in same)
        if bad:
            out.append({"chain": c, "hashes": hashes})
    return out


class ChainStore:
    """The records of the evaluation in ``out``; this process appends to its own file (``path``)."""

    def __init__(self, out: Path, rank: int = 0, world: int = 1) -> None:
        self.out, self.rank, self.world = Path(out), rank, world
        self.path = self.out / ("chains.jsonl" if world == 1 else f"chains.rank{rank}.jsonl")
        self.saved_config = self.out / "eval_config.json"

    def prepare(self, cfg: EvalConfig) -> None:
        """Make ``out`` ready for ``cfg``: empty it under ``overwrite``; refuse an earlier run without
        ``resume``, and a resume whose results would differ; drop a half-written last line."""
        self.out.mkdir(parents=True, exist_ok=True)
        if cfg.overwrite:
            targets = [self.path]
            if self.rank == 0:
                targets += [self.saved_config, self.out / "results.json", self.out / "results.md"]
            if self.world == 1:
                targets += list(self.out.glob("chains*.jsonl"))
            for p in targets:
                if p.exists():
                    p.unlink()
            return
        records, clean = read_jsonl(self.path)
        if records and not cfg.resume:
            raise ConfigError(
                "--out",
                str(self.out),
                f"holds an earlier evaluation ({self.path.name}); pass --resume to continue it or --overwrite",
            )
        if cfg.resume and self.saved_config.exists():
            self._check_resume(cfg, json.loads(self.saved_config.read_text()))
        if not clean:  # drop the half-written last line so appended records start on a fresh line
            with atomic_path(self.path) as tmp:
                tmp.write_text("".join(json.dumps(r, separators=(",", ":")) + "\n" for r in records))

    def _check_resume(self, cfg: EvalConfig, old: dict[str, Any]) -> None:
        new = to_dict(cfg)
        if "weights_sha256" in old and old["weights_sha256"] != weights_sha256(cfg):
            raise ConfigError(
                "--checkpoint", cfg.checkpoint,
                f"its weights differ from those of the run in {self.out} (sha256 {old['weights_sha256']} now "
                f"{weights_sha256(cfg)}): retrained? use another --out",
            )  # fmt: skip
        diff = [k for k in RESULT_FIELDS if old.get(k) != new.get(k)]
        diff += ["policy_options"] if (old.get("policy_options") or {}) != new["policy_options"] else []
        if diff:
            k = diff[0]
            raise ConfigError(
                k, new.get(k), f"differs from the run in {self.out} ({old.get(k)!r}); use another --out"
            )
        if chain_source(old) != chain_source(new):
            raise ConfigError(
                "chains", cfg.chains,
                f"draws from {chain_source(new)}, the run in {self.out} from {chain_source(old)}; "
                "use another --out",
            )  # fmt: skip

    def save_config(self, cfg: EvalConfig) -> None:
        """``eval_config.json``: the settings (and weight hashes) a later ``--resume`` is checked against."""
        write_json(self.saved_config, {**to_dict(cfg), "weights_sha256": weights_sha256(cfg)})

    def load(self, key: str) -> dict[tuple[str, int], dict[str, Any]]:
        """The records of every rank's file whose ``config_key`` is ``key``, by (arm, chain); first wins."""
        done: dict[tuple[str, int], dict[str, Any]] = {}
        for path in sorted(self.out.glob("chains*.jsonl")):
            for r in read_jsonl(path)[0]:
                if r.get("config_key") == key:
                    done.setdefault((r["arm"], int(r["chain"])), r)
        return done

    def append(self, record: dict[str, Any]) -> None:
        """Append one record to this process's file, on disk (fsync) before returning."""
        with open(self.path, "a") as f:
            f.write(json.dumps(record, separators=(",", ":")) + "\n")
            f.flush()
            os.fsync(f.fileno())
