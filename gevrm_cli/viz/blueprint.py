"""Viewer layouts (rerun blueprints) for each `gevrm viz` command, so the first screen makes sense.

    bp = dataset_blueprint(["ep0"], cameras=["rgb_static", "rgb_gripper"], groups=["actions", "state"])

Each function only names entity paths; the loggers in this package write to the same paths.
"""

from __future__ import annotations

from typing import Any


def _rrb() -> Any:
    import rerun.blueprint as rrb

    return rrb


def _tabs_or_single(rrb: Any, parts: list[Any]) -> Any:
    return parts[0] if len(parts) == 1 else rrb.Tabs(*parts)


def dataset_blueprint(segments: list[str], cameras: list[str], groups: list[str]) -> Any:
    """One tab per logged segment: cameras on the left, actions/state plots and the instruction on the right."""
    rrb = _rrb()
    tabs = []
    for seg in segments:
        cams = [rrb.Spatial2DView(origin=f"{seg}/cameras/{c}", name=c) for c in cameras]
        plots = [rrb.TimeSeriesView(origin=f"{seg}/{g}", name=g) for g in groups]
        right = rrb.Vertical(
            *plots,
            rrb.TextDocumentView(origin=f"{seg}/lang/current", name="instruction"),
            row_shares=[3] * len(plots) + [1],
        )
        left = rrb.Vertical(*cams) if cams else rrb.TextLogView(origin=f"{seg}/lang/events", name="language")
        tabs.append(rrb.Horizontal(left, right, column_shares=[1, 2], name=seg))
    return rrb.Blueprint(_tabs_or_single(rrb, tabs), rrb.TimePanel(timeline="frame"), collapse_panels=True)


def goals_blueprint(samples: list[str], with_metrics: bool) -> Any:
    """One tab per sample: generated | ground truth side by side, metrics and instruction below."""
    rrb = _rrb()
    tabs = []
    for s in samples:
        top = rrb.Horizontal(
            rrb.Spatial2DView(origin=f"{s}/generated", name="generated"),
            rrb.Spatial2DView(origin=f"{s}/reference", name="ground truth"),
        )
        bottom: list[Any] = [rrb.TextDocumentView(origin=f"{s}/instruction", name="instruction")]
        if with_metrics:
            bottom.insert(0, rrb.TimeSeriesView(origin=f"{s}/metrics", name="PSNR / SSIM per frame"))
        tabs.append(rrb.Vertical(top, rrb.Horizontal(*bottom), row_shares=[3, 1], name=s))
    return rrb.Blueprint(_tabs_or_single(rrb, tabs), rrb.TimePanel(timeline="frame"), collapse_panels=True)


def tsne_blueprint(names: list[str]) -> Any:
    """One column per checkpoint (SA beside no-SA): coloured by task above, by time below."""
    rrb = _rrb()
    cols = [
        rrb.Vertical(
            rrb.Spatial2DView(origin=f"tsne/{n}/by_task", name=f"{n}: by task"),
            rrb.Spatial2DView(origin=f"tsne/{n}/by_time", name=f"{n}: by time in trajectory"),
            name=n,
        )
        for n in names
    ]
    return rrb.Blueprint(rrb.Horizontal(*cols), collapse_panels=True)


def perturb_blueprint(kinds: list[str]) -> Any:
    """The clean frame beside each perturbation, in a grid."""
    rrb = _rrb()
    views = [rrb.Spatial2DView(origin="perturb/clean", name="clean")]
    views += [rrb.Spatial2DView(origin=f"perturb/{k}", name=k) for k in kinds]
    return rrb.Blueprint(
        rrb.Grid(*views, grid_columns=3), rrb.TimePanel(timeline="sample"), collapse_panels=True
    )


__all__ = ["dataset_blueprint", "goals_blueprint", "perturb_blueprint", "tsne_blueprint"]
