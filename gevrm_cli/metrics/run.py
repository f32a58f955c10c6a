"""`gevrm metrics`: score generated goal images/videos against the ground truth.

    cfg = MetricsConfig(generated=Path("runs/generate/goals.h5"), metrics=("fid", "lpips", "ssim", "psnr"))
    result = compute_metrics(cfg, progress=bar)
    write_json("metrics.json", result.to_dict())

One streaming pass over the videos (``batch_videos`` at a time): per-frame metrics (LPIPS, SSIM,
PSNR) are kept per (video, frame); FID/FVD features go into float64 running sums (one
``FeatureStats`` per side and split), so memory does not grow with N. Which frames are scored:
the first ``condition_frames`` of each video are the given context, identical on both sides, and
are left out by default (``exclude_cond_frames``), as CLOVER scores only predicted frames.
"""

# size: config checks, weight loading and the streaming pass of one run; the per-metric
# accumulators are in accumulate.py.
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from gevrm_cli.errors import ConfigError, GevrmError, MissingWeightsError
from gevrm_cli.metrics import report
from gevrm_cli.metrics.accumulate import Accumulator, Batch, FIDStats, FVDStats, PerFrameScores, pixel_score
from gevrm_cli.metrics.fid import FID_DIMS, FIDInceptionV3
from gevrm_cli.metrics.fvd import (
    FVD_DIM,
    FVD_FRAMES,
    FVD_PROTOCOL_NAMES,
    FVD_PROTOCOLS,
    I3D,
    SHORT_CLIP_POLICIES,
    FVDProtocol,
    I3DConfig,
    OwnI3DDetector,
    TorchScriptI3D,
    protocol_for_file,
)
from gevrm_cli.metrics.inputs import Inputs, VideoSource, open_inputs
from gevrm_cli.metrics.lpips import LPIPS, LPIPS_MIN_SIZE, load_lpips_with_weights
from gevrm_cli.metrics.ssim_psnr import PSNR_CAP_DB
from gevrm_cli.metrics.weights import (
    FID_INCEPTION,
    I3D_TORCHSCRIPT,
    I3D_VIDEOGPT,
    KNOWN_WEIGHTS,
    VIDEOGPT_I3D_SOURCE,
    ResolvedWeights,
    find_first,
    find_weights,
    load_strict,
    load_torch_state_dict,
)
from gevrm_cli.progress import Progress, ensure

log = logging.getLogger(__name__)

METRICS = ("fid", "fvd", "fvd_pair", "lpips", "ssim", "psnr")
DEFAULT_METRICS = ("fid", "fvd", "lpips", "ssim", "psnr")
# Sample floors. Below MIN a distributional score is refused (unless force); below STABLE it is
# computed with a warning: the covariance is rank-deficient and FD is biased upward (docs/metrics.md §1.4).
FID_MIN_SAMPLES, FID_STABLE_SAMPLES = 50, 2048
FVD_MIN_CLIPS, FVD_STABLE_CLIPS = 16, FVD_DIM
FORCED_MIN_SAMPLES = 2  # a covariance needs two samples, --force or not

IMPLEMENTATIONS = {
    "ssim": "gevrm torch float64; Gaussian 11 taps σ 1.5, valid window, population covariance, K1 0.01 K2 0.03, "
    "per RGB channel, data range 1 (= skimage gaussian_weights=True, use_sample_covariance=False)",
    "psnr": f"gevrm torch float64; per frame on [0, 1], 10·log10(1/MSE) capped at {PSNR_CAP_DB:g} dB",
    "lpips": "gevrm LPIPS v0.1 alex (lpips 0.1.4 layout); input [-1, 1], spatial average",
    "fid": "gevrm pytorch-fid InceptionV3 (TF 2015-12-05 graph); bilinear resize 299 (no antialias), 2x-1; "
    "unbiased covariance; eigh-based Fréchet distance in float64",
    "fvd_pair": "||f_g − f_r||² of the FVD clip features per video (common_metrics' N = 1 FVD)",
}


