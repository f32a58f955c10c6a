"""What the instruction and object-swap arms show beyond success: did the policy listen, did it remember.

From the per-subtask records (``subtasks`` in chains.jsonl, written by `rollout.run_chain`):

* instruction arms: per arm the subtasks attempted and solved; at level 5 (another task's
  instruction) how often the policy did the task it was told (``followed``) and how often the
  chain's own task anyway (``ignored``: a language-blind policy), with Wilson 95 % intervals;
* object-swap arms: the chains whose blocks were swapped, and over the subtasks whose block moved
  (``probe subtasks``), how often the policy solved the instructed task and how often it did the
  memorised motion (the oracle of the task the unswapped scene would have asked for).

``language`` says whether the policy reads the instruction at all (`language.language_use`); the
robustness summary reports a language-blind policy's instruction rows as "not language-conditioned".
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from gevrm_cli.evaluation.arms import parse_arm
from gevrm_cli.evaluation.language import language_use

Interval = Callable[[int, int], tuple[float, float]]  # report.wilson (passed in: report renders this module)


def _rate(k: int, n: int, interval: Interval) -> dict[str, Any]:
    return {"k": k, "n": n, "rate": k / n if n else None, "ci95": interval(k, n)}


def instruction_probe(recs: list[dict[str, Any]], interval: Interval) -> dict[str, Any]:
    subs = [s for r in recs for s in r.get("subtasks", []) if "solved" in s]
    other = [s for s in subs if s["given_task"] != s["task"]]
    return {
        "subtasks": len(subs),
        "solved": _rate(sum(s["solved"] for s in subs), len(subs), interval),
        "kinds": sorted({s["kind"] for s in subs}),
        "other_task_subtasks": len(other),
        "followed": _rate(sum(bool(s.get("given_task_solved")) for s in other), len(other), interval),
        "ignored": _rate(sum(s["solved"] for s in other), len(other), interval),
    }


def swap_probe(recs: list[dict[str, Any]], interval: Interval) -> dict[str, Any]:
    swapped = [r for r in recs if ((r.get("start_perturb") or {}).get("object-swap") or {}).get("sigma")]
    subs = [s for r in swapped for s in r.get("subtasks", []) if "solved" in s and s.get("memorised_task")]
    inst = sum(s["solved"] for s in subs)
    mem = sum(bool(s.get("memorised_task_solved")) for s in subs)
    both = sum(s["solved"] and bool(s.get("memorised_task_solved")) for s in subs)
    return {
        "chains": len(recs),
        "chains_swapped": len(swapped),
        "probe_subtasks": len(subs),
        "instructed": _rate(inst, len(subs), interval),
        "memorised": _rate(mem, len(subs), interval),
        "both": both,
        "neither": len(subs) - inst - mem + both,
    }


def section(
    recs: list[dict[str, Any]], arms: list[str], policy: dict[str, Any] | None, interval: Interval
) -> dict[str, Any]:
    """``{"probes": {arm: ...}, "language": ...}`` for a report with such arms, else ``{}``;
    ``interval(k, n)``: the 95 % interval of a rate (``report.wilson``)."""
    out: dict[str, Any] = {}
    probes: dict[str, Any] = {}
    for name in arms:
        arm = parse_arm(name)
        mine = [r for r in recs if r["arm"] == name]
        if arm.language:
            probes[name] = {"axis": "instruction", **instruction_probe(mine, interval)}
        if "object-swap" in arm.start:
            probes[name] = {**probes.get(name, {}), "axis": "object-swap", "swap": swap_probe(mine, interval)}
    if probes:
        out["probes"] = probes
    if any(parse_arm(a).language for a in arms):
        out["language"] = language_use(policy)
    return out


def _pct(r: dict[str, Any]) -> str:
    if r["rate"] is None:
        return "–"
    lo, hi = r["ci95"]
    return f"{r['rate']:.2f} [{lo:.2f}, {hi:.2f}] ({r['k']}/{r['n']})"


def markdown(report: dict[str, Any]) -> list[str]:
    """results.md lines for the probes (empty without any)."""
    probes = report.get("probes")
    if not probes:
        return []
    lines: list[str] = []
    lang = report.get("language")
    inst = {a: p for a, p in probes.items() if p["axis"] == "instruction"}
    if inst:
        lc = lang["language_conditioned"] if lang else None
        who = {
            True: "reads the instruction",
            False: "is **not language-conditioned**",
            None: "may or may not read it",
        }
        lines += [
            "",
            f"Instruction arms (`gevrm_cli.evaluation.language`): the policy {who[lc]} ({lang['why']}).",
            "",
        ]
        lines += ["| Arm | subtasks | solved | told another task | followed it | did its own anyway |",
                  "|---|---:|---|---:|---|---|"]  # fmt: skip
        for a, p in inst.items():
            lines.append(f"| {a} | {p['subtasks']} | {_pct(p['solved'])} | {p['other_task_subtasks']} | "
                         f"{_pct(p['followed'])} | {_pct(p['ignored'])} |")  # fmt: skip
    swaps = {a: p["swap"] for a, p in probes.items() if "swap" in p}
    if swaps:
        lines += ["", "Object swap (memorisation probe, `gevrm_cli.evaluation.start_perturb`), over the subtasks "
                  "whose block was moved:", "",
                  "| Arm | chains swapped | probe subtasks | solved the instructed task | did the memorised motion "
                  "| both | neither |", "|---|---:|---:|---|---|---:|---:|"]  # fmt: skip
        for a, s in swaps.items():
            lines.append(f"| {a} | {s['chains_swapped']}/{s['chains']} | {s['probe_subtasks']} | "
                         f"{_pct(s['instructed'])} | {_pct(s['memorised'])} | {s['both']} | {s['neither']} |")  # fmt: skip
    return lines