def check_device(device: str) -> str:
    """Resolve ``auto`` and refuse, in one line, a device this torch cannot use (before any work starts)."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ConfigError("device", device, "not a torch device (cpu, cuda, cuda:1, auto)") from None
    if dev.type == "cuda":
        if torch.version.cuda is None:
            raise ConfigError(
                "device", device, f"this torch ({torch.__version__}) is a CPU-only build; use --device cpu"
            )
        if not torch.cuda.is_available():
            raise ConfigError("device", device, "no CUDA device is visible; use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError("device", device, f"only {torch.cuda.device_count()} CUDA device(s) visible")
    elif dev.type != "cpu":
        raise ConfigError("device", device, "metrics run on cpu, cuda or cuda:N")
    return device


@dataclass
class MetricsConfig:
    """Settings of one `gevrm metrics` run."""

    generated: Path
    """Generated-goals HDF5 (generated + reference side by side) or a folder of generated videos/images."""
    reference: Path | None = None
    """Ground truth when it is not inside ``generated``: a folder or a generated-goals HDF5."""
    metrics: tuple[str, ...] = DEFAULT_METRICS
    """Which of fid, fvd, fvd_pair, lpips, ssim, psnr to compute."""
    weights_dir: Path | None = None
    """Folder searched first for pretrained weights (then the torch hub cache); its files beat any cache's."""
    download: bool = False
    """Download missing weights (sha256-checked) instead of failing."""
    skip_hash_files: tuple[str, ...] = ()
    """Weight file names whose hash check is skipped (tests with random weights; results say so)."""
    fvd_protocol: str | None = None
    """"stylegan-v" or "videogpt" (fvd.py); None = the protocol published with the detector file found."""
    per_timestep: bool = False
    """Also report each metric's curve over the evaluated frames."""
    exclude_cond_frames: bool = True
    """Leave the given condition frames out of every metric."""
    condition_frames: int | None = None
    """Override the number of condition frames (default: the file's attr, 0 for folders)."""
    short_clips: str = "error"
    """FVD clips shorter than 16 frames: "error" or "pad" (repeat the last frame)."""
    fid_dims: int = 2048
    """Inception feature size (2048 = standard pool3 FID; 64/192/768 are not comparable)."""
    splits: int = 1
    """Disjoint random splits of the videos for FID/FVD ± std (1 = no std)."""
    force: bool = False
    """Compute FID/FVD even below the sample floors."""
    batch_videos: int = 8
    """Videos read per step."""
    batch_frames: int = 32
    """Frames (or clips × 4) per network forward."""
    device: str = "cpu"
    """torch device (cpu, cuda, auto)."""
    seed: int = 0
    """Seed of the split assignment."""

    def __post_init__(self) -> None:
        self.generated = Path(self.generated)
        self.reference = None if self.reference is None else Path(self.reference)
        self.metrics = tuple(self.metrics)
        if not self.metrics:
            raise ConfigError("metrics", "", f"choose at least one of {', '.join(METRICS)}")
        unknown = [m for m in self.metrics if m not in METRICS]
        if unknown:
            raise ConfigError(
                "metrics", ",".join(self.metrics), f"unknown {unknown}; choose from {', '.join(METRICS)}"
            )
        if len(set(self.metrics)) != len(self.metrics):
            raise ConfigError("metrics", ",".join(self.metrics), "lists a metric twice")
        if self.short_clips not in SHORT_CLIP_POLICIES:
            raise ConfigError("short_clips", self.short_clips, f"must be one of {SHORT_CLIP_POLICIES}")
        if "fid" in self.metrics and self.fid_dims not in FID_DIMS:
            raise ConfigError("fid_dims", self.fid_dims, f"must be one of {FID_DIMS}")
        if self.fvd_protocol is not None and self.fvd_protocol not in FVD_PROTOCOL_NAMES:
            raise ConfigError(
                "fvd_protocol", self.fvd_protocol, f"must be one of {', '.join(FVD_PROTOCOL_NAMES)}"
            )
        self.skip_hash_files = tuple(self.skip_hash_files)
        known = [w.filename for w in KNOWN_WEIGHTS]
        unknown_files = [f for f in self.skip_hash_files if f not in known]
        if unknown_files:
            raise ConfigError(
                "skip_hash_files",
                ",".join(self.skip_hash_files),
                f"unknown {unknown_files}; names are {', '.join(known)}",
            )
        if self.splits < 1:
            raise ConfigError("splits", self.splits, "must be ≥ 1")
        if self.condition_frames is not None and self.condition_frames < 0:
            raise ConfigError("condition_frames", self.condition_frames, "must be ≥ 0")
        for name in ("batch_videos", "batch_frames"):
            if getattr(self, name) < 1:
                raise ConfigError(name, getattr(self, name), "must be ≥ 1")
        self.device = check_device(self.device)

    @property
    def verify(self) -> bool | frozenset[str]:
        """``find_weights``' verify argument: every hash but those of ``skip_hash_files``."""
        return frozenset(self.skip_hash_files) if self.skip_hash_files else True


@dataclass
class Networks:
    """The metric networks of one run (built from weights by ``load_networks``, or injected by tests)."""

    fid: FIDInceptionV3 | None = None
    lpips: LPIPS | None = None
    fvd: OwnI3DDetector | TorchScriptI3D | None = None
    fvd_protocol: FVDProtocol | None = None
    """The protocol ``fvd`` was built for (None: ``MetricsConfig.fvd_protocol``, else stylegan-v)."""
    weights: dict[str, list[ResolvedWeights]] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)
    """Per-metric implementation notes that replace the defaults (e.g. "random weights")."""


def _load_fvd_detector(
    cfg: MetricsConfig,
) -> tuple[OwnI3DDetector | TorchScriptI3D, ResolvedWeights, FVDProtocol]:
    """The detector of ``cfg.fvd_protocol`` (or of the file found: ``--weights-dir`` first, then caches)."""
    # The TorchScript port has the stylegan-v constants baked in, so videogpt needs VideoGPT's file.
    specs = (I3D_VIDEOGPT,) if cfg.fvd_protocol == "videogpt" else (I3D_TORCHSCRIPT, I3D_VIDEOGPT)
    try:
        rw = find_first(specs, cfg.weights_dir, verify=cfg.verify)
    except MissingWeightsError as e:
        if cfg.download and I3D_TORCHSCRIPT in specs:
            rw = find_weights(I3D_TORCHSCRIPT, cfg.weights_dir, download=True, verify=cfg.verify)
        elif cfg.fvd_protocol == "videogpt":
            raise MissingWeightsError(
                f"{I3D_VIDEOGPT.filename} (from {VIDEOGPT_I3D_SOURCE}; --fvd-protocol videogpt runs VideoGPT's network)",
                e.searched,
            ) from e
        else:
            raise MissingWeightsError(
                f"{I3D_TORCHSCRIPT.filename} (or {I3D_VIDEOGPT.filename} from {VIDEOGPT_I3D_SOURCE})",
                e.searched,
                I3D_TORCHSCRIPT.url,
            ) from e
    proto = FVD_PROTOCOLS[cfg.fvd_protocol] if cfg.fvd_protocol else protocol_for_file(rw.spec.filename)
    if rw.spec is I3D_TORCHSCRIPT:
        return TorchScriptI3D(rw.path, cfg.device), rw, proto
    model = I3D(I3DConfig(bn_eps=proto.bn_eps))
    load_strict(model, load_torch_state_dict(rw.path), rw.path, "I3D (piergiaj/VideoGPT layout)")
    return OwnI3DDetector(model, cfg.device, frames=proto.frames), rw, proto


def load_networks(cfg: MetricsConfig) -> Networks:
    """Find, check and load the weights the chosen metrics need (SSIM/PSNR need none)."""
    net = Networks()
    find = {"download": cfg.download, "verify": cfg.verify}
    if "fid" in cfg.metrics:
        rw = find_weights(FID_INCEPTION, cfg.weights_dir, **find)
        m = FIDInceptionV3(cfg.fid_dims)
        load_strict(m, load_torch_state_dict(rw.path), rw.path, "pytorch-fid InceptionV3")
        net.fid, net.weights["fid"] = m.eval().to(cfg.device), [rw]
    if "lpips" in cfg.metrics:
        m, rws = load_lpips_with_weights(cfg.weights_dir, **find)
        net.lpips, net.weights["lpips"] = m.to(cfg.device), rws
    if "fvd" in cfg.metrics or "fvd_pair" in cfg.metrics:
        det, rw, proto = _load_fvd_detector(cfg)
        net.fvd, net.fvd_protocol, net.weights["fvd"] = det, proto, [rw]
    return net


@dataclass
class MetricsResult:
    """Everything a run measured, as plain data (``to_dict`` is the JSON written next to it)."""

    summaries: dict[str, report.MetricSummary]
    per_video: list[dict[str, object]]
    inputs: dict[str, object]
    counts: dict[str, object]
    settings: dict[str, object]
    weights: dict[str, list[dict[str, object]]]
    warnings: list[str]
    lossy: list[str]

    def to_dict(self) -> dict[str, object]:
        return {
            "format": "gevrm-metrics",
            "format_version": 1,
            "metrics": {k: v.to_dict() for k, v in self.summaries.items()},
            **self.counts,
            "inputs": self.inputs,
            "lossy_inputs": self.lossy,
            "settings": self.settings,
            "weights": self.weights,
            "warnings": self.warnings,
            "per_video": self.per_video,
        }


def _check_floor(
    name: str, per_split: int, stable: int, floor: int, force: bool, unit: str, warnings: list[str]
) -> None:
    if per_split < FORCED_MIN_SAMPLES:
        raise GevrmError(
            f"{name}: {per_split} {unit} per side (per split) — a covariance needs at least {FORCED_MIN_SAMPLES}"
        )
    if per_split < floor and not force:
        raise GevrmError(
            f"{name}: only {per_split} {unit} per side (per split), below the floor of {floor}; the score would be "
            f"dominated by small-N bias — add --force to compute it anyway"
        )
    if per_split < stable:
        msg = (
            f"{name}: N = {per_split} {unit} per side (< {stable}): the covariance is rank-deficient and the score is "
            f"biased upward; compare only with scores at the same N"
        )
        warnings.append(msg)
        log.info(msg)  # also in result.warnings, which the CLI prints


def compute_metrics(
    cfg: MetricsConfig, progress: Progress | None = None, networks: Networks | None = None
) -> MetricsResult:
    """Score ``cfg.generated`` against its reference; see the module docstring for the protocol."""
    progress = ensure(progress)
    inputs: Inputs = open_inputs(cfg.generated, cfg.reference)
    try:
        return _compute(cfg, inputs, progress, networks)
    finally:
        inputs.close()


@dataclass(frozen=True)
class _Frames:
    """The videos' geometry and which of their frames are scored."""

    n: int
    t_all: int
    h: int
    w: int
    cond: int
    """Condition frames per video."""
    t0: int
    """First scored frame."""
    te: int
    """Scored frames per video."""


def _scored_frames(cfg: MetricsConfig, gen: VideoSource) -> _Frames:
    """Which frames are scored: all but the condition frames unless ``--include-cond-frames``."""
    n, (t_all, h, w) = gen.n, gen.shape
    cond = cfg.condition_frames if cfg.condition_frames is not None else (gen.condition_frames or 0)
    if cond > t_all:
        raise ConfigError("condition_frames", cond, f"exceeds the {t_all} frames per video of {gen.path}")
    t0 = cond if cfg.exclude_cond_frames else 0
    te = t_all - t0
    if te <= 0:
        raise GevrmError(
            f"{gen.path}: all {t_all} frames are condition frames; nothing to score (use --include-cond-frames)"
        )
    return _Frames(n=n, t_all=t_all, h=h, w=w, cond=cond, t0=t0, te=te)


def _check_frame_sizes(cfg: MetricsConfig, gen: VideoSource, fr: _Frames, warnings: list[str]) -> None:
    """Refuse frames too small for SSIM/LPIPS and clips too short for FVD (or note the padding)."""
    metrics, h, w, te, t0 = cfg.metrics, fr.h, fr.w, fr.te, fr.t0
    if "ssim" in metrics and (h < 11 or w < 11):
        raise GevrmError(f"{gen.path}: frames are {h}×{w}; SSIM's 11×11 window needs at least 11×11")
    if "lpips" in metrics and (h < LPIPS_MIN_SIZE or w < LPIPS_MIN_SIZE):
        raise GevrmError(
            f"{gen.path}: frames are {h}×{w}; LPIPS' AlexNet needs at least {LPIPS_MIN_SIZE}×{LPIPS_MIN_SIZE}"
        )
    if ("fvd" in metrics or "fvd_pair" in metrics) and te < FVD_FRAMES:
        if cfg.short_clips == "error":
            # Including the condition frames only helps when that reaches 16 frames.
            hint = "--include-cond-frames or " if t0 > 0 and fr.t_all >= FVD_FRAMES else ""
            raise GevrmError(
                f"{gen.path}: FVD needs {FVD_FRAMES}-frame clips but the videos have {te} evaluated frames; use "
                f"{hint}--short-clips pad (repeats the last frame, recorded in the output)"
            )
        msg = f"fvd: clips padded from {te} to {FVD_FRAMES} frames by repeating the last frame (--short-clips pad)"
        warnings.append(msg)
        log.info(msg)  # also in result.warnings


def _accumulators(cfg: MetricsConfig, net: Networks, proto: FVDProtocol, fr: _Frames) -> list[Accumulator]:
    """One accumulator per chosen metric (fvd and fvd_pair share one), in the order results are reported."""
    dev = torch.device(cfg.device)
    # Split assignment for the ± of FID/FVD: video v goes to split split_of[v].
    split_of = np.empty(fr.n, dtype=np.int64)
    split_of[np.random.default_rng(cfg.seed).permutation(fr.n)] = np.arange(fr.n) % cfg.splits
    notes = {**IMPLEMENTATIONS, **net.notes}
    accs: list[Accumulator] = [
        PerFrameScores(m, pixel_score(m, net.lpips, dev), fr.n, fr.te, cfg.batch_frames, notes[m])
        for m in report.PER_FRAME
        if m in cfg.metrics
    ]
    if "fid" in cfg.metrics:

        def inception(x: torch.Tensor) -> torch.Tensor:  # uint8 (B, H, W, 3) → (B, D) Inception features
            return net.fid(x.to(dev).permute(0, 3, 1, 2).float() / 255.0).cpu()

        fid = FIDStats(
            embed=inception,
            dims=cfg.fid_dims,
            split_of=split_of,
            splits=cfg.splits,
            te=fr.te,
            per_timestep=cfg.per_timestep,
            batch_frames=cfg.batch_frames,
            implementation=notes["fid"] + f"; dims {cfg.fid_dims}",
        )
        accs.append(fid)
    if "fvd" in cfg.metrics or "fvd_pair" in cfg.metrics:
        detector = net.notes.get("fvd", net.fvd.implementation)
        covariance = "unbiased" if proto.unbiased else "biased"
        impls = {
            "fvd": f"protocol {proto.name}: {detector}; {FVD_FRAMES}-frame clips (first evaluated frames), "
            f"{covariance} covariance",
            "fvd_pair": notes["fvd_pair"] + f"; protocol {proto.name}, detector: {net.fvd.implementation}",
        }
        fvd = FVDStats(
            detector=net.fvd,
            proto=proto,
            metrics=cfg.metrics,
            split_of=split_of,
            splits=cfg.splits,
            te=fr.te,
            short_clips=cfg.short_clips,
            batch_frames=cfg.batch_frames,
            implementations=impls,
        )
        accs.append(fvd)
    return accs


def _stream(
    inputs: Inputs, fr: _Frames, batch_videos: int, accs: list[Accumulator], progress: Progress
) -> None:
    """The one pass over the videos: each batch is read once and fed to every accumulator."""
    gen, ref, n = inputs.generated, inputs.reference, fr.n
    progress.start(n, "scoring videos")
    with torch.inference_mode():
        for i in range(0, n, batch_videos):
            j = min(i + batch_videos, n)
            g = torch.from_numpy(gen.read(i, j))[:, fr.t0 :]  # (b, Te, H, W, 3) uint8
            r = torch.from_numpy(ref.read(i, j))[:, fr.t0 :]
            flat = (j - i) * fr.te, fr.h, fr.w, 3
            batch = Batch(i=i, j=j, g=g, r=r, fg=g.reshape(flat), fr=r.reshape(flat))
            for acc in accs:
                acc.update(batch)
            progress.advance(j - i)


def _summaries(cfg: MetricsConfig, accs: list[Accumulator]) -> dict[str, report.MetricSummary]:
    summaries: dict[str, report.MetricSummary] = {}
    for acc in accs:
        summaries.update(acc.result())
    if not cfg.per_timestep:
        for s in summaries.values():
            s.per_timestep = None
    for m in report.DISTRIBUTIONAL:
        if m in summaries and cfg.splits == 1:
            summaries[m].notes.append(
                "one split: no std (use --splits K for mean ± std over K disjoint subsets)"
            )
    return summaries


def _per_video(gen: VideoSource, accs: list[Accumulator]) -> list[dict[str, object]]:
    per_video = []
    for v in range(gen.n):
        rec: dict[str, object] = {"index": v, "name": gen.names[v]}
        for k, vals in gen.info.items():
            rec[k] = vals[v]
        for acc in accs:
            rec.update(acc.video_record(v))
        per_video.append(rec)
    return per_video


def _settings(cfg: MetricsConfig, fr: _Frames, net: Networks, proto: FVDProtocol) -> dict[str, object]:
    settings: dict[str, object] = {
        "metrics": list(cfg.metrics),
        "exclude_cond_frames": cfg.exclude_cond_frames,
        "first_scored_frame": fr.t0,
        "short_clips": cfg.short_clips,
        "fvd_frames": FVD_FRAMES,
        "fid_dims": cfg.fid_dims,
        "splits": cfg.splits,
        "seed": cfg.seed,
        "force": cfg.force,
        "device": cfg.device,
        "skip_hash_files": list(cfg.skip_hash_files),
        "psnr_cap_db": PSNR_CAP_DB,
    }
    if "fvd" in cfg.metrics or "fvd_pair" in cfg.metrics:
        settings["fvd_protocol"] = proto.name
        settings["fvd_protocol_detail"] = {
            "network": net.notes.get("fvd", net.fvd.implementation),
            # our I3D's eps; the TorchScript port carries its own (the tf.hub graph's 1e-3)
            "bn_eps": proto.bn_eps,
            "frames": proto.frames,
            "covariance": "unbiased" if proto.unbiased else "biased",
            "reference": proto.reference,
            "detector_file": str(net.weights["fvd"][0].path) if net.weights.get("fvd") else None,
        }
    return settings


def _compute(
    cfg: MetricsConfig, inputs: Inputs, progress: Progress, networks: Networks | None
) -> MetricsResult:
    gen, ref = inputs.generated, inputs.reference
    fr = _scored_frames(cfg, gen)
    warnings: list[str] = []
    _check_frame_sizes(cfg, gen, fr, warnings)
    # Weights first: a missing file needs fetching whatever the sample count, and --force cannot fix it.
    net = networks if networks is not None else load_networks(cfg)
    proto = net.fvd_protocol or FVD_PROTOCOLS[cfg.fvd_protocol or "stylegan-v"]
    if "fid" in cfg.metrics:
        per_split = fr.n * fr.te // cfg.splits
        _check_floor("fid", per_split, FID_STABLE_SAMPLES, FID_MIN_SAMPLES, cfg.force, "frames", warnings)
    if "fvd" in cfg.metrics:
        _check_floor("fvd", fr.n // cfg.splits, FVD_STABLE_CLIPS, FVD_MIN_CLIPS, cfg.force, "clips", warnings)
    lossy = [f"{role}: {src.lossy}" for role, src in (("generated", gen), ("reference", ref)) if src.lossy]
    for msg in lossy:
        log.info("lossy input — %s; pixel metrics include compression error", msg)

    accs = _accumulators(cfg, net, proto, fr)
    _stream(inputs, fr, cfg.batch_videos, accs, progress)
    return MetricsResult(
        summaries=_summaries(cfg, accs),
        per_video=_per_video(gen, accs),
        inputs={"generated": gen.describe(), "reference": ref.describe(), "generated_attrs": gen.attrs},
        counts={
            "n_videos": fr.n,
            "frames_per_video": fr.t_all,
            "evaluated_frames": fr.te,
            "condition_frames": fr.cond,
            "resolution": [fr.h, fr.w],
        },
        settings=_settings(cfg, fr, net, proto),
        weights={k: [rw.to_dict() for rw in v] for k, v in net.weights.items()},
        warnings=warnings,
        lossy=lossy,
    )
